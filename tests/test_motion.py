"""The camera-motion check before mapping (ddl_jax.sfm.motion) on the toy scene."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pycolmap
import pytest
from sfm_toy import numpy_dense_match, oracle_describe_fn, world_points, write_toy_sequence

from ddl_jax.errors import ConfigError, SequenceError
from ddl_jax.geometry import project
from ddl_jax.sfm import KeypointConf, MappingConf, SfMConf, run_sfm
from ddl_jax.sfm.motion import (
  PROBE_GRID,
  check_motion,
  check_motion_early,
  pair_motion,
  probe_motion,
  probe_pairs,
)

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


def _static_sequence(path):
  """The toy scene filmed from its first pose only (a tripod), with sensor noise per frame."""
  import cv2

  seq = write_toy_sequence(path, seed=1, frames=5)
  gt = dict(np.load(seq / "ground_truth.npz"))
  rng = np.random.default_rng(0)
  img = cv2.imread(str(seq / "images" / str(gt["names"][0])))
  for k, name in enumerate(gt["names"][1:], start=1):  # each frame its own pixels
    noisy = np.clip(img.astype(np.int16) + rng.integers(-2, 3, img.shape), 0, 255)
    cv2.imwrite(str(seq / "images" / str(name)), noisy.astype(np.uint8))
    shutil.copyfile(seq / "depth" / "00000000.npy", seq / "depth" / f"{k:08d}.npy")
  gt["cam_from_world"] = np.repeat(gt["cam_from_world"][:1], len(gt["names"]), axis=0)
  np.savez(seq / "ground_truth.npz", **gt)
  return seq


def test_a_static_camera_stops_before_matching(tmp_path):
  """Every frame the same view: the probe stops the run with one line naming the sequence,
  before any matching."""
  seq = _static_sequence(tmp_path / "seq")
  out = tmp_path / "out"
  with pytest.raises(SequenceError, match=r"seq: the camera does not move.*probed") as e:
    _run(seq, out)
  assert "\n" not in str(e.value)
  assert not (out / "dense_matches.h5").exists() and not (out / "database.db").exists()


def test_without_the_probe_the_verified_pairs_stop_it(tmp_path):
  seq = _static_sequence(tmp_path / "seq")
  out = tmp_path / "out"
  conf = CONF.replace(mapping=dict(motion_probe=False))
  with pytest.raises(SequenceError, match=r"database\.db: the camera does not move") as e:
    _run(seq, out, conf)
  assert "\n" not in str(e.value)
  assert not (out / "sparse").exists() and not (out / "stats.json").exists()
  assert (out / "database.db.verified").is_file()  # the finished stages stay: a rerun resumes


def test_probe_pairs_span_every_stretch_of_the_window():
  assert probe_pairs(7, 4) == [(0, 2), (0, 4), (2, 4), (2, 6), (4, 6)]
  assert probe_pairs(2, 10) == [(0, 1)] and probe_pairs(1, 10) == []
  assert probe_pairs(4, 1) == [(0, 1), (1, 2), (2, 3)]
  for n, w in ((30, 10), (68, 10), (20, 30), (9, 3)):
    pairs = probe_pairs(n, w)
    assert all(0 <= i < j < n and j - i <= w for i, j in pairs)
    for t in range(n - 1):  # each frame step is inside a pair of the longest span available
      assert any(i <= t < j and j - i == min(w, n - 1 - i) for i, j in pairs)


def _true_motion(seq, pairs):
  """Largest median true displacement (px) of the probe's grid points over `pairs`."""
  gt = np.load(seq / "ground_truth.npz")
  largest = 0.0
  for i, j in pairs:
    world, valid = world_points(seq, i)
    h, w = valid.shape
    ys, xs = np.mgrid[:h:PROBE_GRID, :w:PROBE_GRID]
    ok = valid[ys, xs]
    uv, z = project(gt["K"], gt["cam_from_world"][j], world[ys[ok], xs[ok]])
    inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    d = uv[inside] - np.stack([xs[ok], ys[ok]], -1)[inside]
    largest = max(largest, float(np.median(np.hypot(d[:, 0], d[:, 1]))))
  return largest, float(np.hypot(h, w))


def test_the_probe_measures_the_true_motion(moving_run):
  seq, _, stats = moving_run
  window = CONF.pairs.window
  probe = probe_motion(seq, oracle_describe_fn(seq), window, 4.0, numpy_dense_match, False)
  truth_px, diagonal = _true_motion(seq, probe_pairs(5, window))
  assert probe["pairs"] == probe["probed"] == len(probe_pairs(5, window)) and truth_px > 5
  assert probe["motion"] * diagonal == pytest.approx(truth_px, abs=1.0)
  assert stats["motion_probe"] == pytest.approx(probe["motion"], abs=1e-5)


def test_a_rerun_reads_the_probe_and_decides_again(moving_run):
  seq, out, stats = moving_run

  def boom(*a, **k):
    raise AssertionError("the probe was re-run")

  window, max_error = CONF.pairs.window, stats["params"]["verification_options"]["ransac.max_error"]
  args = (seq, out / "motion_probe.json", boom, window, max_error)
  kw = dict(descriptor_tag="oracle", match_fn=numpy_dense_match, progress=False)
  assert check_motion_early(*args, 0.0, **kw) == {"motion_probe": stats["motion_probe"]}
  with pytest.raises(SequenceError, match=r"seq: the camera does not move: .* \d+ probed"):
    check_motion_early(*args, 1.01 * stats["motion_probe"], **kw)
  with pytest.raises(AssertionError, match="re-run"):  # other parameters: measured again
    check_motion_early(seq, out / "motion_probe.json", boom, window + 1, max_error, 0.0, **kw)


def test_the_probe_holds_few_descriptor_maps(tmp_path):
  """A long video's probe keeps the maps of the frames still to pair, not of every frame."""
  import weakref

  seq = _static_sequence(tmp_path / "seq")
  for k in range(5, 40):  # 40 frames: the toy's five, repeated
    shutil.copyfile(seq / "images" / f"{k % 5:08d}.png", seq / "images" / f"{k:08d}.png")
  maps, alive = [], []

  def describe(images):
    d = np.full(np.asarray(images).shape[:3] + (4,), 0.5, np.float32)  # owns its data
    maps.append(weakref.ref(d))
    return d

  def match(a, b, points):
    alive.append(sum(r() is not None for r in maps))
    return numpy_dense_match(a, b, points)

  res = probe_motion(seq, describe, 10, 4.0, match, False)
  assert res["probed"] == len(probe_pairs(40, 10)) and len(maps) > 12
  assert max(alive) <= 6, (max(alive), len(maps))


def test_a_probe_without_evidence_does_not_stop(tmp_path, caplog):
  """Descriptors that match nothing consistently: no pair measured, the run goes on."""
  seq = _static_sequence(tmp_path / "seq")
  rng = np.random.default_rng(0)

  def noise(images):
    d = rng.normal(size=np.asarray(images).shape[:3] + (16,)).astype(np.float32)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)

  out = tmp_path / "motion_probe.json"
  res = check_motion_early(seq, out, noise, 4, 4.0, 0.5, match_fn=numpy_dense_match, progress=False)
  assert res == {"motion_probe": None}
  assert json.loads(out.read_text()) == {
    "motion": None,
    "pairs": 0,
    "probed": len(probe_pairs(5, 4)),
  }
  n = len(probe_pairs(5, 4))
  assert any(f"none of {n} probed frame pairs" in r.getMessage() for r in caplog.records)


def test_min_motion_is_checked():
  for bad in (-0.1, 1.0, True, "0.01"):
    with pytest.raises(ConfigError, match="min_motion"):
      MappingConf(min_motion=bad)


def test_the_reconstruct_flag_sets_the_floor():
  import argparse

  from ddl_jax import reconstruct

  args = argparse.Namespace(
    grid_step=None, window=None, refine=None, min_motion=0.0, saturation=None
  )
  assert reconstruct._sfm_conf(args).mapping.min_motion == 0.0
  args.min_motion = None
  assert reconstruct._sfm_conf(args).mapping.min_motion == MappingConf().min_motion == 0.007


@pytest.mark.parametrize(
  "extra, span",
  [({}, 2), (dict(matching=dict(adaptive=True, adaptive_max_extra=7)), 9), (dict(kf=1), 4)],
)
def test_the_probe_spans_the_farthest_pairs_the_run_may_match(moving_run, tmp_path, extra, span):
  """Window 2; adaptive search: 7 more; keyframes: any two of the 5 frames."""
  conf = CONF.replace(mapping=dict(min_motion=0.99), pairs=dict(window=2, keyframes="kf" in extra))
  if "matching" in extra:
    conf = conf.replace(matching=extra["matching"])
  with pytest.raises(SequenceError, match="probed"):  # the floor stops it at the probe
    _run(moving_run[0], tmp_path / "out", conf)
  stamp = json.loads((tmp_path / "out" / "motion_probe.json.meta.json").read_text())
  assert stamp["params"]["window"] == span
