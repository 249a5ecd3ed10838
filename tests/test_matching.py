"""Dense matching: exact parity with the original cross-check matcher, invariances, errors."""

import numpy as np
import pytest
from conftest import to_2d

import ddl_jax
from ddl_jax.matching import query_bucket


@pytest.fixture(scope="module")
def ref(parity_dir):
  m = np.load(parity_dir / "dense_matching.npz")
  f1 = np.ascontiguousarray(m["feature_map_1"].transpose(1, 2, 0))
  f2 = np.ascontiguousarray(m["feature_map_2"].transpose(1, 2, 0))
  pts = to_2d(m["keypoints_1d"], f1.shape[1])
  out = ddl_jax.dense_match(f1, f2, pts, cycle_threshold=float(m["cross_check_distance"]))
  return m, f1, f2, pts, {k: np.asarray(v) for k, v in out.items()}


def test_parity_kept_queries_and_targets(ref):
  m, f1, _, _, out = ref
  kept = np.flatnonzero(out["valid"])
  np.testing.assert_array_equal(kept, m["valid_source_keypoint_indexes"])
  np.testing.assert_array_equal(out["points_b"][kept], m["valid_detected_target_2d_locations"])
  w = f1.shape[1]
  np.testing.assert_array_equal(
    out["points_b"][:, 0] + out["points_b"][:, 1] * w, m["forward_argmax_1d"]
  )
  np.testing.assert_array_equal(
    out["points_a_back"][:, 0] + out["points_a_back"][:, 1] * w, m["backward_argmax_1d"]
  )
  np.testing.assert_allclose(out["cycle_error"], m["cross_check_distances"], atol=1e-6)
  # score is the raw similarity at the forward match
  sim = np.einsum(
    "nc,nc->n",
    f1.reshape(-1, 32)[m["keypoints_1d"]],
    ref[2].reshape(-1, 32)[m["forward_argmax_1d"]],
  )
  np.testing.assert_allclose(out["score"], sim, atol=1e-5)


@pytest.mark.parametrize("chunk", [16, 48, 1024])
def test_independent_of_chunk_size(ref, chunk):
  _, f1, f2, pts, out = ref
  o = ddl_jax.dense_match(f1, f2, pts, chunk_size=chunk)
  for k in ("points_b", "valid", "points_a_back"):
    np.testing.assert_array_equal(np.asarray(o[k]), out[k])


@pytest.mark.parametrize("n", [1, 17, 133])
def test_independent_of_query_padding(ref, n):
  _, f1, f2, pts, out = ref
  assert query_bucket(n, 64)[0] >= n
  o = ddl_jax.dense_match(f1, f2, pts[:n], chunk_size=64)
  assert o["valid"].shape == (n,)
  assert all(isinstance(v, np.ndarray) for v in o.values())  # host arrays, padding cut on the host
  np.testing.assert_array_equal(np.asarray(o["points_b"]), out["points_b"][:n])
  np.testing.assert_array_equal(np.asarray(o["valid"]), out["valid"][:n])


def test_query_buckets_are_few_cover_n_and_pad_less_than_twice():
  for chunk in (16, 48, 100, 1024):
    sizes = {}
    for n in range(1, 3 * chunk + 1):
      padded, c = query_bucket(n, chunk)
      assert padded >= n and padded % c == 0, (n, chunk, padded, c)
      if n <= chunk:
        assert padded == c and c % 16 == 0 and c <= max(chunk, -(-n // 16) * 16), (n, chunk, c)
        assert c < max(2 * n, 32), (n, chunk, c)
        sizes[c] = 1
      else:
        assert c == chunk and padded < n + chunk
  # powers of two 16..128, then multiples of 128 up to 1024
  assert sorted(sizes) == [16, 32, 64, 128, 256, 384, 512, 640, 768, 896, 1024]


def test_batched_equals_per_pair(ref):
  _, f1, f2, pts, out = ref
  rng = np.random.default_rng(0)
  f3 = rng.standard_normal(f1.shape).astype(np.float32)
  f3 /= np.linalg.norm(f3, axis=-1, keepdims=True)
  da, db = np.stack([f1, f2, f3]), np.stack([f2, f1, f1])
  p = np.stack([pts, pts[::-1], pts])
  ob = ddl_jax.dense_match_batched(da, db, p, chunk_size=32)
  assert ob["points_b"].shape == (3, 200, 2)
  for i in range(3):
    oi = ddl_jax.dense_match(da[i], db[i], p[i], chunk_size=32)
    for k in ("points_b", "valid", "points_a_back"):
      np.testing.assert_array_equal(np.asarray(ob[k][i]), np.asarray(oi[k]))
    np.testing.assert_allclose(np.asarray(ob["score"][i]), np.asarray(oi["score"]), atol=1e-6)


def test_cycle_threshold_is_strict(ref):
  _, f1, f2, pts, out = ref
  errs = out["cycle_error"]
  t = float(np.unique(errs[errs > 0])[0])  # a threshold equal to an observed error
  o = ddl_jax.dense_match(f1, f2, pts, cycle_threshold=t)
  np.testing.assert_array_equal(np.asarray(o["valid"]), errs < t)


def test_zero_queries_returns_zero_matches(ref):
  _, f1, f2, _, _ = ref
  o = ddl_jax.dense_match(f1, f2, np.zeros((0, 2), np.float32))
  assert o["points_b"].shape == (0, 2) and o["valid"].shape == (0,) and o["score"].shape == (0,)
  ob = ddl_jax.dense_match_batched(f1[None], f2[None], np.zeros((1, 0, 2)))
  assert ob["valid"].shape == (1, 0)


def test_bad_inputs(ref):
  _, f1, f2, pts, _ = ref
  with pytest.raises(ValueError, match="points_a: 1 point"):
    bad = pts.copy()
    bad[5] = [48, 3]  # x == W is outside
    ddl_jax.dense_match(f1, f2, bad)
  nan_map = f2.copy()
  nan_map[3, 4, 0] = np.nan
  with pytest.raises(ValueError, match="NaN"):
    ddl_jax.dense_match(f1, nan_map, pts)
  with pytest.raises(ValueError, match="same shape"):
    ddl_jax.dense_match(f1, f2[:, :-1], pts)
  with pytest.raises(ValueError, match=r"\(H, W, C\)"):
    ddl_jax.dense_match(f1[None], f2[None], pts)
  with pytest.raises(ValueError, match=r"\(N, 2\)"):
    ddl_jax.dense_match(f1, f2, pts[:, :1])


def _quadratic_maps(h, w, x0, y0):
  """desc_b (H, W, 5) and a query whose responses are -(x - x0)^2 - (y - y0)^2 + 100."""
  ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
  desc_b = np.stack([np.ones_like(xs), xs, ys, xs**2, ys**2], -1)
  q = np.array([100.0 - x0**2 - y0**2, 2 * x0, 2 * y0, -1.0, -1.0])
  desc_a = np.zeros((h, w, 5))
  desc_a[2, 3] = q
  return desc_a.astype(np.float32), desc_b.astype(np.float32)


@pytest.mark.parametrize("x0,y0", [(7.3, 4.8), (6.55, 5.0), (10.0, 3.45)])
def test_refine_subpixel_recovers_a_quadratic_peak(x0, y0):
  from ddl_jax.matching import refine_subpixel

  desc_a, desc_b = _quadratic_maps(12, 16, x0, y0)
  pa = np.array([[3, 2]])
  pb = np.array([[int(np.floor(x0 + 0.5)), int(np.floor(y0 + 0.5))]])  # the integer arg-max
  ref = refine_subpixel(desc_a, desc_b, pa, pb)
  np.testing.assert_allclose(ref, [[x0, y0]], atol=1e-3)
  assert ref.dtype == np.float32


def test_refine_subpixel_leaves_borders_and_flat_responses():
  from ddl_jax.matching import refine_subpixel

  desc_a, desc_b = _quadratic_maps(12, 16, 0.3, 5.2)
  ref = refine_subpixel(desc_a, desc_b, [[3, 2]], [[0, 5]])  # x at the border: no x offset
  np.testing.assert_allclose(ref, [[0.0, 5.2]], atol=1e-3)
  flat = np.ones((12, 16, 4), np.float32)
  np.testing.assert_array_equal(refine_subpixel(flat, flat, [[3, 2]], [[5, 6]]), [[5, 6]])
  assert refine_subpixel(flat, flat, np.zeros((0, 2)), np.zeros((0, 2))).shape == (0, 2)
  with pytest.raises(ValueError, match="points_b"):
    refine_subpixel(flat, flat, [[3, 2]], [[16, 2]])
  with pytest.raises(ValueError, match="same length"):
    refine_subpixel(flat, flat, [[3, 2]], [[1, 2], [2, 2]])


def test_refine_subpixel_same_on_device_arrays():
  import jax.numpy as jnp

  from ddl_jax.matching import refine_subpixel

  desc_a, desc_b = _quadratic_maps(12, 16, 7.3, 4.8)
  ref = refine_subpixel(desc_a, desc_b, [[3, 2]], [[7, 5]])
  dev = refine_subpixel(jnp.asarray(desc_a), jnp.asarray(desc_b), [[3, 2]], [[7, 5]])
  np.testing.assert_allclose(dev, ref, atol=1e-5)
