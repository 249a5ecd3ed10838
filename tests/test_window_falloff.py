"""The pair schedule of `MatchConf.window_falloff`: each frame's pairs end where its matches fall
off, nearest target first, for pairs listed either way; reruns and resumes give the same pairs."""

from __future__ import annotations

import json

import cv2
import h5py
import numpy as np
import pytest

from ddl_jax import sfm
from ddl_jax.errors import ConfigError
from ddl_jax.evaluation.sfm import method_conf, sfm_options
from ddl_jax.sequences import list_images, load_image
from ddl_jax.sfm import KeypointConf, MatchConf, PairConf, SfMConf

#: the fake matcher's cycle-consistent share by frame distance: 0.6 of the nearest pair's
#: (0.9) is 0.54, so with window_falloff=0.6 the pairs end before distance 3; 0.7 at distance 4
#: would pass again, which a schedule must not look at
SHARE = {1: 0.9, 2: 0.6, 3: 0.5, 4: 0.7}


@pytest.fixture()
def stages(tmp_path):
  """8 random 16x16 frames whose descriptors carry the frame index; a fake matcher."""
  seq = tmp_path / "seq"
  (seq / "images").mkdir(parents=True)
  rng = np.random.default_rng(0)
  for i in range(8):
    image = rng.integers(0, 255, (16, 16, 3), dtype=np.uint8)
    cv2.imwrite(str(seq / "images" / f"{i:08d}.png"), image)
  names = list_images(seq)
  frame_of = {load_image(seq, n).tobytes(): i for i, n in enumerate(names)}
  # cut: {"at": first frame after a cut, "share": of the pairs across it}, {"bad": a frame
  # or a set of frames that match nothing but each other (and a "friend", if given)},
  # {"into": a frame nothing matches into}; "pairs": {(source, target): share} overrides
  calls, cut = [], {}

  def describe(images):
    out = np.zeros(images.shape[:3] + (2,), np.float32)
    for b, im in enumerate(images):
      out[b, ..., 0] = frame_of[im.tobytes()]
    return out

  def match(desc_a, desc_b, points_a, cycle_threshold=3.0):
    fa, fb = (int(round(float(d[0, 0, 0]))) for d in (desc_a, desc_b))
    calls.append(abs(fb - fa))
    share = cut.get("pairs", {}).get((fa, fb), SHARE.get(abs(fb - fa), 0.0))
    if "at" in cut and (fa < cut["at"]) != (fb < cut["at"]):
      share = cut["share"]
    bad = cut.get("bad", ())
    bad = set(bad) if isinstance(bad, (set, tuple)) else {bad}
    if (fa in bad) != (fb in bad) and cut.get("friend") not in (fa, fb) or cut.get("into") == fb:
      share = 0.05
    n = len(points_a)
    return dict(
      points_b=np.asarray(points_a, np.int32),
      valid=np.arange(n) < int(round(share * n)),
      cycle_error=np.zeros(n, np.float32),
      score=np.ones(n, np.float32),
    )

  kp = sfm.extract_keypoints(
    seq, tmp_path / "kp.h5", KeypointConf(method="grid", grid_step=1, mask_margin=0)
  )

  def run(out, falloff, bidirectional=False, batch=2):
    pairs = sfm.make_pairs(
      names, out.with_suffix(".txt"), PairConf(window=4, bidirectional=bidirectional)
    )
    conf = MatchConf(window_falloff=falloff, pair_batch_size=batch, point_bucket=0)
    kw = dict(describe_fn=describe, conf=conf, match_fn=match, descriptor_tag="fake")
    raw = sfm.match_dense(seq, kp, pairs, out, **kw)
    stored = {(int(r["name0"][:8]), int(r["name1"][:8])) for r in sfm.dense.read_raw_matches(raw)}
    return stored, json.loads(sfm.common.stamp_path(raw).read_text())

  return names, run, calls, cut


def _expected(n: int, max_gap: int, bidirectional: bool) -> set:
  pairs = {(i, j) for i in range(n) for j in range(i + 1, min(n, i + max_gap + 1))}
  return pairs | {(j, i) for i, j in pairs} if bidirectional else pairs


def test_each_frames_pairs_end_where_the_matches_fall_off(stages, tmp_path):
  names, run, calls, _ = stages
  stored, stamp = run(tmp_path / "off.h5", 0.0)
  assert stored == _expected(8, 4, False)  # off: the whole window
  stored, stamp = run(tmp_path / "f6.h5", 0.6)
  assert stored == _expected(8, 2, False)
  assert stamp["num_pairs"] == len(stored) and stamp["params"]["window_falloff"] == 0.6
  for batch in (1, 3):  # the pair batches change the work, not the pairs
    assert run(tmp_path / f"b{batch}.h5", 0.6, batch=batch)[0] == stored
  both, _ = run(tmp_path / "bi.h5", 0.6, bidirectional=True)
  assert both == _expected(8, 2, True)  # the later frame's pairs back, nearest first too
  assert run(tmp_path / "f4.h5", 0.4)[0] == _expected(8, 4, False)  # 0.5 >= 0.4 * 0.9
  n = len(calls)
  assert run(tmp_path / "f6.h5", 0.6)[0] == stored and len(calls) == n  # skipped when done


def test_a_resumed_schedule_stores_the_same_pairs(stages, tmp_path, monkeypatch):
  names, run, calls, _ = stages
  want, _ = run(tmp_path / "whole.h5", 0.6)
  real_write = sfm.dense._write_pair
  written = []

  def killed(f, name0, name1, data, attrs):
    if len(written) == 5:
      raise KeyboardInterrupt("killed")
    written.append(name0)
    real_write(f, name0, name1, data, attrs)

  monkeypatch.setattr(sfm.dense, "_write_pair", killed)
  with pytest.raises(KeyboardInterrupt):
    run(tmp_path / "resumed.h5", 0.6)
  with h5py.File(tmp_path / "resumed.h5.partial", "r") as f:
    assert 0 < sum(1 for k in f) < len(want)
  monkeypatch.undo()
  assert run(tmp_path / "resumed.h5", 0.6)[0] == want


def test_no_frame_is_matched_across_a_cut(stages, tmp_path):
  """Frames 0-3 and 4-7 are two shots: the pairs across the cut keep 0.3 of the queries, so the
  nearest targets of frames 3 and 4 are 0.3 on one side and 0.9 on the other; that side goes.
  (Frame 5's pairs end at frame 3, across the cut, before frame 7: one schedule per frame.)"""
  names, run, calls, cut = stages
  cut.update(at=4, share=0.3)
  stored, _ = run(tmp_path / "cut.h5", 0.6, bidirectional=True)
  shot = _expected(4, 2, True)
  assert stored == (shot | {(i + 4, j + 4) for i, j in shot}) - {(5, 7)}
  for batch in (1, 3):
    assert run(tmp_path / f"cut{batch}.h5", 0.6, bidirectional=True, batch=batch)[0] == stored
  cut.update(share=0.6)  # not below 0.6 of the other side's nearest: the frames overlap
  across = run(tmp_path / "overlap.h5", 0.6, bidirectional=True)[0]
  assert {(3, 4), (4, 3)} <= across and across - stored


def test_one_bad_frame_is_no_cut(stages, tmp_path):
  """Frame 3 matches nothing (a dark frame, a glitch): the frames before it skip it (a sudden
  drop with good frames beyond) and the pairs bridge it from both sides; frame 4's nearest
  earlier target is weak, but frame 2 is not, so frame 4 keeps that side, and measures its
  targets against frame 5's share, not frame 3's: its pairs end where a clean frame's do.
  Skipped from both sides, frame 3 is left out: none of its own pairs is stored either."""
  names, run, calls, cut = stages
  want = {(i, j) for i, j in _expected(8, 2, True) if 3 not in (i, j)}
  clean, clean_stamp = run(tmp_path / "clean.h5", 0.6, bidirectional=True)
  cut.update(bad=3)
  stored, stamp = run(tmp_path / "bad.h5", 0.6, bidirectional=True)
  assert want <= stored and want <= clean
  assert {(2, 4), (4, 2), (1, 5)} <= stored  # across frame 3, both ways
  assert not {(4, 1), (4, 0)} & stored  # distance 3 (0.5) is below 0.6 of frame 5's 0.9
  assert not [p for p in stored if 3 in p]  # the bad frame left out, its own pairs too
  assert stamp["left_out"] == [names[3]] and stamp["num_pairs"] == len(stored)
  assert clean_stamp["left_out"] == []
  cut.clear()
  cut.update(into=3)  # frame 3's own matches are good: it is skipped, but not left out
  stored, stamp = run(tmp_path / "into.h5", 0.6, bidirectional=True)
  assert stamp["left_out"] == [] and {(3, 2), (3, 4)} <= stored
  assert not {(0, 3), (1, 3), (2, 3)} & stored
  for batch in (1, 3):
    assert run(tmp_path / f"bad{batch}.h5", 0.6, bidirectional=True, batch=batch)[0] == stored


def test_a_bad_frame_that_matches_a_frame_like_it_stays(stages, tmp_path):
  """Frame 3 fails into its neighbours but matches frame 1 (say, both dark under flickering
  gain): the others skip it from both sides, but it is no dark frame, so it stays with its
  pairs into frame 1."""
  names, run, calls, cut = stages
  cut.update(bad=3, friend=1)
  stored, stamp = run(tmp_path / "friend.h5", 0.6, bidirectional=True)
  assert stamp["left_out"] == [] and {(3, 1), (1, 3)} <= stored
  assert not {(2, 3), (4, 3), (5, 3)} & stored  # still skipped by the others
  cut.update(friend=0)  # frame 0 is 3 frames away: SHARE 0.5 is below the mark (0.54)
  assert run(tmp_path / "far.h5", 0.6, bidirectional=True)[1]["left_out"] == [names[3]]


def test_pairs_bridge_a_run_of_bad_frames(stages, tmp_path):
  """Frames 3 and 4 are bad (blurred): frame 5 skips them, and its later side ends at frame 7
  (0.3) before frame 5 has reached a good frame beyond them (frame 2, 0.8): the earlier side
  goes on, so the pairs bridge the bad frames; both are left out."""
  names, run, calls, cut = stages
  cut.update(bad={3, 4}, pairs={(5, 7): 0.3, (5, 2): 0.8})  # 3 and 4 match each other only
  stored, stamp = run(tmp_path / "bridge.h5", 0.6, bidirectional=True)
  assert {(5, 6), (5, 2), (5, 1)} <= stored and (5, 7) not in stored
  assert stamp["left_out"] == [names[3], names[4]]
  assert not [p for p in stored if {3, 4} & set(p)]


def test_frames_beyond_bad_frames_are_measured_against_frames_as_far(stages, tmp_path):
  """Frames 4 and 5 are bad (blurred); frame 6, beyond them, keeps less of frame 3's points
  (0.45) than the mark (0.54), but about as many as frame 0, as far on the other side (0.5):
  the later side is no cut, frame 3 skips 4 and 5, and keeps frame 6 (the bridge's pair);
  its next, frame 7, is below the mark again, and the pairs end there."""
  names, run, calls, cut = stages
  shares = {(3, 6): 0.45, (3, 7): 0.4, (3, 0): 0.5, (6, 3): 0.45, (7, 3): 0.4}
  cut.update(bad={4, 5}, pairs=shares)
  stored, stamp = run(tmp_path / "far.h5", 0.6, bidirectional=True)
  assert {(3, 2), (3, 1), (3, 6)} <= stored and not {(3, 7), (3, 0)} & stored
  assert stamp["left_out"] == [names[4], names[5]]
  cut.update(pairs={**shares, (3, 0): 0.8})  # frame 6 far below frame 0: a cut after 3
  stored = run(tmp_path / "cut.h5", 0.6, bidirectional=True)[0]
  assert (3, 6) not in stored and {(3, 2), (3, 1)} <= stored


def test_window_falloff_option_and_errors():
  assert MatchConf().window_falloff == 0.0 and "window_falloff" in SfMConf().flat()
  conf = method_conf(dict(sfm_options("video"), window_falloff=0.6), "ddl")
  assert conf.matching.window_falloff == 0.6
  for bad in (1.0, -0.1, "half"):
    with pytest.raises(ConfigError, match="window_falloff") as e:
      MatchConf(window_falloff=bad)
    assert "\n" not in str(e.value)
