"""Performance work must not change results: custom-VJP convolutions, blocked matching,
coarse-to-fine and bfloat16 matching options."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TINY

import ddl_jax
from ddl_jax import matching, ops
from ddl_jax.coarse_to_fine import coarse_to_fine_match, pool_descriptors

# ----------------------------------------------------------------------------- convolutions

CONV_CASES = [  # (batch, H, W, Cin, Cout, k, padding)
  (2, 8, 12, 5, 3, 3, 1),  # Cin > Cout: shifted-gradient product
  (1, 7, 9, 12, 4, 3, 1),  # Cin = 3 Cout
  (2, 6, 5, 3, 7, 3, 1),  # Cin < Cout: XLA weight gradient
  (1, 6, 7, 4, 4, 3, 1),  # Cin = Cout (the 30 -> 30 up-sampling layers): shifted product
  (1, 5, 6, 6, 4, 1, 0),  # 1x1: matrix products
  (1, 9, 7, 10, 3, 3, 0),  # VALID 3x3
  (1, 6, 6, 8, 2, 3, 2),  # over-padded
  (1, 4, 4, 32, 32, 3, 1),  # 4x4 map, many channels
]


def _conv_loss_and_grads(impl, x, k, b, padding):
  def loss(x, k, b):
    y = ops.conv2d(x, k, b, padding, impl=impl)
    return jnp.sum(jnp.sin(y) * jnp.arange(y.size, dtype=y.dtype).reshape(y.shape) / y.size)

  return jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))(x, k, b)


@pytest.mark.parametrize("case", CONV_CASES, ids=lambda c: "x".join(map(str, c)))
def test_custom_conv_gradients_equal_xla_float64(case):
  bsz, h, w, cin, cout, ks, p = case
  rng = np.random.default_rng(sum(case))
  with jax.enable_x64(True):
    x = jnp.asarray(rng.standard_normal((bsz, h, w, cin)))
    k = jnp.asarray(rng.standard_normal((ks, ks, cin, cout)))
    b = jnp.asarray(rng.standard_normal(cout))
    l0, g0 = _conv_loss_and_grads("xla", x, k, b, p)
    l1, g1 = _conv_loss_and_grads("custom", x, k, b, p)
    assert g1[1].dtype == jnp.float64
    np.testing.assert_allclose(float(l1), float(l0), rtol=1e-12)
    for a, c in zip(g1, g0):
      np.testing.assert_allclose(np.asarray(a), np.asarray(c), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("case", CONV_CASES[:4], ids=lambda c: "x".join(map(str, c)))
def test_custom_conv_float32_forward_and_gradients(case):
  bsz, h, w, cin, cout, ks, p = case
  rng = np.random.default_rng(1 + sum(case))
  x = jnp.asarray(rng.standard_normal((bsz, h, w, cin)), jnp.float32)
  k = jnp.asarray(rng.standard_normal((ks, ks, cin, cout)) / np.sqrt(ks * ks * cin), jnp.float32)
  b = jnp.asarray(rng.standard_normal(cout), jnp.float32)
  y0 = ops.conv2d(x, k, b, p, impl="xla")
  y1 = ops.conv2d(x, k, b, p, impl="custom")
  np.testing.assert_allclose(np.asarray(y1), np.asarray(y0), atol=1e-5)
  _, g0 = _conv_loss_and_grads("xla", x, k, b, p)
  _, g1 = _conv_loss_and_grads("custom", x, k, b, p)
  for a, c in zip(g1, g0):
    np.testing.assert_allclose(np.asarray(a), np.asarray(c), atol=1e-5, rtol=1e-5)


def test_conv_impl_selection():
  """The convolution implementation is a field of the model, read when it is traced."""
  import dataclasses

  model = ddl_jax.FCDenseNet(**TINY)
  assert model.conv_impl == "auto" and model.conv_impl in ops.CONV_IMPLS
  assert ops.resolve_conv_impl("auto") == ("custom" if jax.default_backend() == "cpu" else "xla")
  assert ops.resolve_conv_impl("XLA") == "xla" and ops.resolve_conv_impl("custom") == "custom"
  variables = ddl_jax.init_variables(model, seed=0)
  x = jnp.zeros((1, 8, 8, 3), jnp.float32)

  def traced(impl):
    m = dataclasses.replace(model, conv_impl=impl)
    return str(jax.make_jaxpr(lambda v, x: m.apply(v, x, train=False))(variables, x))

  assert "custom_vjp" in traced("custom") and "custom_vjp" not in traced("xla")
  assert dataclasses.replace(model, conv_impl="xla") != model  # another module: traced anew
  assert model.config() == dataclasses.replace(model, conv_impl="xla").config()
  with pytest.raises(ValueError, match="conv impl"):
    ops.resolve_conv_impl("cudnn")
  with pytest.raises(ValueError, match="conv impl"):
    traced("cudnn")


def _tiny_step_fn(model, impl):
  import dataclasses

  model = dataclasses.replace(model, conv_impl=impl)
  loss_core = ddl_jax.losses.relative_response_loss.core

  def loss_fn(params, batch_stats, images, ps, pt):
    desc, new = model.apply(
      {"params": params, "batch_stats": batch_stats}, images, train=True, mutable=["batch_stats"]
    )
    b = ps.shape[0]
    ds, dt = desc[:b], desc[b:]
    loss = 0.5 * (loss_core(ds, dt, ps, pt) + loss_core(dt, ds, pt, ps))
    return loss, (new["batch_stats"], desc)

  return jax.jit(jax.value_and_grad(loss_fn, has_aux=True))


def test_model_loss_and_gradients_equal_under_both_conv_impls():
  model = ddl_jax.FCDenseNet(**TINY)
  variables = ddl_jax.init_variables(model, seed=3)
  rng = np.random.default_rng(0)
  images = jnp.asarray(rng.uniform(-1, 1, (4, 32, 32, 3)), jnp.float32)
  ps = jnp.asarray(rng.integers(0, 32, (2, 6, 2)), jnp.float32)
  pt = jnp.clip(ps + 1.0, 0, 31)
  out = {}
  for impl in ("xla", "custom"):
    (loss, (bs, desc)), grads = _tiny_step_fn(model, impl)(
      variables["params"], variables["batch_stats"], images, ps, pt
    )
    out[impl] = (float(loss), bs, desc, grads)
  (l0, bs0, d0, g0), (l1, bs1, d1, g1) = out["xla"], out["custom"]
  assert np.isfinite(l0)
  np.testing.assert_allclose(l1, l0, rtol=1e-5)
  np.testing.assert_allclose(np.asarray(d1), np.asarray(d0), atol=1e-5)
  flat0, tree0 = jax.tree_util.tree_flatten(g0)
  flat1, tree1 = jax.tree_util.tree_flatten(g1)
  assert tree0 == tree1 and len(flat0) > 10
  for a, c in zip(flat1, flat0):
    np.testing.assert_allclose(np.asarray(a), np.asarray(c), atol=1e-5, rtol=1e-5)
  for a, c in zip(jax.tree_util.tree_leaves(bs1), jax.tree_util.tree_leaves(bs0)):
    np.testing.assert_allclose(np.asarray(a), np.asarray(c), atol=1e-5, rtol=1e-5)


# ----------------------------------------------------------------------------- dense matching


def _unit(rng, *shape):
  x = rng.standard_normal(shape).astype(np.float32)
  return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _naive_match(a, b, pts, thr=3.0):
  h, w, c = a.shape
  af, bf = a.reshape(-1, c).astype(np.float64), b.reshape(-1, c).astype(np.float64)
  q = np.rint(pts).astype(int)
  idx = q[:, 0] + q[:, 1] * w
  t = np.argmax(af[idx] @ bf.T, axis=1)
  r = np.argmax(bf[t] @ af.T, axis=1)
  err = np.hypot(r % w - idx % w, r // w - idx // w)
  return t, r, err < thr


@pytest.mark.parametrize(
  "hw,block", [((40, 48), 64), ((37, 29), 96), ((40, 48), None), ((5, 7), 32)]
)
def test_blocked_matching_equals_naive_argmax(hw, block):
  h, w = hw
  rng = np.random.default_rng(h * w)
  a = _unit(rng, h, w, 24)
  b = np.roll(a, (1, 2), (0, 1)) + 0.3 * _unit(rng, h, w, 24)
  b /= np.linalg.norm(b, axis=-1, keepdims=True)
  n = min(150, h * w)
  flat = rng.choice(h * w, n, replace=False)
  pts = np.stack([flat % w, flat // w], -1).astype(np.float32)
  t, r, keep = _naive_match(a, b, pts)
  o = ddl_jax.dense_match(a, b, pts, pixel_block=block, chunk_size=48)
  got_t = np.asarray(o["points_b"][:, 0] + o["points_b"][:, 1] * w)
  got_r = np.asarray(o["points_a_back"][:, 0] + o["points_a_back"][:, 1] * w)
  np.testing.assert_array_equal(got_t, t)
  np.testing.assert_array_equal(got_r, r)
  np.testing.assert_array_equal(np.asarray(o["valid"]), keep)


def test_blocked_matching_ties_go_to_lowest_index():
  rng = np.random.default_rng(5)
  h, w, c = 16, 20, 8
  a = _unit(rng, h, w, c)
  b = _unit(rng, h, w, c)
  # Exact copies of query 0's vector at three places of B, in different pixel blocks and
  # groups: every block size must return the first one.
  for y, x in [(3, 17), (9, 2), (14, 11)]:
    b[y, x] = a[0, 0]
  for block in (32, 64, 96, None):
    o = ddl_jax.dense_match(a, b, np.array([[0.0, 0.0]]), pixel_block=block)
    assert tuple(np.asarray(o["points_b"][0])) == (17, 3)


def test_blocked_matching_detects_nan_anywhere():
  rng = np.random.default_rng(2)
  a, b = _unit(rng, 24, 30, 8), _unit(rng, 24, 30, 8)
  pts = np.array([[1.0, 1.0], [5.0, 7.0]])
  for which, (y, x) in [("a", (20, 25)), ("b", (0, 0)), ("b", (23, 29))]:
    aa, bb = a.copy(), b.copy()
    (aa if which == "a" else bb)[y, x, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
      ddl_jax.dense_match(aa, bb, pts, pixel_block=64)


def test_pixel_block_and_chunk_defaults():
  assert matching.pixel_block_size(256 * 320, None, 1024) == 2048
  assert matching.pixel_block_size(256 * 320, None, 112) == 4096
  assert matching.pixel_block_size(100, None, 16) == 128  # whole map, rounded to a group
  assert matching.pixel_block_size(256 * 320, 1000) == 992
  with pytest.raises(ValueError):
    matching.pixel_block_size(100, 0)


def test_bfloat16_matching_runs_and_mostly_agrees():
  rng = np.random.default_rng(3)
  a = _unit(rng, 32, 40, 64)
  b = np.roll(a, (2, 3), (0, 1)) + 0.2 * _unit(rng, 32, 40, 64)
  b /= np.linalg.norm(b, axis=-1, keepdims=True)
  pts = np.stack([rng.integers(0, 37, 200), rng.integers(0, 30, 200)], -1).astype(np.float32)
  o32 = ddl_jax.dense_match(a, b, pts)
  o16 = ddl_jax.dense_match(a, b, pts, compute_dtype="bfloat16")
  assert o16["score"].dtype == jnp.float32
  same = np.mean(np.all(np.asarray(o16["points_b"]) == np.asarray(o32["points_b"]), 1))
  assert same > 0.95
  truth = pts + np.array([3, 2])
  assert np.mean(np.all(np.asarray(o16["points_b"]) == truth, 1)) > 0.95


# ----------------------------------------------------------------------------- coarse-to-fine


def test_pool_descriptors_shapes_and_norm():
  rng = np.random.default_rng(0)
  d = _unit(rng, 10, 13, 6)
  p = np.asarray(pool_descriptors(jnp.asarray(d), 4))
  assert p.shape == (3, 4, 6)
  np.testing.assert_allclose(np.linalg.norm(p, axis=-1), 1.0, atol=1e-5)
  m = d[:4, :4].mean((0, 1))
  np.testing.assert_allclose(p[0, 0], m / np.linalg.norm(m), atol=1e-5)
  m = d[8:, 12:].mean((0, 1))  # partial border cell: only the pixels it covers
  np.testing.assert_allclose(p[2, 3], m / np.linalg.norm(m), atol=1e-5)


def _smooth_pair(rng, h, w, c, shift=(3, 5), noise=0.2):
  """Spatially smooth unit descriptors (blur 2 px, plus 30 % per-pixel detail); B = A shifted."""
  x = rng.standard_normal((h + 12, w + 12, c)).astype(np.float32)
  k = np.exp(-0.5 * (np.arange(-6, 7) / 2.0) ** 2)
  k /= k.sum()
  for ax in (0, 1):
    x = np.apply_along_axis(lambda v: np.convolve(v, k, mode="same"), ax, x)
  x = x[6:-6, 6:-6]
  x = x / np.linalg.norm(x, axis=-1, keepdims=True) + 0.3 * _unit(rng, h, w, c)
  a = (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)
  b = np.roll(a, shift, (0, 1)) + noise * _unit(rng, h, w, c)
  return a, (b / np.linalg.norm(b, axis=-1, keepdims=True)).astype(np.float32)


def test_coarse_to_fine_finds_true_matches_on_easy_pair():
  rng = np.random.default_rng(4)
  h, w = 48, 64
  a, b = _smooth_pair(rng, h, w, 32, shift=(3, 5))
  pts = np.stack([rng.integers(0, w - 5, 300), rng.integers(0, h - 3, 300)], -1).astype(np.float32)
  truth = pts + np.array([5, 3])
  o = coarse_to_fine_match(a, b, pts)
  assert set(o) == {"points_b", "valid", "cycle_error", "score", "points_a_back"}
  found = np.all(np.asarray(o["points_b"]) == truth, 1)
  assert found.mean() > 0.97
  assert np.asarray(o["valid"])[found].mean() > 0.97
  d = ddl_jax.dense_match(a, b, pts)
  assert np.mean(np.all(np.asarray(d["points_b"]) == np.asarray(o["points_b"]), 1)) > 0.97
  # bfloat16 path and padding of the query count
  o16 = coarse_to_fine_match(a, b, pts[:37], compute_dtype="bfloat16")
  assert o16["valid"].shape == (37,)
  assert np.mean(np.all(np.asarray(o16["points_b"]) == truth[:37], 1)) > 0.9
  with pytest.raises(ValueError, match="NaN"):
    bad = b.copy()
    bad[7, 9, 0] = np.nan
    coarse_to_fine_match(a, bad, pts[:5])
  empty = coarse_to_fine_match(a, b, np.zeros((0, 2)))
  assert empty["points_b"].shape == (0, 2)
