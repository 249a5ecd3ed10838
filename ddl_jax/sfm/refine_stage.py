"""Stage 3b (`refine_matches`): featuremetric keypoint adjustment of the merged matches.

Between matching and `build_database`: the keypoints and one-to-one matches the database
would get (`database.merged_graph`, the same `DatabaseConf`) are refined by
`ddl_jax.sfm.refine.adjust_keypoints` against the descriptor maps of `describe_fn`; the
database then stores the refined (float) keypoints in place of the merged ones
(`build_database(refined_path=...)`), or, with `RefineConf.verify="merged"`, a copy of the
verified database gets them for the mapper (`refined_database`).

Output file (HDF5, "refined_keypoints.h5"): one group per image name with
  keypoints (K, 2) float32  the merged keypoints (x, y) the refinement started from
  refined (K, 2) float32    the refined ones (each at most `max_shift` px away)
and the format version as a file attribute; the .meta.json stamp holds the params and the
refinement's statistics (nodes, edges, tracks, costs, shifts, seconds).
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import time
from pathlib import Path
from typing import Callable

import h5py
import numpy as np

from ddl_jax.errors import SequenceError
from ddl_jax.sequences import load_image

from .common import FORMAT_KEY, FORMAT_VERSION, is_done, logger, remove_output, write_stamp
from .conf import DatabaseConf
from .database import merged_graph
from .dense import upstream_params
from .output import bar
from .refine import FeatureStore, RefineConf, adjust_keypoints

STAGE = "refine"
MAPPING_DB_STAGE = "refined_database"


def graph_rows(graph: dict) -> tuple[list, np.ndarray, np.ndarray]:
  """`merged_graph`'s dict -> (keypoints: list of N (K_n, 2) in frame order, matches (M, 4)
  int64 rows (image_i, kp_i, image_j, kp_j), scores (M,) float32)."""
  index = {n: k for k, n in enumerate(graph["names"])}
  rows = [np.zeros((0, 4), np.int64)]
  scores = [np.zeros(0, np.float32)]
  for (a, b), m in graph["matches"].items():
    ia, ib = np.full(len(m), index[a]), np.full(len(m), index[b])
    rows.append(np.stack([ia, m[:, 0], ib, m[:, 1]], 1).astype(np.int64))
    scores.append(np.asarray(graph["scores"][(a, b)], np.float32))
  kps = [graph["keypoints"][n] for n in graph["names"]]
  return kps, np.concatenate(rows), np.concatenate(scores)


def refine_matches(
  seq_dir,
  keypoints_path,
  raw_matches_path,
  out_path,
  describe_fn: Callable,
  conf: RefineConf | None = None,
  database: DatabaseConf | None = None,
  descriptor_tag: str | None = None,
  describe_batch_size: int = 4,
  allow_gaps: bool = False,
  overwrite: bool = False,
  progress: bool = True,
) -> Path:
  """Stage 3b: refined keypoints of the merged matches -> HDF5 (layout in the module docs).

  describe_fn(images (B, H, W, 3) uint8) -> (B, H, W, C): the descriptor maps the cost
  compares (only the frames with matches are described, `describe_batch_size` at a time);
  conf: `RefineConf` (its `enabled` is for `run_sfm`); database: the `DatabaseConf` the
  database will be built with (the same merging, one-to-one matches and `min_matches`).
  descriptor_tag names the descriptor in the stamp. Skips when done. Returns out_path.
  """
  conf = conf or RefineConf()
  database = database or DatabaseConf()
  if not isinstance(conf, RefineConf):
    raise ValueError(f"conf must be a RefineConf, got {type(conf).__name__}")
  if describe_fn is None:
    raise ValueError("refine_matches needs describe_fn(images (B,H,W,3) uint8) -> (B,H,W,C)")
  out_path = Path(out_path)
  tag = descriptor_tag or getattr(describe_fn, "descriptor_tag", None)
  tag = (
    tag or f"{getattr(describe_fn, '__module__', '')}.{getattr(describe_fn, '__qualname__', '')}"
  )
  # `enabled` and `verify` are run_sfm's: they do not change the refined keypoints
  options = {k: v for k, v in dataclasses.asdict(conf).items() if k not in ("enabled", "verify")}
  params = dict(
    refine=options,
    database=dict(
      quantize=database.quantize, merge=database.merge, min_matches=database.min_matches
    ),
    descriptor=tag,
    keypoints=upstream_params(keypoints_path),
    matches=upstream_params(raw_matches_path),
  )
  if is_done(out_path, STAGE, params, overwrite):
    return out_path
  remove_output(out_path)
  out_path.parent.mkdir(parents=True, exist_ok=True)
  t0 = time.perf_counter()
  graph = merged_graph(seq_dir, keypoints_path, raw_matches_path, database, allow_gaps, progress)
  names = graph["names"]
  kps, rows, scores = graph_rows(graph)
  needed = np.unique(rows[:, [0, 2]]).tolist()
  store = FeatureStore(len(names), conf)
  for s in bar(progress, range(0, len(needed), describe_batch_size), desc="refine: describe"):
    batch = needed[s : s + describe_batch_size]
    maps = describe_fn(np.stack([load_image(seq_dir, names[i]) for i in batch]))
    for b, i in enumerate(batch):
      store.add(i, maps[b])
  describe_s = time.perf_counter() - t0
  res = adjust_keypoints(store, kps, rows, conf, scores)
  tmp = out_path.with_name(out_path.name + ".tmp")
  with h5py.File(tmp, "w") as f:
    f.attrs[FORMAT_KEY] = FORMAT_VERSION
    for n, k0, k1 in zip(names, kps, res.keypoints):
      g = f.create_group(n)
      g.create_dataset("keypoints", data=np.asarray(k0, np.float32))
      g.create_dataset("refined", data=np.asarray(k1, np.float32))
  os.replace(tmp, out_path)
  stats = dict(res.stats, described=len(needed), describe_s=round(describe_s, 3))
  stats["total_s"] = round(time.perf_counter() - t0, 3)
  write_stamp(out_path, STAGE, params, stats=stats)
  logger.info("refine %s: %s", out_path, stats)
  return out_path


def refined_database(db_path, refined_path, out_path, overwrite: bool = False) -> Path:
  """Stage 5a': a copy of the verified database `db_path` with the refined keypoints.

  The copy keeps the matches and the two-view geometries (inlier matches, configuration)
  verified on the merged keypoints; only the keypoint positions become the `refine_matches`
  output's `refined` ones (SequenceError naming the file if its `keypoints` are not the
  database's). Written atomically; skips when done. Returns out_path (for `run_mapping`).
  """
  db_path, out_path = Path(db_path), Path(out_path)
  verified = db_path.with_name(db_path.name + ".verified")
  if not verified.is_file():
    raise FileNotFoundError(f"{db_path} is not verified yet (no {verified.name})")
  params = dict(database=upstream_params(verified), refined=upstream_params(refined_path))
  if is_done(out_path, MAPPING_DB_STAGE, params, overwrite):
    return out_path
  remove_output(out_path)
  tmp = out_path.with_name(out_path.name + ".tmp")
  shutil.copyfile(db_path, tmp)
  try:
    moved = _move_keypoints(tmp, refined_path, db_path)
  except BaseException:
    tmp.unlink(missing_ok=True)
    raise
  os.replace(tmp, out_path)
  write_stamp(out_path, MAPPING_DB_STAGE, params, moved_keypoints=moved)
  logger.info("refined database %s: %d keypoints moved", out_path, moved)
  return out_path


def _move_keypoints(db_file: Path, refined_path, db_path: Path) -> int:
  """Replace the keypoints of db_file (a copy of db_path) by the refined ones; the count moved."""
  from .database import open_database

  db = open_database(db_file)
  moved = 0
  try:
    with h5py.File(refined_path, "r") as f:
      for image in db.read_all_images():
        if image.name not in f:
          raise SequenceError(f"refined keypoints {refined_path} have no image {image.name}")
        start = f[image.name]["keypoints"][()].astype(np.float32) + 0.5  # COLMAP convention
        stored = np.asarray(db.read_keypoints(image.image_id), np.float32)[:, :2]
        if stored.shape != start.shape or not np.allclose(stored, start, atol=1e-3):
          raise SequenceError(
            f"refined keypoints {refined_path} do not match image {image.name} of {db_path}"
          )
        refined = f[image.name]["refined"][()].astype(np.float32) + 0.5
        moved += int(np.any(refined != start, axis=1).sum())
        db.update_keypoints(image.image_id, refined)
  finally:
    db.close()
  return moved
