"""The oracle SfM runs' options, shared by the `ddl_jax.sfm` tests: the paper's DoG keypoints
(800 per frame), every pair <= 30 frames apart, the oracle descriptors of `sfm_toy` and its numpy
matcher. The fixtures `toy_seq` and `oracle_run` (conftest.py) use them."""

from __future__ import annotations

from sfm_toy import numpy_dense_match, oracle_describe_fn

from ddl_jax.sfm import KeypointConf, SfMConf
from ddl_jax.sfm.database import open_database

THREADS = 2
ORACLE_CONF = SfMConf(keypoints=KeypointConf(method="dog", max_keypoints=800), num_threads=THREADS)


def oracle_kw(seq) -> dict:
  """run_sfm's dense arguments with the oracle descriptors and the numpy matcher."""
  return dict(
    method="dense",
    describe_fn=oracle_describe_fn(seq),
    match_fn=numpy_dense_match,
    descriptor_tag="oracle",
  )


def tracks_from_db(db_path):
  """Union-find over (image_id, keypoint) nodes of a database's matches -> distinct images per track."""
  db = open_database(db_path)
  parent = {}

  def find(a):
    while parent.setdefault(a, a) != a:
      parent[a] = parent[parent[a]]
      a = parent[a]
    return a

  try:
    ids = sorted(im.image_id for im in db.read_all_images())
    for a in ids:
      for b in ids:
        if a < b and db.exists_matches(a, b):
          for k0, k1 in db.read_matches(a, b):
            ra, rb = find((a, int(k0))), find((b, int(k1)))
            if ra != rb:
              parent[ra] = rb
  finally:
    db.close()
  comps = {}
  for node in list(parent):
    comps.setdefault(find(node), set()).add(node[0])
  return [len(v) for v in comps.values()]
