"""The certified coarse-to-fine matcher gives exhaustive `dense_match`'s answers."""

import numpy as np
import pytest

import ddl_jax
from ddl_jax import fast_matching as fm
from ddl_jax.errors import DDLError

KEYS = {"points_b", "valid", "cycle_error", "score", "points_a_back"}


def _unit(x):
  return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def _blur(x, sigma):
  r = int(3 * sigma)
  k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
  k /= k.sum()
  for ax in (0, 1):
    x = np.apply_along_axis(lambda v: np.convolve(v, k, mode="same"), ax, x)
  return x


def _smooth_pair(seed, h=36, w=44, c=24, noise=0.6, rank=6):
  """Smooth random maps of low rank plus detail (as learned maps: a few main directions);
  B is A shifted by (2, 3) px, plus noise."""
  rng = np.random.default_rng(seed)
  mix = rng.standard_normal((rank, c))
  a = _blur(rng.standard_normal((h + 8, w + 8, rank)), 1.5)[4:-4, 4:-4] @ mix
  a = _unit(_unit(a) + 0.25 * _unit(rng.standard_normal((h, w, c))))
  b = np.roll(a, (2, 3), (0, 1)) + noise / np.sqrt(c) * rng.standard_normal((h, w, c))
  pts = np.stack([rng.integers(0, w, 400), rng.integers(0, h, 400)], -1).astype(np.float32)
  return a, _unit(b), pts


def _same(o, ref):
  """Decision and target identical (and the back-match, its distance and the score)."""
  assert set(ref) <= set(o)
  np.testing.assert_array_equal(o["points_b"], ref["points_b"])
  np.testing.assert_array_equal(o["valid"], ref["valid"])
  np.testing.assert_array_equal(o["points_a_back"], ref["points_a_back"])
  np.testing.assert_array_equal(o["cycle_error"], ref["cycle_error"])
  np.testing.assert_allclose(o["score"], ref["score"], atol=1e-5)


@pytest.mark.parametrize("seed", [0, 1])
def test_agrees_with_dense_match_on_smooth_maps(seed):
  a, b, pts = _smooth_pair(seed)
  ref = ddl_jax.dense_match(a, b, pts)
  assert 0.2 < ref["valid"].mean() < 1.0  # both decisions occur
  o = fm.fast_dense_match(a, b, pts, return_certified=True)
  assert set(o) == KEYS | {"certified"}
  assert o["certified"].mean() > 0.9  # most queries need no exhaustive search
  _same(o, ref)


def test_certificate_and_fallback():
  """Loose options leave queries uncertified: certified ones are exact without the fallback,
  and the fallback makes every answer exhaustive's."""
  a, b, pts = _smooth_pair(2, noise=1.0)
  ref = ddl_jax.dense_match(a, b, pts)
  loose = dict(rank=16, groups=4, tile=2, pixels=6, return_certified=True)
  bare = fm.fast_dense_match(a, b, pts, fallback=False, **loose)
  cert = bare["certified"]
  assert 0.05 < cert.mean() < 0.95, cert.mean()
  for k in ("points_b", "valid", "points_a_back"):
    np.testing.assert_array_equal(bare[k][cert], ref[k][cert])
  # without the fallback some uncertified answers are wrong, with it none is
  wrong = np.any(bare["points_b"] != ref["points_b"], 1) | (bare["valid"] != ref["valid"])
  assert wrong.any()
  full = fm.fast_dense_match(a, b, pts, **loose)
  np.testing.assert_array_equal(full["certified"], cert)
  _same(full, ref)


def test_agrees_on_a_rendered_pair(tmp_path, tiny_model):
  from ddl_jax.data.synthetic import generate_sequence
  from ddl_jax.model import describe
  from ddl_jax.sequences import list_images, load_image

  seq = generate_sequence(tmp_path / "s", seed=6001, frames=3, height=48, width=64, num_points=50)
  names = list_images(seq)
  images = np.stack([load_image(seq, names[k]) for k in (0, 2)])
  d = np.asarray(describe(*tiny_model, images)).astype(np.float16)  # the SfM stage's storage
  ys, xs = np.mgrid[1:48:2, 1:64:2]
  pts = np.stack([xs.ravel(), ys.ravel()], -1).astype(np.float32)
  pts = np.concatenate([pts, pts[-5:]])  # repeated queries (the SfM stage pads so)
  ref = ddl_jax.dense_match(d[0], d[1], pts)
  o = fm.fast_dense_match(d[0], d[1], pts, return_certified=True)
  assert o["certified"].mean() > 0.5
  _same(o, ref)


def test_ties_go_to_the_lowest_index_and_odd_sizes():
  """Copies of the best pixel tie exactly; maps whose size is no multiple of the tiles."""
  a, b, pts = _smooth_pair(3, h=29, w=37)
  b = b.copy()
  b[20, 30] = b[3, 5]  # a later exact copy of pixel (5, 3)
  b[25:, :] = b[0, 0]  # a constant band: many exact ties
  pts = np.concatenate([pts, [[5, 3], [0, 0], [36, 28]]]).astype(np.float32)
  ref = ddl_jax.dense_match(a, b, pts)
  _same(fm.fast_dense_match(a, b, pts, tile=3, pixel_block=100), ref)


def test_batched_options_and_dtypes():
  pairs = [_smooth_pair(s) for s in (4, 5)]
  da, db, pts = (np.stack(v) for v in zip(*pairs))
  ref = ddl_jax.dense_match_batched(da, db, pts, cycle_threshold=2.0)
  out = fm.fast_dense_match_batched(da, db, pts, cycle_threshold=2.0, chunk_size=64)
  assert out["points_b"].shape == (2, 400, 2)
  _same(out, ref)
  # float16 maps (as stored by the SfM stage) and other precisions
  a, b = da[0].astype(np.float16), db[0].astype(np.float16)
  _same(fm.fast_dense_match(a, b, pts[0], precision="default"), ddl_jax.dense_match(a, b, pts[0]))
  # bfloat16 products: the same arithmetic as dense_match's bfloat16 option
  r16 = ddl_jax.dense_match(a, b, pts[0], compute_dtype="bfloat16")
  o16 = fm.fast_dense_match(a, b, pts[0], compute_dtype="bfloat16")
  assert np.mean(np.all(o16["points_b"] == r16["points_b"], 1)) > 0.98
  empty = fm.fast_dense_match(a, b, np.zeros((0, 2)))
  assert empty["points_b"].shape == (0, 2) and empty["valid"].shape == (0,)
  assert fm.fast_dense_match_batched(da, db, np.zeros((2, 0, 2)))["score"].shape == (2, 0)


def test_bad_inputs_raise_clear_errors():
  a, b, pts = _smooth_pair(6, h=12, w=14, c=8)
  f = fm.fast_dense_match
  with pytest.raises(DDLError, match=r"desc_a must be \(H, W, C\)"):
    f(a[0], b, pts)
  with pytest.raises(DDLError, match="differ in shape"):
    f(a, b[:, :10], pts)
  with pytest.raises(DDLError, match=r"points_a must be \(N, 2\)"):
    f(a, b, pts[:, :1])
  with pytest.raises(ValueError, match="points_a: .* outside the 12x14 image"):
    f(a, b, pts + 100)
  with pytest.raises(DDLError, match=r"desc_b must be \(P, H, W, C\)"):
    fm.fast_dense_match_batched(a[None], b, pts[None])
  with pytest.raises(DDLError, match=r"points_a must be \(P, N, 2\)"):
    fm.fast_dense_match_batched(a[None], b[None], pts)
  for bad in (dict(rank=0), dict(groups=-1), dict(tile=1.5), dict(pixels=0)):
    with pytest.raises(DDLError, match=f"{next(iter(bad))} must be an integer >= 1"):
      f(a, b, pts, **bad)
  with pytest.raises(DDLError, match=r"unknown options \['radius'\]"):
    fm.fast_dense_match_batched(a[None], b[None], pts[None], radius=2)
  with pytest.raises(DDLError, match="precision must be one of"):
    f(a, b, pts, precision="fast")
  with pytest.raises(DDLError, match="chunk_size"):
    f(a, b, pts, chunk_size=0)
  nan = b.copy()
  nan[3, 4, 1] = np.nan
  with pytest.raises(DDLError, match="NaN"):
    f(a, nan, pts)
