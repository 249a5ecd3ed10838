"""Coarse-to-fine dense matching by pooling: an approximation of `dense_match`.

`coarse_to_fine_match` finds one candidate per query on a 1/`factor` pooled map and
refines it in a small full-resolution window; it is not certified, and it loses accuracy
on noisy pairs (`benchmarks/matching_options.py`, `benchmarks/sfm_matching.py`). The
certified fast matcher, with exhaustive matching's answers, is `ddl_jax.fast_matching`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ddl_jax import matching, ops
from ddl_jax.errors import DDLError
from ddl_jax.fast_matching import _argmax_rows, _dot, _finish, _pad_last, _prepare

DEFAULT_WINDOW_BYTES = 64 * 2**20  # `coarse_to_fine_match`: refinement windows per chunk

# ----------------------------------------------------------------------------- pooled approximation


def pool_descriptors(desc, factor: int):
  """`(H, W, C) -> (ceil(H/f), ceil(W/f), C)`: mean over `f x f` cells, re-normalised.

  A partial cell at the bottom/right border averages only the pixels it covers.
  """
  h, w, c = desc.shape
  hc, wc = -(-h // factor), -(-w // factor)
  pad = ((0, hc * factor - h), (0, wc * factor - w))
  s = jnp.pad(desc.astype(jnp.float32), pad + ((0, 0),)).reshape(hc, factor, wc, factor, c)
  count = jnp.pad(jnp.ones((h, w), jnp.float32), pad).reshape(hc, factor, wc, factor)
  return ops.l2_normalize(s.sum(axis=(1, 3)) / count.sum(axis=(1, 3))[..., None], axis=-1)


def _locate(q, coarse, fine, factor: int, radius: int, block: int):
  """Queries `q (Q, C)`: arg-max over the pooled map `coarse (cells, padded, C)`, then over
  a window of `fine (H, W, C)` around that cell: `(Q,)` pixel indices, responses."""
  h, w, c = fine.shape
  cell, _ = _argmax_rows(q, coarse, block, "highest")
  sh, sw = min(h, factor + 2 * radius), min(w, factor + 2 * radius)
  y0 = jnp.clip(cell // -(-w // factor) * factor - radius, 0, h - sh)
  x0 = jnp.clip(cell % -(-w // factor) * factor - radius, 0, w - sw)
  rows = fine.reshape(h, w * c)  # a window is `sh` contiguous row segments of `sw * c` values

  def window_scores(y, x, v):
    win = jax.lax.dynamic_slice(rows, (y, x * c), (sh, sw * c)).reshape(sh * sw, c)
    return _dot(win, v, "highest")

  s = jax.vmap(window_scores)(y0, x0, q)  # (Q, sh * sw)
  k = jnp.argmax(s, axis=-1).astype(jnp.int32)
  return (y0 + k // sw) * w + (x0 + k % sw), jnp.take_along_axis(s, k[:, None], axis=1)[:, 0]


@functools.partial(jax.jit, static_argnames=("factor", "radius", "chunk", "dtype", "block"))
def _c2f_jit(desc_a, desc_b, idx_a, factor, radius, chunk, dtype, block):
  h, w, c = desc_a.shape
  size = -(-(-(-h // factor) * -(-w // factor)) // block) * block
  ca, cb = (
    _pad_last(pool_descriptors(d, factor).reshape(-1, c).astype(dtype), size)
    for d in (desc_a, desc_b)
  )
  fa, fb = desc_a.astype(dtype), desc_b.astype(dtype)

  def one_chunk(idx):
    t, score = _locate(jnp.take(fa.reshape(-1, c), idx, axis=0), cb, fb, factor, radius, block)
    r, _ = _locate(jnp.take(fb.reshape(-1, c), t, axis=0), ca, fa, factor, radius, block)
    return t, r, score

  t, r, score = jax.lax.map(one_chunk, idx_a.reshape(-1, chunk))
  nan = jnp.isnan(jnp.sum(ca)) | jnp.isnan(jnp.sum(cb)) | jnp.any(jnp.isnan(score))
  return t.reshape(-1), r.reshape(-1), score.reshape(-1), nan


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
  """Approximate `dense_match`: one match at 1/`factor` resolution, refined at full resolution.

  Both maps are average-pooled by `factor` (re-normalised); a query's best pooled cell is
  refined by the arg-max over a `(factor + 2 radius)^2` window of the full map around it;
  the cycle check does the same backwards. Not certified: a true match whose cell does not
  win at the coarse level is missed (`fast_dense_match` is the exact search).

  Args: as `dense_match`, plus `factor` (pooling, default 4) and `radius` (window margin,
  default `factor // 2`: 8x8 windows for factor 4). Returns `dense_match`'s dict.
  """
  factor = int(factor)
  radius = max(1, factor // 2) if radius is None else int(radius)
  if factor < 1 or radius < 0:
    raise DDLError(f"coarse_to_fine_match: need factor >= 1, radius >= 0; got {factor}, {radius}")
  if chunk_size is not None and int(chunk_size) < 1:
    raise DDLError(f"coarse_to_fine_match: chunk_size must be >= 1, got {chunk_size}")
  idx, h, w = _prepare(desc_a, desc_b, points_a, False, "coarse_to_fine_match")
  n = len(idx)
  if n == 0:
    return _finish(idx, idx, idx, np.zeros(0, np.float32), w, cycle_threshold)
  side = min(h, factor + 2 * radius) * min(w, factor + 2 * radius)
  chunk = int(chunk_size or matching.auto_chunk_size(side * desc_a.shape[-1], DEFAULT_WINDOW_BYTES))
  padded, chunk = matching.query_bucket(n, chunk)
  block = matching.pixel_block_size(-(-h // factor) * -(-w // factor), pixel_block, chunk)
  ids = jnp.asarray(np.pad(idx, (0, padded - n)))
  t, r, score, nan = _c2f_jit(
    desc_a, desc_b, ids, factor, radius, chunk, jnp.dtype(compute_dtype), block
  )
  if bool(nan):
    raise DDLError("coarse_to_fine_match: desc_a or desc_b contains NaN")
  return _finish(idx, *(np.asarray(v)[:n] for v in (t, r, score)), w, cycle_threshold)


__all__ = [
  "coarse_to_fine_match",
  "pool_descriptors",
]
