"""POI heatmaps, the Relative Response loss and the paper's ablation losses.

Every loss has the same signature::

    loss(desc_src, desc_tgt, src_points, tgt_points, mask=None, **hyper) -> scalar

* `desc_src`, `desc_tgt`: `(B, H, W, C)` unit-norm descriptor maps.
* `src_points`, `tgt_points`: `(B, S, 2)` (x, y) pixel coordinates (nearest pixel).
* `mask`: per-correspondence weights `(B, S)`, or a validity image `(B, H, W)` that is
  sampled at the *target* points (as the original code samples its `boundaries`), or
  None (all ones).

All losses reduce with the original code's denominator: `sum(m * l) / (1 + sum(m))`;
with `axis_name=...` (inside `shard_map`) both sums run over all devices, so a sharded
batch gives exactly the loss of the global batch.
`LOSSES` maps the names used in configs to these functions. Training applies a loss in
both directions and averages, as the authors did (see `symmetric_loss`).
"""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

_HI = jax.lax.Precision.HIGHEST


def _is_concrete(x) -> bool:
  return not isinstance(x, jax.core.Tracer)


def check_points(points, height: int, width: int, name: str = "points") -> None:
  """Raise `ValueError` if concrete `(..., 2)` points fall outside `[0, W-1] x [0, H-1]`.

  Rounding is to the nearest pixel, so coordinates within half a pixel of the border are
  accepted. Traced values (inside `jit`) are not checked.
  """
  if not _is_concrete(points):
    return
  p = np.asarray(points)
  if p.shape[-1] != 2:
    raise ValueError(f"{name} must have shape (..., 2) as (x, y), got {p.shape}")
  if p.size == 0:
    return
  if not np.all(np.isfinite(p)):
    raise ValueError(f"{name} contains NaN or Inf coordinates")
  x, y = np.rint(p[..., 0]), np.rint(p[..., 1])
  bad = (x < 0) | (x > width - 1) | (y < 0) | (y > height - 1)
  if bad.any():
    i = np.argwhere(bad)[0]
    raise ValueError(
      f"{name}: {int(bad.sum())} point(s) outside the {height}x{width} image, "
      f"e.g. index {tuple(int(v) for v in i)} = {tuple(p[tuple(i)].tolist())}"
    )


def _check_maps(desc_src, desc_tgt):
  for name, d in (("desc_src", desc_src), ("desc_tgt", desc_tgt)):
    if d.ndim != 4:
      raise ValueError(f"{name} must be (B, H, W, C), got shape {d.shape}")
  if desc_src.shape != desc_tgt.shape:
    raise ValueError(f"desc_src {desc_src.shape} and desc_tgt {desc_tgt.shape} differ in shape")


def to_indices(points, height: int, width: int) -> jax.Array:
  """Nearest-pixel 1D indices `x + y * W` of `(..., 2)` points (clipped to the image)."""
  p = jnp.rint(jnp.asarray(points)).astype(jnp.int32)
  x = jnp.clip(p[..., 0], 0, width - 1)
  y = jnp.clip(p[..., 1], 0, height - 1)
  return x + y * width


def sample_descriptors(desc, points) -> jax.Array:
  """Nearest-pixel sampling: `(B, H, W, C), (B, S, 2) -> (B, S, C)`."""
  b, h, w, c = desc.shape
  idx = to_indices(points, h, w)
  return jnp.take_along_axis(desc.reshape(b, h * w, c), idx[..., None], axis=1)


def _heatmaps(desc_src, desc_tgt, src_points):
  v = sample_descriptors(desc_src, src_points)
  return jnp.einsum("bsc,bhwc->bshw", v, desc_tgt, precision=_HI)


def poi_heatmaps(desc_src, desc_tgt, src_points) -> jax.Array:
  """The POI conv layer: cosine similarity of each sampled source descriptor with every target pixel.

  `(B, H, W, C), (B, H, W, C), (B, S, 2) -> (B, S, H, W)`. The sampled descriptor acts
  as a 1x1 convolution kernel on the target map (an einsum here).
  """
  _check_maps(desc_src, desc_tgt)
  check_points(src_points, desc_src.shape[1], desc_src.shape[2], "src_points")
  return _heatmaps(desc_src, desc_tgt, src_points)


def soft_response(heatmaps, scale: float = 20.0, threshold: float = 0.9) -> jax.Array:
  """The original FeatureResponseGenerator: `exp(scale*(0.5c+0.5-threshold))` normalised over H*W.

  `(B, S, H, W) -> (B, S, H, W)`. The threshold cancels under the normalisation, so this
  equals `softmax((scale / 2) * c)` over pixels; computed that way (stable).
  """
  b, s, h, w = heatmaps.shape
  z = (0.5 * scale) * heatmaps.reshape(b, s, h * w)
  return jax.nn.softmax(z, axis=-1).reshape(b, s, h, w)


def _weights(mask, tgt_points, b: int, s: int, h: int, w: int):
  """Per-correspondence weights `(B, S)` from None, `(B, S)` or a `(B, H, W)` image."""
  if mask is None:
    return jnp.ones((b, s), jnp.float32)
  mask = jnp.asarray(mask, jnp.float32)
  if mask.ndim == 4 and 1 in (mask.shape[1], mask.shape[-1]):
    mask = mask.reshape(b, h, w)
  if mask.shape == (b, s):
    return mask
  if mask.shape == (b, h, w):
    idx = to_indices(tgt_points, h, w)
    return jnp.take_along_axis(mask.reshape(b, h * w), idx, axis=1)
  raise ValueError(f"mask must be (B, S)={b, s} or (B, H, W)={b, h, w}, got {mask.shape}")


def _reduce(per_sample, weights, axis_name=None):
  """The original code's masked mean: `sum(m * l) / (1 + sum(m))`.

  With `axis_name` (inside `shard_map`), numerator and denominator are summed over
  devices first, so the value equals the loss of the whole global batch.
  """
  num, den = jnp.sum(weights * per_sample), jnp.sum(weights)
  if axis_name is not None:
    num, den = jax.lax.psum((num, den), axis_name)
  return num / (1.0 + den)


def _log_softmax_maps(heatmaps, scale):
  b, s, h, w = heatmaps.shape
  return jax.nn.log_softmax((0.5 * scale) * heatmaps.reshape(b, s, h * w), axis=-1)


def _at(flat_maps, idx):
  """`(B, S, HW), (B, S) -> (B, S)`: value of each map at its index."""
  return jnp.take_along_axis(flat_maps, idx[..., None], axis=-1)[..., 0]


def _pixel_grid(h: int, w: int):
  ys, xs = jnp.meshgrid(
    jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij"
  )
  return xs.reshape(-1), ys.reshape(-1)


def _target_xy(tgt_points, h, w):
  idx = to_indices(tgt_points, h, w)
  return (idx % w).astype(jnp.float32), (idx // w).astype(jnp.float32), idx


# ----------------------------------------------------------------------------- the losses


def _rr(
  desc_src,
  desc_tgt,
  src_points,
  tgt_points,
  mask=None,
  scale=20.0,
  threshold=0.9,
  eps=1e-10,
  axis_name=None,
):
  b, h, w, _ = desc_src.shape
  s = src_points.shape[1]
  logp = _log_softmax_maps(_heatmaps(desc_src, desc_tgt, src_points), scale)
  idx = to_indices(tgt_points, h, w)
  # -log(eps + p) evaluated as -logaddexp(log eps, log p): no underflow for tiny p.
  per = -jnp.logaddexp(jnp.log(eps), _at(logp, idx))
  del threshold  # cancels under the normalisation (see soft_response)
  return _reduce(per, _weights(mask, tgt_points, b, s, h, w), axis_name)


def _softargmax_distance(desc_src, desc_tgt, src_points, tgt_points, scale):
  b, h, w, _ = desc_src.shape
  p = jnp.exp(_log_softmax_maps(_heatmaps(desc_src, desc_tgt, src_points), scale))
  gx, gy = _pixel_grid(h, w)
  ex = jnp.einsum("bsp,p->bs", p, gx, precision=_HI)
  ey = jnp.einsum("bsp,p->bs", p, gy, precision=_HI)
  tx, ty, _ = _target_xy(tgt_points, h, w)
  return jnp.sqrt(jnp.square(ex - tx) + jnp.square(ey - ty) + 1e-6)


def _softargmax(desc_src, desc_tgt, src_points, tgt_points, mask=None, scale=20.0, axis_name=None):
  b, h, w, _ = desc_src.shape
  per = _softargmax_distance(desc_src, desc_tgt, src_points, tgt_points, scale)
  return _reduce(per, _weights(mask, tgt_points, b, src_points.shape[1], h, w), axis_name)


def _gaussian_targets(tgt_points, h, w, sigma):
  gx, gy = _pixel_grid(h, w)
  tx, ty, _ = _target_xy(tgt_points, h, w)
  d2 = jnp.square(gx - tx[..., None]) + jnp.square(gy - ty[..., None])
  g = jnp.exp(-d2 / (2.0 * sigma**2))
  return g / jnp.sum(g, axis=-1, keepdims=True)  # (B, S, HW), a distribution over pixels


def _softmax_bce_per(desc_src, desc_tgt, src_points, tgt_points, scale, sigma):
  b, h, w, _ = desc_src.shape
  logp = _log_softmax_maps(_heatmaps(desc_src, desc_tgt, src_points), scale)
  g = _gaussian_targets(tgt_points, h, w, sigma)
  logp = jnp.minimum(logp, -1e-7)
  log1mp = jnp.log1p(-jnp.exp(logp))
  return -jnp.sum(g * logp + (1.0 - g) * log1mp, axis=-1)


def _softmax_bce(
  desc_src, desc_tgt, src_points, tgt_points, mask=None, scale=20.0, sigma=5.0, axis_name=None
):
  b, h, w, _ = desc_src.shape
  per = _softmax_bce_per(desc_src, desc_tgt, src_points, tgt_points, scale, sigma)
  return _reduce(per, _weights(mask, tgt_points, b, src_points.shape[1], h, w), axis_name)


def _softargmax_bce(
  desc_src,
  desc_tgt,
  src_points,
  tgt_points,
  mask=None,
  scale=20.0,
  sigma=5.0,
  bce_weight=1.0,
  axis_name=None,
):
  return _softargmax(
    desc_src, desc_tgt, src_points, tgt_points, mask, scale, axis_name
  ) + bce_weight * _softmax_bce(
    desc_src, desc_tgt, src_points, tgt_points, mask, scale, sigma, axis_name
  )


def _rr_softargmax(
  desc_src,
  desc_tgt,
  src_points,
  tgt_points,
  mask=None,
  scale=20.0,
  threshold=0.9,
  softargmax_weight=0.1,
  axis_name=None,
):
  return _rr(
    desc_src, desc_tgt, src_points, tgt_points, mask, scale, threshold, axis_name=axis_name
  ) + softargmax_weight * _softargmax(
    desc_src, desc_tgt, src_points, tgt_points, mask, scale, axis_name
  )


def _descriptor_distance(cos):
  """Euclidean distance of unit vectors from their cosine: `sqrt(2 - 2 cos)` (smoothed at 0)."""
  return jnp.sqrt(jnp.maximum(2.0 - 2.0 * cos, 0.0) + 1e-8)


def _contrastive(
  desc_src,
  desc_tgt,
  src_points,
  tgt_points,
  mask=None,
  pos_margin=0.1,
  neg_margin=1.4,
  neg_radius=5.0,
  axis_name=None,
):
  b, h, w, _ = desc_src.shape
  s = src_points.shape[1]
  fs = sample_descriptors(desc_src, src_points)
  ft = sample_descriptors(desc_tgt, tgt_points)
  d = _descriptor_distance(jnp.einsum("bic,bjc->bij", fs, ft, precision=_HI))  # (B, S, S)
  pos = jnp.square(jax.nn.relu(jnp.diagonal(d, axis1=1, axis2=2) - pos_margin))
  tx, ty, _ = _target_xy(tgt_points, h, w)
  far = (
    jnp.square(tx[:, :, None] - tx[:, None, :]) + jnp.square(ty[:, :, None] - ty[:, None, :])
  ) > neg_radius**2
  m = _weights(mask, tgt_points, b, s, h, w)
  neg_w = far * m[:, None, :]  # negatives must themselves be valid correspondences
  neg = jnp.sum(neg_w * jnp.square(jax.nn.relu(neg_margin - d)), -1) / jnp.maximum(
    jnp.sum(neg_w, -1), 1.0
  )
  return _reduce(pos + neg, m, axis_name)


def _hardest_contrastive(
  desc_src,
  desc_tgt,
  src_points,
  tgt_points,
  mask=None,
  pos_margin=0.1,
  neg_margin=1.4,
  diameter=10.0,
  axis_name=None,
):
  b, h, w, _ = desc_src.shape
  s = src_points.shape[1]
  heat = _heatmaps(desc_src, desc_tgt, src_points).reshape(b, s, h * w)
  tx, ty, idx = _target_xy(tgt_points, h, w)
  d_pos = _descriptor_distance(_at(heat, idx))
  gx, gy = _pixel_grid(h, w)
  outside = (jnp.square(gx - tx[..., None]) + jnp.square(gy - ty[..., None])) > (diameter / 2) ** 2
  hardest = jnp.max(jnp.where(outside, heat, -2.0), axis=-1)
  d_neg = _descriptor_distance(hardest)
  per = jnp.square(jax.nn.relu(d_pos - pos_margin)) + jnp.square(jax.nn.relu(neg_margin - d_neg))
  return _reduce(per, _weights(mask, tgt_points, b, s, h, w), axis_name)


def _public(core: Callable, name: str, doc: str):
  jitted = jax.jit(core, static_argnames=("axis_name",))

  @functools.wraps(core)
  def loss(desc_src, desc_tgt, src_points, tgt_points, mask=None, **hyper):
    _check_maps(desc_src, desc_tgt)
    h, w = desc_src.shape[1:3]
    check_points(src_points, h, w, "src_points")
    check_points(tgt_points, h, w, "tgt_points")
    if src_points.shape != tgt_points.shape or src_points.shape[:1] != desc_src.shape[:1]:
      raise ValueError(
        f"src_points {src_points.shape} and tgt_points {tgt_points.shape} must "
        f"both be (B, S, 2) with B = {desc_src.shape[0]}"
      )
    return jitted(desc_src, desc_tgt, src_points, tgt_points, mask, **hyper)

  loss.__name__ = name
  loss.__qualname__ = name
  loss.__doc__ = doc
  loss.core = core  # un-jitted pure function, for use inside other traced code
  return loss


relative_response_loss = _public(
  _rr,
  "relative_response_loss",
  """Relative Response loss (paper Eq. 1), exactly as the authors implemented it.

For each correspondence the source descriptor's heatmap over the target map is turned
into a response `exp(scale * (0.5 * cos + 0.5 - threshold))` normalised over all H*W
pixels, which equals a spatial softmax of `(scale / 2) * cos`; the loss is
`-log(eps + response at the ground-truth target)`, reduced as
`sum(m * l) / (1 + sum(m))`. Evaluated with log-sum-exp, so it is stable for any scale.

Shapes: `(B,H,W,C), (B,H,W,C), (B,S,2), (B,S,2), mask (B,S) | (B,H,W) | None -> ()`.
""",
)

softargmax_loss = _public(
  _softargmax,
  "softargmax_loss",
  """Softargmax ablation (Honari et al. 2018).

Euclidean pixel distance between the soft-argmax location (expectation of the pixel grid
under the spatial softmax of `(scale/2) * cos`) and the target; reduced like RR.
""",
)

softmax_bce_loss = _public(
  _softmax_bce,
  "softmax_bce_loss",
  """Spatial softmax + BCE ablation (He et al. 2017 style).

Per-pixel binary cross-entropy between the spatial softmax of `(scale/2) * cos` and a
Gaussian target heatmap of std `sigma` px centred at the target and normalised to sum
to 1 over the image (so both maps are distributions and the minimum is reachable),
summed over pixels.
""",
)

softargmax_bce_loss = _public(
  _softargmax_bce,
  "softargmax_bce_loss",
  """Softargmax + BCE ablation: `softargmax_loss + bce_weight * softmax_bce_loss`.""",
)

rr_softargmax_loss = _public(
  _rr_softargmax,
  "rr_softargmax_loss",
  """RR + Softargmax ablation: `relative_response_loss + softargmax_weight * softargmax_loss`.""",
)

contrastive_loss = _public(
  _contrastive,
  "contrastive_loss",
  """UCN contrastive loss (Choy et al. 2016) with margins (as in FCGF).

Positives: `relu(d(f_s, f_t) - pos_margin)^2` for each correspondence. Negatives: every other
correspondence's target descriptor in the same pair whose location is more than
`neg_radius` px away: `relu(neg_margin - d)^2`, averaged. `d = ||a - b|| = sqrt(2 - 2 cos)`.
""",
)

hardest_contrastive_loss = _public(
  _hardest_contrastive,
  "hardest_contrastive_loss",
  """Hardest-contrastive loss (FCGF, Choy et al. 2019) on dense maps.

`relu(d_pos - pos_margin)^2 + relu(neg_margin - d_neg)^2`, where `d_neg` is the distance to
the most similar target pixel outside a disc of diameter `diameter` px around the true
target (the hardest negative over the whole map).
""",
)

LOSSES: dict[str, Callable] = {
  "rr": relative_response_loss,
  "softargmax": softargmax_loss,
  "softargmax_bce": softargmax_bce_loss,
  "softmax_bce": softmax_bce_loss,
  "rr_softargmax": rr_softargmax_loss,
  "contrastive": contrastive_loss,
  "hardest_contrastive": hardest_contrastive_loss,
}


def symmetric_loss(
  loss_fn: Callable, desc_src, desc_tgt, src_points, tgt_points, mask=None, **hyper
):
  """`0.5 * loss(src -> tgt) + 0.5 * loss(tgt -> src)`, as the original training script.

  `mask` must be per-correspondence `(B, S)` (or None) here, since the two directions
  sample an image mask at different points. Pass `loss_fn.core` inside traced code.
  """
  return 0.5 * (
    loss_fn(desc_src, desc_tgt, src_points, tgt_points, mask, **hyper)
    + loss_fn(desc_tgt, desc_src, tgt_points, src_points, mask, **hyper)
  )
