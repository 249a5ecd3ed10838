"""Coarse-to-fine cycle-consistent dense matching (an approximate, faster `dense_match`).

1. Both descriptor maps are average-pooled by `factor` (default 4, so 1/16 of the pixels)
   and re-normalised to unit length.
2. Each query's full-resolution descriptor is matched against the pooled map B
   (blocked matrix product + arg-max, as in `dense_match`): the best coarse cell.
3. The match is refined at full resolution: arg-max over a `(factor + 2 * radius)^2`
   window of map B around the upsampled coarse cell (8x8 by default).
4. The cycle check does the same backwards: the target's descriptor is matched to the
   pooled map A, refined in a window of map A, and the query is kept when the round trip
   lands strictly within `cycle_threshold` px.

The matrix work is about `1 / factor^2` of `dense_match`'s (plus the small windows); the
price is that a true match whose coarse cell does not win at 1/`factor` resolution is
missed (or lands elsewhere), and ties are broken within the window, not over the map.
`benchmarks/matching_options.py` measures both on a synthetic pair.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ddl_jax import matching, ops

_HI = jax.lax.Precision.HIGHEST
DEFAULT_WINDOW_BYTES = 64 * 2**20  # gathered refinement windows per chunk (upper bound)


def pool_descriptors(desc, factor: int):
  """`(H, W, C) -> (ceil(H/f), ceil(W/f), C)`: mean over `f x f` cells, re-normalised.

  A partial cell at the bottom/right border averages only the pixels it covers.
  """
  h, w, c = desc.shape
  hc, wc = -(-h // factor), -(-w // factor)
  ph, pw = hc * factor - h, wc * factor - w
  x = desc.astype(jnp.float32)
  if ph or pw:
    # Zero padding adds nothing to the sums; divide by the true pixel counts.
    x = jnp.pad(x, ((0, ph), (0, pw), (0, 0)))
  s = x.reshape(hc, factor, wc, factor, c).sum(axis=(1, 3))
  if ph or pw:
    ones = jnp.pad(jnp.ones((h, w), jnp.float32), ((0, ph), (0, pw)))
    s = s / ones.reshape(hc, factor, wc, factor).sum(axis=(1, 3))[..., None]
  else:
    s = s / float(factor * factor)
  return ops.l2_normalize(s, axis=-1)


def _window_side(n: int, factor: int, radius: int) -> int:
  return min(n, factor + 2 * radius)


def _locate(q, coarse, fine, factor: int, radius: int, pixel_block: int):
  """Full-resolution match of queries `q (Q, C)`: coarse arg-max, then a window arg-max.

  `coarse`: `(hc * wc, C)` pooled map (flattened), `fine`: `(H, W, C)` full map.
  Returns 1D full-resolution indices `(Q,)`, scores `(Q,)` and a NaN flag.
  """
  h, w, c = fine.shape
  wc = -(-w // factor)
  cell, _, nan = matching._best_match(q, coarse, pixel_block)
  cy, cx = cell // wc, cell % wc
  sh, sw = _window_side(h, factor, radius), _window_side(w, factor, radius)
  y0 = jnp.clip(cy * factor - radius, 0, h - sh)
  x0 = jnp.clip(cx * factor - radius, 0, w - sw)
  rows = fine.reshape(h, w * c)  # a window is `sh` contiguous row segments of `sw * c` values

  def window_scores(y, x, v):
    win = jax.lax.dynamic_slice(rows, (y, x * c), (sh, sw * c)).reshape(sh * sw, c)
    return jnp.dot(win, v, precision=_HI, preferred_element_type=jnp.float32)

  s = jax.vmap(window_scores)(y0, x0, q)  # (Q, sh * sw)
  k = jnp.argmax(s, axis=-1).astype(jnp.int32)
  score = jnp.take_along_axis(s, k[:, None], axis=1)[:, 0]
  nan = nan | jnp.any(jnp.isnan(score))
  return (y0 + k // sw) * w + (x0 + k % sw), score, nan


@functools.partial(
  jax.jit, static_argnames=("factor", "radius", "chunk", "compute_dtype", "pixel_block")
)
def _c2f_jit(
  desc_a, desc_b, idx_a, cycle_threshold, factor, radius, chunk, compute_dtype, pixel_block
):
  h, w, c = desc_a.shape
  dt = compute_dtype
  fa, fb = desc_a.astype(dt), desc_b.astype(dt)
  ca = pool_descriptors(desc_a, factor).reshape(-1, c).astype(dt)
  cb = pool_descriptors(desc_b, factor).reshape(-1, c).astype(dt)
  a_flat, b_flat = fa.reshape(h * w, c), fb.reshape(h * w, c)

  def one_chunk(idx):
    t, score, nan_b = _locate(jnp.take(a_flat, idx, axis=0), cb, fb, factor, radius, pixel_block)
    r, _, nan_a = _locate(jnp.take(b_flat, t, axis=0), ca, fa, factor, radius, pixel_block)
    return t, r, score, nan_a | nan_b

  t, r, score, nan = jax.lax.map(one_chunk, idx_a.reshape(-1, chunk))
  out = matching._finish(idx_a, t.reshape(-1), r.reshape(-1), score.reshape(-1), w, cycle_threshold)
  out["has_nan"] = jnp.any(nan)
  return out


def coarse_to_fine_match(
  desc_a,
  desc_b,
  points_a,
  cycle_threshold: float = 3.0,
  factor: int = 4,
  radius: int | None = None,
  chunk_size: int | None = None,
  compute_dtype="float32",
  pixel_block: int | None = None,
):
  """Approximate `dense_match`: match at 1/`factor` resolution, refine at full resolution.

  Args:
    desc_a, desc_b: `(H, W, C)` unit-norm descriptor maps.
    points_a: `(N, 2)` query (x, y) pixel coordinates in A (nearest pixel).
    cycle_threshold: keep a query when the back-match lands strictly closer than this (px).
    factor: pooling factor of the coarse maps (4: 1/4 resolution in each direction).
    radius: full-resolution margin around the upsampled coarse cell searched in the
      refinement (default `factor // 2`: an 8x8 window for factor 4; larger radii were
      not more accurate on the synthetic benchmark, only slower).
    chunk_size: queries per chunk (default from the window memory, at most 1024).
    compute_dtype: `"float32"` or `"bfloat16"` for the coarse products and the windows.
    pixel_block: pixels per coarse response tile (see `dense_match`).

  Returns:
    the same dict as `dense_match`: `points_b`, `valid`, `cycle_error`, `score`,
    `points_a_back`.
  """
  factor = int(factor)
  if factor < 1:
    raise ValueError(f"factor must be >= 1, got {factor}")
  radius = max(1, factor // 2) if radius is None else int(radius)
  if radius < 0:
    raise ValueError(f"radius must be >= 0, got {radius}")
  idx, h, w = matching._prepare(desc_a, desc_b, points_a, batched=False)
  n = idx.shape[0]
  if n == 0:
    return matching._empty()
  c = desc_a.shape[-1]
  hc, wc = -(-h // factor), -(-w // factor)
  if chunk_size is not None and int(chunk_size) < 1:
    raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
  if chunk_size:
    chunk = int(chunk_size)
  else:
    side = _window_side(h, factor, radius) * _window_side(w, factor, radius)
    chunk = matching.auto_chunk_size(side * c, DEFAULT_WINDOW_BYTES)
  padded, chunk = matching.query_bucket(n, chunk)
  block = matching.pixel_block_size(hc * wc, pixel_block, chunk)
  idx = np.pad(idx, (0, padded - n))
  out = _c2f_jit(
    desc_a,
    desc_b,
    jnp.asarray(idx),
    jnp.float32(cycle_threshold),
    factor=factor,
    radius=radius,
    chunk=chunk,
    compute_dtype=jnp.dtype(compute_dtype),
    pixel_block=block,
  )
  if bool(out.pop("has_nan")):
    raise ValueError("coarse_to_fine_match: desc_a or desc_b contains NaN")
  if padded == n:
    return out
  return {k: v[:n] for k, v in out.items()}


def coarse_to_fine_flops(
  num_queries: int,
  height: int,
  width: int,
  channels: int,
  factor: int = 4,
  radius: int | None = None,
) -> float:
  """Multiply-add work (as flops) of the coarse products and refinement windows."""
  radius = max(1, factor // 2) if radius is None else radius
  hc, wc = -(-height // factor), -(-width // factor)
  win = _window_side(height, factor, radius) * _window_side(width, factor, radius)
  return 2 * 2.0 * num_queries * channels * (hc * wc + win)


__all__ = ["coarse_to_fine_match", "pool_descriptors", "coarse_to_fine_flops"]
