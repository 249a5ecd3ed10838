"""Pair lists, fixed-shape correspondence sampling, examples, augmentation, validation pairs."""

import dataclasses

import numpy as np
import pytest
from data_helpers import expected_observations, make_sequence

from ddl_jax.data.augment import AugmentConfig, augment_image
from ddl_jax.data.colmap import load_sequence
from ddl_jax.data.pairs import (
  ValidationPairs,
  build_pair_list,
  common_points,
  make_pair_example,
  rim_distance,
  rim_weights,
  round_points,
  sample_correspondences,
  zoom_about_centre,
  zoom_points,
)
from ddl_jax.data.pipeline import PairExampleFn, PipelineConfig
from ddl_jax.errors import SequenceError


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
  gt = make_sequence(tmp_path_factory.mktemp("pairs"), n_frames=8, n_points=60, seed=5)
  return gt, load_sequence(gt["dir"])


def expected_by_point(gt, seq, i, j):
  """{point id: ((xi, yi), (xj, yj))} rounded ground-truth correspondences (pinhole formula)."""
  exp = expected_observations(gt, seq.height, seq.width, gt["mask"])
  ids_i = {pid for (k, pid) in exp if k == i}
  ids_j = {pid for (k, pid) in exp if k == j}
  out = {}
  for pid in ids_i & ids_j:
    a = np.floor(np.array(exp[(i, pid)]) + 0.5).astype(int)
    b = np.floor(np.array(exp[(j, pid)]) + 0.5).astype(int)
    out[pid] = (tuple(int(v) for v in a), tuple(int(v) for v in b))
  return out


def expected_pairs(gt, seq, i, j):
  """Set of ((xi, yi), (xj, yj)) rounded ground-truth correspondences."""
  return set(expected_by_point(gt, seq, i, j).values())


def test_round_points():
  np.testing.assert_array_equal(
    round_points(np.array([[-0.5, 0.49], [2.5, 3.4999]])), [[0, 0], [3, 3]]
  )
  assert round_points(np.zeros((3, 2))).dtype == np.int32


def test_pair_list_respects_range_and_skips_pairs_without_common_points(tmp_path):
  # Frames 0-2 see points A, frames 3-4 see points B only: pairs across the two groups share nothing.
  pts = np.array([[0.0, 0.0, 4.0], [0.2, 0.1, 4.0], [-0.2, 0.1, 5.0], [0.1, -0.1, 4.5]])
  gt = make_sequence(
    tmp_path,
    n_frames=5,
    points=pts,
    track_prob=1.0,
    mask=None,
    poses=np.repeat(np.eye(3, 4)[None], 5, axis=0),
  )
  # rewrite tracks: keep only points 0,1 in frames 0-2 and points 2,3 in frames 3-4
  import pycolmap

  rec = pycolmap.Reconstruction(str(gt["dir"] / "sparse/0"))
  for pid, keep in zip(gt["point_ids"], ([0, 1, 2], [0, 1, 2], [3, 4], [3, 4])):
    elements = [(e.image_id, e.point2D_idx) for e in rec.points3D[int(pid)].track.elements]
    for image_id, idx in elements:
      if image_id - 1 not in keep:
        rec.delete_observation(image_id, idx)
  rec.write(str(gt["dir"] / "sparse/0"))
  seq = load_sequence(gt["dir"])
  pairs = build_pair_list(seq, (1, 50))
  got = {(int(i), int(j)) for _, i, j, _ in pairs}
  assert got == {(0, 1), (0, 2), (1, 2), (3, 4)}
  assert all(c == 2 for c in pairs[:, 3])
  pairs = build_pair_list(seq, (2, 3))
  assert {(int(i), int(j)) for _, i, j, _ in pairs} == {(0, 2)}
  with pytest.raises(SequenceError, match="no common 3D point"):
    make_pair_example(seq, 0, 4, 10, np.random.default_rng(0))
  with pytest.raises(SequenceError, match="adjacent_range"):
    build_pair_list(seq, (0, 3))


def test_pair_list_counts(scene):
  gt, seq = scene
  pairs = build_pair_list(seq, (1, 3), min_common=1)
  for s, i, j, c in pairs:
    assert s == 0 and 1 <= j - i <= 3
    assert c == len(expected_by_point(gt, seq, int(i), int(j)))
  assert len(pairs) == sum(
    1 for i in range(8) for j in range(i + 1, min(8, i + 4)) if expected_by_point(gt, seq, i, j)
  )
  big = build_pair_list(seq, (1, 3), min_common=10**6)
  assert big.shape == (0, 4)


def test_sampling_fixed_shape_padding_and_determinism():
  xy_a = np.array([[1.2, 2.7], [5.0, 6.49], [9.5, 0.0]])
  xy_b = xy_a + 10.0
  ps, pt, valid = sample_correspondences(xy_a, xy_b, 5, np.random.default_rng(0))
  assert ps.shape == pt.shape == (5, 2) and valid.shape == (5,)
  assert ps.dtype == pt.dtype == np.int32 and valid.dtype == bool
  assert valid.tolist() == [True, True, True, False, False]
  assert {tuple(p) for p in ps[valid]} == {(1, 3), (5, 6), (10, 0)}
  np.testing.assert_array_equal(pt[valid], ps[valid] + 10)
  assert (ps[~valid] == 0).all()
  many = np.random.default_rng(1).uniform(0, 50, (40, 2))
  a = sample_correspondences(many, many + 1, 10, np.random.default_rng(3))
  b = sample_correspondences(many, many + 1, 10, np.random.default_rng(3))
  c = sample_correspondences(many, many + 1, 10, np.random.default_rng(4))
  for x, y in zip(a, b):
    np.testing.assert_array_equal(x, y)
  assert a[2].all() and len({tuple(p) for p in a[0]}) == 10
  assert not np.array_equal(a[0], c[0])


def test_example_correspondences_match_projection(scene):
  gt, seq = scene
  rng = np.random.default_rng(0)
  for i, j in [(0, 1), (2, 6), (7, 3)]:
    ex = make_pair_example(seq, i, j, 16, rng)
    assert ex["image_src"].shape == (64, 96, 3) and ex["image_src"].dtype == np.uint8
    assert ex["mask_src"].shape == (64, 96) and ex["mask_src"].dtype == np.uint8
    np.testing.assert_array_equal(ex["image_src"], gt["images"][i])
    np.testing.assert_array_equal(ex["image_tgt"], gt["images"][j])
    exp = expected_pairs(gt, seq, i, j)
    n_exp = len(expected_by_point(gt, seq, i, j))
    v = ex["valid"]
    assert v.sum() == min(16, n_exp) > 0
    got = [
      (tuple(a), tuple(b))
      for a, b in zip(ex["points_src"][v].tolist(), ex["points_tgt"][v].tolist())
    ]
    assert set(got) <= exp
    # sampled points lie inside the mask
    for x, y in ex["points_src"][v]:
      assert ex["mask_src"][y, x] == 1


def test_augmentation_deterministic_and_optional():
  rng = np.random.default_rng(0)
  img = rng.integers(0, 256, (32, 48, 3), dtype=np.uint8)
  mask = np.zeros((32, 48), np.uint8)
  mask[4:28, 6:40] = 1
  cfg = AugmentConfig(blur_prob=1.0)
  a = augment_image(img, np.random.default_rng(7), cfg, mask)
  b = augment_image(img, np.random.default_rng(7), cfg, mask)
  c = augment_image(img, np.random.default_rng(8), cfg, mask)
  np.testing.assert_array_equal(a, b)
  assert a.dtype == np.uint8 and a.shape == img.shape
  assert not np.array_equal(a, c) and not np.array_equal(a, img)
  np.testing.assert_array_equal(a[mask == 0], img[mask == 0])
  off = AugmentConfig(
    brightness=0, contrast=0, gamma=0, hue=0, saturation=0, blur_prob=0, noise_std=0
  )
  np.testing.assert_array_equal(augment_image(img, np.random.default_rng(1), off), img)
  bright = augment_image(
    np.full((8, 8, 3), 100, np.uint8),
    np.random.default_rng(2),
    AugmentConfig(
      brightness=0.2, contrast=0, gamma=0, hue=0, saturation=0, blur_prob=0, noise_std=0
    ),
  )
  assert len(np.unique(bright)) == 1 and bright[0, 0, 0] != 100


def test_validation_pairs_are_fixed(scene):
  gt, seq = scene
  v1 = ValidationPairs.build([seq], adjacent_range=(1, 2), sampling_size=50, seed=3)
  v2 = ValidationPairs.build([seq], adjacent_range=(1, 2), sampling_size=50, seed=3)
  v3 = ValidationPairs.build([seq], adjacent_range=(1, 2), sampling_size=50, seed=4)
  assert len(v1) == len(v2) > 0
  np.testing.assert_array_equal(v1.pairs, v2.pairs)
  np.testing.assert_array_equal(v1.points_src, v2.points_src)
  assert not np.array_equal(v1.points_src, v3.points_src)
  assert all(1 <= j - i <= 2 for _, i, j, _ in v1.pairs)
  assert not v1.valid.all()  # fewer than 50 common points -> padding
  ex = v1[0]
  _, i, j, _ = v1.pairs[0]
  got = {
    (tuple(a), tuple(b))
    for a, b in zip(ex["points_src"][ex["valid"]].tolist(), ex["points_tgt"][ex["valid"]].tolist())
  }
  assert got == expected_pairs(gt, seq, int(i), int(j))  # all of them (fewer than 50)
  assert ex["valid"].sum() == len(expected_by_point(gt, seq, int(i), int(j)))
  batches = list(v1.batches(4))
  assert len(batches) == -(-len(v1) // 4)
  assert all(
    b["image_src"].shape == (4, 64, 96, 3) and b["valid"].shape == (4, 50) for b in batches
  )
  n_pad = 4 * len(batches) - len(v1)
  if n_pad:
    assert not batches[-1]["valid"][4 - n_pad :].any()
  sub = ValidationPairs.build([seq], adjacent_range=(1, 2), sampling_size=5, seed=0, max_pairs=3)
  assert len(sub) == 3


def test_rim_distance_against_brute_force():
  yy, xx = np.mgrid[:40, :50]
  mask = ((xx - 24.5) ** 2 + (yy - 19.5) ** 2 < 17.0**2).astype(np.uint8)
  mask[:, :3] = 1  # a strip touching the frame's left edge: the edge itself is not rim
  d = rim_distance(mask)
  out = np.argwhere(mask == 0)
  inside = np.argwhere(mask > 0)
  exact = np.sqrt(((inside[:, None, :] - out[None, :, :]) ** 2).sum(-1)).min(1)
  got = d[inside[:, 0], inside[:, 1]]
  assert d.shape == mask.shape and (d[mask == 0] == 0).all()
  # OpenCV's 5x5 L2 approximation: within 2 % (plus rounding) of the exact distance
  np.testing.assert_allclose(got, exact, rtol=0.02, atol=0.05)
  assert rim_distance(np.ones((5, 6))).min() > 1e3  # no outside pixel: far from any rim
  with pytest.raises(SequenceError, match="rim_distance needs an"):
    rim_distance(np.ones((4, 4, 3)))


def test_rim_weights_mark_a_source_or_target_near_the_rim():
  dist = np.tile(np.arange(10, dtype=np.float32), (6, 1))  # distance = x
  src = np.array([[1.0, 2.0], [7.0, 2.0], [7.0, 3.0], [8.6, 1.0], [2.4, 4.0]])
  tgt = np.array([[8.0, 2.0], [2.0, 2.0], [7.0, 3.0], [8.4, 9.0], [2.6, -3.0]])
  w = rim_weights(dist, src, tgt, band=3.0, weight=5.0)
  # near source / near target / neither / neither (rounded to x = 9 and 8) / x rounds 2 and 3
  np.testing.assert_array_equal(w, [5.0, 5.0, 1.0, 1.0, 5.0])
  with pytest.raises(SequenceError, match="rim weight must be > 0"):
    rim_weights(dist, src, tgt, 3.0, 0.0)


def _inclusion_probability_two_draws(p):
  """P(item i is among two successive draws without replacement), from the definition."""
  p = np.asarray(p, np.float64)
  q = np.empty_like(p)
  for i in range(p.size):
    q[i] = p[i] + sum(p[j] * p[i] / (1 - p[j]) for j in range(p.size) if j != i)
  return q


def test_weighted_sampling_follows_the_weights():
  xy = np.arange(12, dtype=np.float64).reshape(6, 2) * 3
  w = np.array([4.0, 1.0, 1.0, 4.0, 1.0, 2.0])
  rng = np.random.default_rng(0)
  n = 8000
  counts = np.zeros(6)
  for _ in range(n):
    ps, _, valid = sample_correspondences(xy, xy + 1, 2, rng, weights=w)
    assert valid.all() and len({tuple(v) for v in ps}) == 2
    counts[ps[:, 0] // 6] += 1  # x = 6 k identifies item k
  expect = _inclusion_probability_two_draws(w / w.sum())
  sigma = np.sqrt(expect * (1 - expect) / n)
  assert np.all(np.abs(counts / n - expect) < 5 * sigma), (counts / n, expect)
  for bad in (np.ones(5), np.array([1.0, 1, 1, 0, 1, 1]), np.array([1.0, 1, 1, np.nan, 1, 1])):
    with pytest.raises(SequenceError, match="sampling weights must be 6 finite positive"):
      sample_correspondences(xy, xy, 3, rng, weights=bad)


def test_pipeline_draws_near_rim_correspondences_more_often(scene):
  _, seq = scene
  pairs = build_pair_list(seq, (1, 3))
  dist = rim_distance(seq.mask)
  band = 8.0

  def near_share(cfg, n=150):
    fn = PairExampleFn([seq], pairs, cfg)
    near = total = 0
    for k in range(n):
      ex = fn(k, np.random.default_rng(k))
      v = ex["valid"]
      d = np.minimum(
        dist[ex["points_src"][v, 1], ex["points_src"][v, 0]],
        dist[ex["points_tgt"][v, 1], ex["points_tgt"][v, 0]],
      )
      near += int((d < band).sum())
      total += int(v.sum())
    return near / total

  base = PipelineConfig(sampling_size=6, adjacent_range=(1, 3), augment=None, random_swap=False)
  # the share of near-rim correspondences among all candidates of the pairs used
  cand = []
  for _, i, j, _ in pairs:
    a, b, _ = common_points(seq, int(i), int(j))
    cand.append(rim_weights(dist, a, b, band, 2.0) == 2.0)
  cand = np.concatenate(cand)
  assert 0.1 < cand.mean() < 0.7  # the scene has both kinds
  plain = near_share(base)
  weighted = near_share(dataclasses.replace(base, rim_band=band, rim_weight=6.0))
  assert weighted > plain + 0.15, (plain, weighted)
  # a weight of 1 leaves the stream exactly as without a band
  fn1 = PairExampleFn([seq], pairs, dataclasses.replace(base, rim_band=band, rim_weight=1.0))
  fn0 = PairExampleFn([seq], pairs, base)
  for k in range(5):
    a, b = fn1(k, np.random.default_rng(k)), fn0(k, np.random.default_rng(k))
    np.testing.assert_array_equal(a["points_src"], b["points_src"])
  with pytest.raises(SequenceError, match="rim_band must be >= 0 and rim_weight > 0"):
    PairExampleFn([seq], pairs, dataclasses.replace(base, rim_band=band, rim_weight=-1.0))


def _ramp_images(n, h, w):
  """Frames whose red value is 2 x and green 2 y: a pixel's colour tells where it came from."""
  yy, xx = np.mgrid[:h, :w]
  one = np.stack([2 * xx, 2 * yy, np.full_like(xx, 128)], -1).astype(np.uint8)
  return np.repeat(one[None], n, 0)


def test_zoom_about_centre_moves_content_and_points_alike():
  h, w = 64, 96
  img = _ramp_images(1, h, w)[0]
  yy, xx = np.mgrid[:h, :w]
  mask = ((xx - 47.5) ** 2 / 44.0**2 + (yy - 31.5) ** 2 / 30.0**2 < 1).astype(np.uint8)
  z = zoom_about_centre(img, mask, 1.25)
  assert z.shape == img.shape and z.dtype == np.uint8 and (z[mask == 0] == 0).all()
  # each pixel inside shows the content of c + (p - c) / 1.25 (a linear ramp: bilinear is exact)
  src_x = 47.5 + (xx - 47.5) / 1.25
  src_y = 31.5 + (yy - 31.5) / 1.25
  inside = mask > 0
  np.testing.assert_allclose(z[..., 0][inside] / 2.0, src_x[inside], atol=0.51)
  np.testing.assert_allclose(z[..., 1][inside] / 2.0, src_y[inside], atol=0.51)
  # zoom_points sends those sources back to the pixels
  back = zoom_points(np.stack([src_x[inside], src_y[inside]], 1), h, w, 1.25)
  np.testing.assert_allclose(back, np.stack([xx[inside], yy[inside]], 1), atol=1e-9)
  np.testing.assert_array_equal(zoom_about_centre(img, mask, 1.0)[inside], img[inside])
  with pytest.raises(SequenceError, match="zoom scale must be >= 1"):
    zoom_about_centre(img, mask, 0.9)


def test_pipeline_zoom_moves_the_target_points_with_the_target_frame(tmp_path):
  h, w = 64, 96
  gt = make_sequence(tmp_path, n_frames=6, n_points=80, seed=2, images=_ramp_images(6, h, w))
  seq = load_sequence(gt["dir"])
  pairs = build_pair_list(seq, (1, 2))
  cfg = PipelineConfig(
    sampling_size=8,
    adjacent_range=(1, 2),
    augment=None,
    random_swap=False,
    zoom_prob=1.0,
    zoom_max=1.3,
  )
  fn = PairExampleFn([seq], pairs, cfg)
  c = np.array([(w - 1) / 2, (h - 1) / 2])
  scales = []
  for k in range(12):
    ex = fn(k, np.random.default_rng(k))
    _, i, j, _ = (int(v) for v in pairs[k % len(pairs)])
    xy_i, xy_j, _ = common_points(seq, i, j)
    v = ex["valid"]
    ps, pt = ex["points_src"][v], ex["points_tgt"][v]
    assert v.sum() >= 4
    # the original target of each sampled source (sources are not moved)
    src_r = round_points(xy_i)
    orig = np.array([xy_j[np.flatnonzero((src_r == p).all(1))[0]] for p in ps])
    d = orig - c
    s = float((((pt - c) * d).sum()) / (d * d).sum())  # least-squares zoom
    assert 1.0 - 0.02 <= s <= 1.3 + 0.02
    # within rounding (0.5 px) plus the fitted zoom's own error
    np.testing.assert_array_less(np.abs(pt - (c + s * d)), 0.8)
    assert (seq.mask[pt[:, 1], pt[:, 0]] > 0).all()
    # the target frame's content moved with them: the colour at each target tells the original spot
    col = ex["image_tgt"][pt[:, 1], pt[:, 0], :2].astype(np.float64) / 2.0
    np.testing.assert_allclose(col, orig, atol=1.0)
    np.testing.assert_array_equal(ex["image_src"], seq.image(i))
    scales.append(s)
  assert sum(s > 1.02 for s in scales) >= 6
  with pytest.raises(SequenceError, match="zoom_prob must be in"):
    PairExampleFn([seq], pairs, dataclasses.replace(cfg, zoom_max=0.8))
