"""Pair selection from the images (keyframes by measured motion) and the mapper's relaxed retries."""

import json

import cv2
import numpy as np
import pytest

from ddl_jax.sfm import PairConf
from ddl_jax.sfm.mapping import relaxed_init
from ddl_jax.sfm.pairs import keyframe_pairs, make_pairs, read_pairs, select_keyframes

H, W = 64, 80


def _patch_describe(images):
  """(B,H,W,3) -> (B,H,W,25): unit 5x5 grey patches (exact matches under translation)."""
  out = []
  for img in np.asarray(images):
    g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32)
    g = np.pad(g, 2, mode="reflect")
    d = np.stack([g[dy : dy + H, dx : dx + W] for dy in range(5) for dx in range(5)], -1)
    d -= d.mean(-1, keepdims=True)
    out.append(d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-6))
  return np.stack(out)


def _translated_sequence(root, offsets):
  """Frames cropped from one smooth random texture at horizontal `offsets` (px)."""
  rng = np.random.default_rng(3)
  tex = cv2.GaussianBlur(rng.uniform(0, 255, (H + 8, W + 64, 3)).astype(np.float32), (0, 0), 1.2)
  (root / "images").mkdir(parents=True)
  for k, dx in enumerate(offsets):
    frame = np.clip(tex[4 : 4 + H, 4 + dx : 4 + dx + W], 0, 255).astype(np.uint8)
    cv2.imwrite(str(root / "images" / f"{k:04d}.png"), frame)
  return root


def _expected_keyframes(offsets, motion_px):
  keys = [0]
  for k in range(1, len(offsets)):
    if abs(offsets[k] - offsets[keys[-1]]) >= motion_px:
      keys.append(k)
  return keys


def test_keyframes_follow_the_measured_motion(tmp_path):
  # slow motion (1 px a frame), a pause of four identical frames, then faster motion
  offsets = [0, 1, 2, 3, 4, 5, 6, 6, 6, 6, 6, 9, 12, 15, 18]
  seq = _translated_sequence(tmp_path / "seq", offsets)
  names = sorted(p.name for p in (seq / "images").iterdir())
  conf = PairConf(window=1, keyframes=True, keyframe_motion=3.0 / np.hypot(H, W), probe_step=8)
  keys, log = select_keyframes(seq, names, _patch_describe, conf, progress=False)
  assert keys == _expected_keyframes(offsets, 3.0) == [0, 3, 6, 11, 12, 13, 14]
  # the measured motion is the true shift from the last keyframe, as a share of the diagonal
  diag = np.hypot(H, W)
  np.testing.assert_allclose([m["motion"] * diag for m in log[:3]], [1, 2, 3], atol=0.01)
  assert all(m["overlap"] > 0.6 for m in log)
  out = make_pairs(
    names, tmp_path / "pairs.txt", conf, seq_dir=seq, describe_fn=_patch_describe, progress=False
  )
  got = set(read_pairs(out, names))
  want = {(i, i + 1) for i in range(len(names) - 1)} | set(keyframe_pairs(keys, 2, len(names)))
  assert got == want and (0, 6) in got and (6, 12) in got  # pairs across the pause
  assert (6, 10) in got and (10, 11) in got  # a paused frame with its keyframes either side
  stamp = json.loads((tmp_path / "pairs.txt.meta.json").read_text())
  assert stamp["keyframes"] == keys
  with pytest.raises(ValueError, match="keyframes needs"):
    make_pairs(names, tmp_path / "p2.txt", conf)


def test_keyframe_pairs():
  assert keyframe_pairs([0, 3, 5], 1, 7) == [
    (0, 1),
    (0, 2),
    (0, 3),
    (1, 3),
    (2, 3),
    (3, 4),
    (3, 5),
    (4, 5),
    (5, 6),
  ]
  assert keyframe_pairs([0, 3, 5], 2, 6)[:4] == [(0, 1), (0, 2), (0, 3), (0, 5)]


def test_keyframe_on_lost_overlap(tmp_path):
  # the view jumps by more than the probe's reach: overlap falls, the frame becomes a keyframe
  offsets = [0, 1, 40, 41]
  seq = _translated_sequence(tmp_path / "seq", offsets)
  names = sorted(p.name for p in (seq / "images").iterdir())
  conf = PairConf(keyframes=True, keyframe_motion=0.5, min_overlap=0.7, probe_step=8)
  keys, log = select_keyframes(seq, names, _patch_describe, conf, progress=False)
  assert log[1]["overlap"] < 0.7 and keys == [0, 2]


def test_relaxed_initialisation():
  a, n = "mapper.init_min_tri_angle", "mapper.init_min_num_inliers"
  # no initial pair: COLMAP relaxed to 4 deg / 25 itself; the retry resumes one angle halving below
  assert relaxed_init({}, no_initial_pair=True) == {a: 2.0, n: 25}
  assert relaxed_init({a: 2.0, n: 25}, no_initial_pair=True) == {a: 2.0, n: 25}  # the floor
  # a model too small to keep (or a crash): both halved, as many times as it happens
  assert relaxed_init(None, no_initial_pair=False) == {a: 8.0, n: 50}
  assert relaxed_init({a: 8.0, n: 50}, no_initial_pair=False) == {a: 4.0, n: 25}
  assert relaxed_init({a: 4.0, n: 25}, no_initial_pair=False) == {a: 2.0, n: 25}
  assert relaxed_init({a: 8.0, n: 50}, no_initial_pair=True) == {a: 2.0, n: 25}
  assert isinstance(relaxed_init({}, False)[n], int)
  # what the caller set stays as set, and the other threshold is relaxed from its value
  assert relaxed_init({}, False, {a: 12.0}) == {n: 50}
  assert relaxed_init({}, True, {n: 400}) == {a: 2.0}
  assert relaxed_init({}, False, {a: 32.0, "mapper.ba_refine_focal_length": False}) == {n: 50}
