"""The camera-motion check before mapping (ddl_jax.sfm.motion) on the toy scene."""

from __future__ import annotations

import os
import shutil

import numpy as np
import pycolmap
import pytest
from sfm_toy import numpy_dense_match, oracle_describe_fn, write_toy_sequence

from ddl_jax.errors import ConfigError, SequenceError
from ddl_jax.sfm import KeypointConf, MappingConf, SfMConf, run_sfm
from ddl_jax.sfm.motion import check_motion, pair_motion

os.environ.setdefault("DDL_SFM_NO_PROGRESS", "1")
CONF = SfMConf(keypoints=KeypointConf(method="dog", max_keypoints=400), num_threads=1)


def _run(seq, out, conf=CONF):
  kw = dict(describe_fn=oracle_describe_fn(seq), match_fn=numpy_dense_match, export=False)
  return run_sfm(seq, out, "dense", conf, descriptor_tag="oracle", progress=False, **kw)


@pytest.fixture(scope="module")
def moving_run(tmp_path_factory):
  seq = write_toy_sequence(tmp_path_factory.mktemp("toy") / "seq", seed=1, frames=5)
  out = tmp_path_factory.mktemp("run") / "out"
  return seq, out, _run(seq, out)


def _reference_motion(db_path):
  """Per verified pair, the median inlier displacement, read through pycolmap."""
  db = pycolmap.Database.open(db_path)
  try:
    out = []
    for pair_id, geometry in zip(*db.read_two_view_geometries()):
      id0, id1 = pycolmap.pair_id_to_image_pair(pair_id)
      m = np.asarray(geometry.inlier_matches)
      if len(m):
        a, b = db.read_keypoints(id0)[m[:, 0], :2], db.read_keypoints(id1)[m[:, 1], :2]
        out.append(np.median(np.linalg.norm(a.astype(np.float64) - b, axis=1)))
    camera = db.read_all_cameras()[0]
    return np.sort(out), np.hypot(camera.width, camera.height)
  finally:
    db.close()


def test_pair_motion_agrees_with_pycolmap_s_reading(moving_run):
  seq, out, stats = moving_run
  db = out / "database.db"
  shutil.copyfile(db, out / "copy.db")  # pycolmap's open may touch the file
  ref, diagonal = _reference_motion(out / "copy.db")
  motion, diag = pair_motion(db)
  assert len(ref) >= 4 and diag == pytest.approx(diagonal)
  np.testing.assert_allclose(np.sort(motion), ref, rtol=1e-6)
  assert stats["motion"] == pytest.approx(ref.max() / diagonal, abs=1e-5)
  assert stats["motion_pairs"] == len(ref) and stats["registered"] == 5


def test_the_floor_is_a_share_of_the_diagonal(moving_run):
  _, out, stats = moving_run
  largest = stats["motion"]
  assert check_motion(out / "database.db", 0.99 * largest)["motion"] == stats["motion"]
  with pytest.raises(SequenceError, match=r"database\.db: the camera does not move"):
    check_motion(out / "database.db", 1.01 * largest)
  assert check_motion(out / "database.db", 0.0)["motion_pairs"] == stats["motion_pairs"]


def test_a_static_camera_stops_before_mapping(tmp_path):
  """Every frame the same view (a tripod): one error naming the database, no model."""
  seq = write_toy_sequence(tmp_path / "seq", seed=1, frames=5)
  gt = dict(np.load(seq / "ground_truth.npz"))
  rng = np.random.default_rng(0)
  first = seq / "images" / str(gt["names"][0])
  import cv2

  img = cv2.imread(str(first))
  for k, name in enumerate(gt["names"][1:], start=1):  # sensor noise: each frame its own pixels
    noisy = np.clip(img.astype(np.int16) + rng.integers(-2, 3, img.shape), 0, 255)
    cv2.imwrite(str(seq / "images" / str(name)), noisy.astype(np.uint8))
    shutil.copyfile(seq / "depth" / "00000000.npy", seq / "depth" / f"{k:08d}.npy")
  gt["cam_from_world"] = np.repeat(gt["cam_from_world"][:1], len(gt["names"]), axis=0)
  np.savez(seq / "ground_truth.npz", **gt)
  out = tmp_path / "out"
  with pytest.raises(SequenceError, match=r"database\.db: the camera does not move") as e:
    _run(seq, out)
  assert "\n" not in str(e.value)
  assert not (out / "sparse").exists() and not (out / "stats.json").exists()
  assert (out / "database.db.verified").is_file()  # the finished stages stay: a rerun resumes


def test_min_motion_is_checked():
  for bad in (-0.1, 1.0, True, "0.01"):
    with pytest.raises(ConfigError, match="min_motion"):
      MappingConf(min_motion=bad)


def test_the_reconstruct_flag_sets_the_floor():
  import argparse

  from ddl_jax import reconstruct

  args = argparse.Namespace(grid_step=None, window=None, refine=None, min_motion=0.0)
  assert reconstruct._sfm_conf(args).mapping.min_motion == 0.0
  args.min_motion = None
  assert reconstruct._sfm_conf(args).mapping.min_motion == MappingConf().min_motion == 0.007
