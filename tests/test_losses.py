"""RR loss parity with the original, float64 re-derivations and properties of every loss."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import nchw_to_nhwc, to_2d

import ddl_jax
from ddl_jax import losses as L


@pytest.fixture(scope="module")
def rr_ref(parity_dir):
  r = np.load(parity_dir / "rr_loss.npz")
  src = nchw_to_nhwc(r["src_map"])
  tgt = nchw_to_nhwc(r["tgt_map"])
  w = src.shape[2]
  return dict(
    r=r,
    src=src,
    tgt=tgt,
    ps=to_2d(r["src_1d_locations"], w),
    pt=to_2d(r["tgt_1d_locations"], w),
    mask=r["boundaries"][:, 0],
  )


def test_response_map_parity(rr_ref):
  hm = ddl_jax.poi_heatmaps(rr_ref["src"], rr_ref["tgt"], rr_ref["ps"])
  assert hm.shape == (2, 10, 24, 32)
  resp = L.soft_response(hm, float(rr_ref["r"]["scale"]), float(rr_ref["r"]["threshold"]))
  np.testing.assert_allclose(np.asarray(resp), rr_ref["r"]["response_map"], rtol=1e-5, atol=1e-9)


def test_rr_loss_and_gradient_parity(rr_ref):
  r = rr_ref["r"]
  args = (rr_ref["ps"], rr_ref["pt"], rr_ref["mask"])
  loss = ddl_jax.relative_response_loss(rr_ref["src"], rr_ref["tgt"], *args)
  np.testing.assert_allclose(float(loss), float(r["loss"]), rtol=1e-5)
  g_src, g_tgt = jax.grad(lambda a, b: L.relative_response_loss.core(a, b, *args), argnums=(0, 1))(
    jnp.asarray(rr_ref["src"]), jnp.asarray(rr_ref["tgt"])
  )
  np.testing.assert_allclose(np.asarray(g_src), nchw_to_nhwc(r["grad_src_map"]), atol=1e-5)
  np.testing.assert_allclose(np.asarray(g_tgt), nchw_to_nhwc(r["grad_tgt_map"]), atol=1e-5)
  # the image mask sampled at targets equals passing the per-sample weights directly
  m = rr_ref["mask"][
    np.arange(2)[:, None], rr_ref["pt"][..., 1].astype(int), rr_ref["pt"][..., 0].astype(int)
  ]
  assert m.sum() == 15
  np.testing.assert_allclose(
    float(
      ddl_jax.relative_response_loss(rr_ref["src"], rr_ref["tgt"], rr_ref["ps"], rr_ref["pt"], m)
    ),
    float(loss),
    rtol=1e-6,
  )


def test_matching_accuracy_parity(rr_ref):
  hm = ddl_jax.poi_heatmaps(rr_ref["src"], rr_ref["tgt"], rr_ref["ps"])
  acc = ddl_jax.metrics.matching_accuracy(hm, rr_ref["r"]["tgt_2d_locations"])
  np.testing.assert_array_equal(np.asarray(acc), rr_ref["r"]["accuracy_ratios"])


# ------------------------------------------------------------------ float64 re-derivations


def _random_pair(seed=0, b=2, h=12, w=16, c=8, s=6):
  rng = np.random.default_rng(seed)
  src = rng.standard_normal((b, h, w, c))
  src /= np.linalg.norm(src, axis=-1, keepdims=True)
  tgt = np.roll(src, (1, 2), axis=(1, 2)) + 0.3 * rng.standard_normal((b, h, w, c))
  tgt /= np.linalg.norm(tgt, axis=-1, keepdims=True)
  ps = np.stack([rng.integers(0, w - 2, (b, s)), rng.integers(0, h - 1, (b, s))], -1).astype(
    np.float32
  )
  pt = ps + np.array([2, 1], np.float32)
  mask = (rng.random((b, s)) > 0.3).astype(np.float32)
  return src.astype(np.float32), tgt.astype(np.float32), ps, pt, mask


def _np_heat(src, tgt, ps):
  b, h, w, c = src.shape
  src, tgt = src.astype(np.float64), tgt.astype(np.float64)
  v = src[np.arange(b)[:, None], ps[..., 1].astype(int), ps[..., 0].astype(int)]  # (B,S,C)
  return np.einsum("bsc,bhwc->bshw", v, tgt).reshape(b, ps.shape[1], h * w)


def _np_reduce(per, m):
  return (m * per).sum() / (1 + m.sum())


def _np_rr(src, tgt, ps, pt, m, scale=20.0, threshold=0.9, eps=1e-10):
  w = src.shape[2]
  e = np.exp(scale * (0.5 * _np_heat(src, tgt, ps) + 0.5 - threshold))
  resp = e / e.sum(-1, keepdims=True)
  resp = resp / resp.sum(-1, keepdims=True)
  idx = (pt[..., 0] + pt[..., 1] * w).astype(int)
  g = np.take_along_axis(resp, idx[..., None], -1)[..., 0]
  return _np_reduce(-np.log(eps + g), m)


def _np_softargmax_dist(src, tgt, ps, pt, scale=20.0):
  h, w = src.shape[1:3]
  z = 0.5 * scale * _np_heat(src, tgt, ps)
  p = np.exp(z - z.max(-1, keepdims=True))
  p /= p.sum(-1, keepdims=True)
  ys, xs = np.mgrid[0:h, 0:w]
  ex, ey = p @ xs.reshape(-1), p @ ys.reshape(-1)
  return np.sqrt((ex - pt[..., 0]) ** 2 + (ey - pt[..., 1]) ** 2 + 1e-6)


def _np_softmax_bce(src, tgt, ps, pt, scale=20.0, sigma=5.0):
  h, w = src.shape[1:3]
  z = 0.5 * scale * _np_heat(src, tgt, ps)
  p = np.exp(z - z.max(-1, keepdims=True))
  p /= p.sum(-1, keepdims=True)
  ys, xs = np.mgrid[0:h, 0:w]
  d2 = (xs.reshape(-1) - pt[..., :1]) ** 2 + (ys.reshape(-1) - pt[..., 1:]) ** 2
  g = np.exp(-d2 / (2 * sigma**2))
  g /= g.sum(-1, keepdims=True)
  return -(g * np.log(p) + (1 - g) * np.log1p(-p)).sum(-1)


def _np_hardest(src, tgt, ps, pt, pos_margin=0.1, neg_margin=1.4, diameter=10.0):
  h, w = src.shape[1:3]
  heat = _np_heat(src, tgt, ps)
  idx = (pt[..., 0] + pt[..., 1] * w).astype(int)

  def dist(c):
    return np.sqrt(np.maximum(2 - 2 * c, 0) + 1e-8)

  d_pos = dist(np.take_along_axis(heat, idx[..., None], -1)[..., 0])
  ys, xs = np.mgrid[0:h, 0:w]
  d2 = (xs.reshape(-1) - pt[..., :1]) ** 2 + (ys.reshape(-1) - pt[..., 1:]) ** 2
  d_neg = dist(np.where(d2 > (diameter / 2) ** 2, heat, -2).max(-1))
  return np.maximum(d_pos - pos_margin, 0) ** 2 + np.maximum(neg_margin - d_neg, 0) ** 2


def _np_contrastive(src, tgt, ps, pt, m, pos_margin=0.1, neg_margin=1.4, neg_radius=5.0):
  b = src.shape[0]
  fs = src.astype(np.float64)[np.arange(b)[:, None], ps[..., 1].astype(int), ps[..., 0].astype(int)]
  ft = tgt.astype(np.float64)[np.arange(b)[:, None], pt[..., 1].astype(int), pt[..., 0].astype(int)]
  d = np.sqrt(np.maximum(2 - 2 * np.einsum("bic,bjc->bij", fs, ft), 0) + 1e-8)
  pos = np.maximum(np.diagonal(d, axis1=1, axis2=2) - pos_margin, 0) ** 2
  far = ((pt[:, :, None] - pt[:, None, :]) ** 2).sum(-1) > neg_radius**2
  nw = far * m[:, None, :]
  neg = (nw * np.maximum(neg_margin - d, 0) ** 2).sum(-1) / np.maximum(nw.sum(-1), 1)
  return pos + neg


@pytest.mark.parametrize(
  "name",
  [
    "rr",
    "softargmax",
    "softmax_bce",
    "softargmax_bce",
    "rr_softargmax",
    "contrastive",
    "hardest_contrastive",
  ],
)
def test_loss_matches_float64_numpy(name):
  src, tgt, ps, pt, m = _random_pair()
  ref = {
    "rr": lambda: _np_rr(src, tgt, ps, pt, m),
    "softargmax": lambda: _np_reduce(_np_softargmax_dist(src, tgt, ps, pt), m),
    "softmax_bce": lambda: _np_reduce(_np_softmax_bce(src, tgt, ps, pt), m),
    "softargmax_bce": lambda: (
      _np_reduce(_np_softargmax_dist(src, tgt, ps, pt), m)
      + _np_reduce(_np_softmax_bce(src, tgt, ps, pt), m)
    ),
    "rr_softargmax": lambda: (
      _np_rr(src, tgt, ps, pt, m) + 0.1 * _np_reduce(_np_softargmax_dist(src, tgt, ps, pt), m)
    ),
    "contrastive": lambda: _np_reduce(_np_contrastive(src, tgt, ps, pt, m), m),
    "hardest_contrastive": lambda: _np_reduce(_np_hardest(src, tgt, ps, pt), m),
  }[name]()
  got = float(ddl_jax.LOSSES[name](src, tgt, ps, pt, m))
  np.testing.assert_allclose(got, ref, rtol=2e-5, atol=1e-6)


@pytest.mark.parametrize("name", sorted(L.LOSSES))
def test_jit_equals_eager(name):
  src, tgt, ps, pt, m = _random_pair(seed=3)
  jitted = float(ddl_jax.LOSSES[name](src, tgt, ps, pt, m))
  with jax.disable_jit():
    eager = float(
      ddl_jax.LOSSES[name].core(
        jnp.asarray(src), jnp.asarray(tgt), jnp.asarray(ps), jnp.asarray(pt), jnp.asarray(m)
      )
    )
  np.testing.assert_allclose(jitted, eager, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("name", sorted(L.LOSSES))
def test_minimum_at_true_match_and_gradient_sign(name):
  """Identical maps: the true target gives a lower loss than a shifted one, and moving the
  target descriptor towards the source descriptor lowers the loss (negative derivative)."""
  rng = np.random.default_rng(1)
  b, h, w, c = 1, 16, 16, 8
  import cv2  # smooth maps, so every heatmap decays smoothly around its match

  src = rng.standard_normal((b, h, w, c)).astype(np.float32)
  src = np.stack([cv2.GaussianBlur(src[0], (0, 0), 1.5, borderType=cv2.BORDER_REFLECT)])
  src /= np.linalg.norm(src, axis=-1, keepdims=True)
  ps = np.array([[[3, 4], [10, 5], [6, 12], [12, 12]]], np.float32)
  tgt_noisy = src + 0.8 * rng.standard_normal(src.shape).astype(np.float32)
  tgt_noisy /= np.linalg.norm(tgt_noisy, axis=-1, keepdims=True)
  fn = ddl_jax.LOSSES[name]
  right = float(fn(src, src, ps, ps))
  wrong = float(fn(src, src, ps, ps[:, [1, 2, 3, 0]]))  # every target moved to another point
  assert right < wrong, (right, wrong)

  iy, ix = ps[0, :, 1].astype(int), ps[0, :, 0].astype(int)
  v_src = src[0, iy, ix]

  def loss_at(alpha):
    t = jnp.asarray(tgt_noisy)
    mixed = t[0, iy, ix] + alpha * v_src
    mixed = mixed / jnp.linalg.norm(mixed, axis=-1, keepdims=True)
    t = t.at[0, iy, ix].set(mixed)
    return fn.core(jnp.asarray(src), t, jnp.asarray(ps), jnp.asarray(ps))

  assert float(jax.grad(loss_at)(0.0)) < 0


def test_rr_is_stable_for_large_scale():
  src, tgt, ps, pt, m = _random_pair(seed=5)
  loss = float(ddl_jax.relative_response_loss(src, tgt, ps, pt, m, scale=2000.0))
  assert np.isfinite(loss)
  # with scale this large the softmax is one-hot: the loss saturates at -log(eps) for misses
  assert loss <= -np.log(1e-10) * m.sum() / (1 + m.sum()) + 1e-3


def test_bad_inputs_raise_clear_errors():
  src, tgt, ps, pt, m = _random_pair()
  with pytest.raises(ValueError, match="tgt_points: 1 point"):
    bad = pt.copy()
    bad[0, 0] = [99, 0]
    ddl_jax.relative_response_loss(src, tgt, ps, bad, m)
  with pytest.raises(ValueError, match="src_points.*NaN"):
    bad = ps.copy()
    bad[1, 2, 0] = np.nan
    ddl_jax.poi_heatmaps(src, tgt, bad)
  with pytest.raises(ValueError, match="differ in shape"):
    ddl_jax.relative_response_loss(src, tgt[:, :-1], ps, pt, m)
  with pytest.raises(ValueError, match="mask must be"):
    ddl_jax.relative_response_loss(src, tgt, ps, pt, m[:, :3])


def test_symmetric_loss_averages_both_directions():
  src, tgt, ps, pt, m = _random_pair(seed=2)
  f = ddl_jax.relative_response_loss
  sym = float(ddl_jax.symmetric_loss(f, src, tgt, ps, pt, m))
  np.testing.assert_allclose(
    sym, 0.5 * (float(f(src, tgt, ps, pt, m)) + float(f(tgt, src, pt, ps, m))), rtol=1e-6
  )
