"""Over-exposed pixels (`MatchConf.saturation`) are neither source points nor match targets."""

from __future__ import annotations

import argparse

import cv2
import numpy as np
import pytest

from ddl_jax import reconstruct, sfm
from ddl_jax.errors import ConfigError
from ddl_jax.evaluation.sfm import method_conf, sfm_options
from ddl_jax.sequences import list_images, saturated_pixels
from ddl_jax.sfm import KeypointConf, MatchConf, PairConf, SfMConf

H, W, GLARE = 24, 24, 2  # frame GLARE's rows 0-9 are white


def test_saturated_pixels_needs_every_channel_and_grows():
  image = np.full((9, 9, 3), 100, np.uint8)
  image[4, 4] = 255
  image[0, 0] = (255, 255, 249)  # one channel below the level: not over-exposed
  sat = saturated_pixels(image, 250, grow=2)
  yy, xx = np.mgrid[:9, :9]
  np.testing.assert_array_equal(sat, (yy - 4) ** 2 + (xx - 4) ** 2 <= 4)
  np.testing.assert_array_equal(saturated_pixels(image, 250, grow=0), (yy == 4) & (xx == 4))
  assert saturated_pixels(image, 0) is None
  assert saturated_pixels(np.full((4, 4, 3), 249, np.uint8), 250) is None
  with pytest.raises(ValueError, match="uint8"):
    saturated_pixels(image.astype(np.float32), 250)


@pytest.fixture()
def matched(tmp_path):
  """run(saturation, rows): 4 textured frames (values below 200), frame GLARE white in rows
  0..rows-1, matched with a fake matcher that sends every point to the same pixel, all
  cycle-consistent; {(i, j): stored pair}."""

  def match(desc_a, desc_b, points_a, cycle_threshold=3.0):
    n = len(points_a)
    return dict(
      points_b=np.asarray(points_a, np.int32),
      valid=np.ones(n, bool),
      cycle_error=np.zeros(n, np.float32),
      score=np.ones(n, np.float32),
    )

  def run(saturation, rows=10):
    seq = tmp_path / f"seq{rows}"
    if not seq.is_dir():
      (seq / "images").mkdir(parents=True)
      rng = np.random.default_rng(0)
      for i in range(4):
        image = rng.integers(0, 200, (H, W, 3), dtype=np.uint8)
        if i == GLARE:
          image[:rows] = 255
        cv2.imwrite(str(seq / "images" / f"{i:08d}.png"), image)
    names = list_images(seq)
    kp = sfm.extract_keypoints(
      seq, seq / "kp.h5", KeypointConf(method="grid", grid_step=1, mask_margin=0)
    )
    pairs = sfm.make_pairs(names, seq / "pairs.txt", PairConf(window=3, bidirectional=True))
    out = seq / f"matches{saturation}.h5"
    conf = MatchConf(saturation=saturation, point_bucket=0)
    describe = lambda images: np.zeros(images.shape[:3] + (2,), np.float32)  # noqa: E731
    sfm.match_dense(seq, kp, pairs, out, describe_fn=describe, conf=conf, match_fn=match)
    return {(int(r["name0"][:8]), int(r["name1"][:8])): r for r in sfm.dense.read_raw_matches(out)}

  return run


def test_no_source_or_target_on_overexposed_pixels(matched):
  by_pair = matched(250)
  assert len(by_pair) == 12  # every pair both ways
  white = 10 + 2  # rows 0-9, grown by 2 px
  for (i, j), r in by_pair.items():
    for frame, pts in ((i, r["points0"]), (j, r["points1"])):
      if frame == GLARE:
        assert pts[:, 1].min() == white
    assert len(r["points0"]) == ((H - white) * W if GLARE in (i, j) else H * W)
    # the share of the source's queries that found a target: not those sent onto the white rows
    assert r["inlier_ratio"] == pytest.approx((H - white) / H if j == GLARE else 1.0)
    assert r["n_query"] == (H - white) * W if i == GLARE else H * W
  off = matched(0)
  assert all(len(r["points0"]) == H * W for r in off.values())


def test_saturation_option_and_errors():
  assert MatchConf().saturation == 250 and SfMConf.named("video").matching.saturation == 250
  assert method_conf(dict(sfm_options("video"), saturation=240), "ddl").matching.saturation == 240
  args = argparse.Namespace(grid_step=None, window=None, refine=None, min_motion=None, saturation=0)
  assert reconstruct._sfm_conf(args).matching.saturation == 0
  with pytest.raises(ConfigError, match="saturation"):
    MatchConf(saturation=300)
  with pytest.raises(ConfigError, match="saturation"):
    MatchConf(saturation=-1)


def test_a_white_frame_matches_nothing(matched):
  by_pair = matched(250, rows=H)
  assert len(by_pair) == 12
  for (i, j), r in by_pair.items():
    if GLARE in (i, j):
      assert len(r["points0"]) == 0 and r["inlier_ratio"] == 0.0
    else:
      assert len(r["points0"]) == H * W
