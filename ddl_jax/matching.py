"""Cycle-consistent dense matching (the paper's "Dense Feature Matching").

For each query pixel in map A, the target is the arg-max of its heatmap (dot products)
over map B; the target's descriptor is then matched back into map A, and the query is
kept when the round trip lands strictly within `cycle_threshold` px of where it started.

The work is two matrix products per chunk of queries plus arg-maxes, inside one jitted
program that loops over chunks with `lax.map`: peak memory is O(chunk x H x W), never
O(N x H x W).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ddl_jax.losses import check_points

_HI = jax.lax.Precision.HIGHEST
DEFAULT_MAX_CHUNK_BYTES = 96 * 2 ** 20  # per response matrix (forward and backward each)
_GRANULE = 16


def auto_chunk_size(num_pixels: int, max_chunk_bytes: int = DEFAULT_MAX_CHUNK_BYTES) -> int:
  """Largest multiple of 16 queries whose `(chunk, H*W)` float32 response fits the budget."""
  c = max_chunk_bytes // (4 * max(num_pixels, 1))
  return int(max(_GRANULE, min(1024, c // _GRANULE * _GRANULE)))


def query_bucket(n: int, chunk_size: int) -> tuple[int, int]:
  """Padded query count and chunk size used for `n` queries.

  Below one chunk, queries are padded to a multiple of 16 (one chunk of that size);
  above, to a whole number of chunks. Calls with N in the same bucket share a compiled
  program.
  """
  if n <= chunk_size:
    c = max(_GRANULE, -(-n // _GRANULE) * _GRANULE)
    return c, c
  return -(-n // chunk_size) * chunk_size, chunk_size


def _match_indices(desc_a, desc_b, idx_a, chunk: int, compute_dtype):
  """Core: `(H,W,C), (H,W,C), (Np,) -> t (Np,), r (Np,), score (Np,)` (1D pixel indices)."""
  h, w, c = desc_a.shape
  a = desc_a.reshape(h * w, c)
  b = desc_b.reshape(h * w, c)
  a_c, b_c = a.astype(compute_dtype), b.astype(compute_dtype)

  def one_chunk(idx):
    q = jnp.take(a_c, idx, axis=0)                                       # (chunk, C)
    fwd = jnp.dot(q, b_c.T, precision=_HI, preferred_element_type=jnp.float32)
    t = jnp.argmax(fwd, axis=1).astype(jnp.int32)                        # (chunk,)
    score = jnp.take_along_axis(fwd, t[:, None], axis=1)[:, 0]
    back = jnp.dot(jnp.take(b_c, t, axis=0), a_c.T, precision=_HI,
                   preferred_element_type=jnp.float32)
    r = jnp.argmax(back, axis=1).astype(jnp.int32)
    return t, r, score

  t, r, score = jax.lax.map(one_chunk, idx_a.reshape(-1, chunk))
  return t.reshape(-1), r.reshape(-1), score.reshape(-1)


def _finish(idx_a, t, r, score, w: int, cycle_threshold):
  xa = jnp.stack([idx_a % w, idx_a // w], -1).astype(jnp.float32)
  xr = jnp.stack([r % w, r // w], -1).astype(jnp.float32)
  err = jnp.sqrt(jnp.sum(jnp.square(xr - xa), -1))
  points_b = jnp.stack([t % w, t // w], -1).astype(jnp.int32)
  return {"points_b": points_b, "valid": err < cycle_threshold, "cycle_error": err,
          "score": score, "points_a_back": xr.astype(jnp.int32)}


def _nan_flag(*maps):
  return functools.reduce(jnp.logical_or, [jnp.isnan(jnp.sum(m)) for m in maps])


@functools.partial(jax.jit, static_argnames=("chunk", "compute_dtype"))
def _dense_match_jit(desc_a, desc_b, idx_a, cycle_threshold, chunk, compute_dtype):
  t, r, score = _match_indices(desc_a, desc_b, idx_a, chunk, compute_dtype)
  out = _finish(idx_a, t, r, score, desc_a.shape[1], cycle_threshold)
  out["has_nan"] = _nan_flag(desc_a, desc_b)
  return out


@functools.partial(jax.jit, static_argnames=("chunk", "compute_dtype"))
def _dense_match_batched_jit(desc_a, desc_b, idx_a, cycle_threshold, chunk, compute_dtype):
  def one(da, db, ia):
    t, r, score = _match_indices(da, db, ia, chunk, compute_dtype)
    return _finish(ia, t, r, score, da.shape[1], cycle_threshold)
  out = jax.vmap(one)(desc_a, desc_b, idx_a)
  out["has_nan"] = _nan_flag(desc_a, desc_b)
  return out


def _prepare(desc_a, desc_b, points_a, batched: bool):
  nd = 4 if batched else 3
  shape = "(P, H, W, C)" if batched else "(H, W, C)"
  for name, d in (("desc_a", desc_a), ("desc_b", desc_b)):
    if getattr(d, "ndim", None) != nd:
      raise ValueError(f"{name} must be {shape}, got shape {getattr(d, 'shape', None)}")
  if desc_a.shape != desc_b.shape:
    raise ValueError(f"desc_a {desc_a.shape} and desc_b {desc_b.shape} must have the same shape")
  pts = np.asarray(points_a)
  want = (desc_a.shape[0], None, 2) if batched else (None, 2)
  if pts.ndim != len(want) or pts.shape[-1] != 2 or (batched and pts.shape[0] != want[0]):
    raise ValueError(f"points_a must be {'(P, N, 2)' if batched else '(N, 2)'} (x, y), got {pts.shape}")
  h, w = desc_a.shape[-3:-1]
  check_points(pts, h, w, "points_a")
  p = np.rint(pts).astype(np.int64)
  return (p[..., 0] + p[..., 1] * w).astype(np.int32), h, w


def _empty(lead=()):
  return {"points_b": np.zeros((*lead, 0, 2), np.int32), "valid": np.zeros((*lead, 0), bool),
          "cycle_error": np.zeros((*lead, 0), np.float32), "score": np.zeros((*lead, 0), np.float32),
          "points_a_back": np.zeros((*lead, 0, 2), np.int32)}


def _run(jitted, desc_a, desc_b, idx, n, cycle_threshold, chunk_size, max_chunk_bytes, dtype):
  h, w = desc_a.shape[-3:-1]
  chunk = chunk_size or auto_chunk_size(h * w, max_chunk_bytes)
  padded, chunk = query_bucket(n, chunk)
  pad = [(0, 0)] * (idx.ndim - 1) + [(0, padded - n)]
  idx = np.pad(idx, pad)  # padding queries point at pixel 0 and are cut off below
  out = jitted(desc_a, desc_b, jnp.asarray(idx), jnp.float32(cycle_threshold), chunk,
               jnp.dtype(dtype))
  if bool(out.pop("has_nan")):
    raise ValueError("dense_match: desc_a or desc_b contains NaN (check the model/variables)")
  return {k: v[..., :n, :] if v.ndim == idx.ndim + 1 else v[..., :n] for k, v in out.items()}


def dense_match(desc_a, desc_b, points_a, cycle_threshold: float = 3.0, chunk_size: int | None = None,
                max_chunk_bytes: int = DEFAULT_MAX_CHUNK_BYTES, compute_dtype="float32"):
  """Cycle-consistent dense matching of query points from map A into map B.

  Args:
    desc_a, desc_b: `(H, W, C)` descriptor maps (unit norm, as from `describe`).
    points_a: `(N, 2)` query (x, y) pixel coordinates in A (rounded to the nearest pixel).
    cycle_threshold: keep a query when the back-match lands strictly closer than this (px).
    chunk_size: queries per chunk; default from `max_chunk_bytes` per response matrix.
    compute_dtype: `"float32"` (default) or `"bfloat16"` for the matrix products
      (accumulated in float32).

  Returns:
    dict with `points_b (N, 2)` int32 (x, y) arg-max in B, `valid (N,)` bool,
    `cycle_error (N,)` float32 px, `score (N,)` float32 similarity at the match, and
    `points_a_back (N, 2)` int32. N = 0 gives empty arrays.
  """
  idx, _, _ = _prepare(desc_a, desc_b, points_a, batched=False)
  n = idx.shape[0]
  if n == 0:
    return _empty()
  return _run(_dense_match_jit, desc_a, desc_b, idx, n, cycle_threshold, chunk_size,
              max_chunk_bytes, compute_dtype)


def dense_match_batched(desc_a, desc_b, points_a, cycle_threshold: float = 3.0,
                        chunk_size: int | None = None,
                        max_chunk_bytes: int = DEFAULT_MAX_CHUNK_BYTES, compute_dtype="float32"):
  """`dense_match` over P image pairs at once (vmapped).

  Shapes: `(P, H, W, C), (P, H, W, C), (P, N, 2) -> dict of (P, N, ...)`. Pad query sets
  of different sizes to a common N yourself and ignore the padded results. Memory is
  O(P x chunk x H x W).
  """
  idx, _, _ = _prepare(desc_a, desc_b, points_a, batched=True)
  n = idx.shape[1]
  if n == 0:
    return _empty((idx.shape[0],))
  return _run(_dense_match_batched_jit, desc_a, desc_b, idx, n, cycle_threshold,
              chunk_size, max_chunk_bytes, compute_dtype)


def matching_flops(num_queries: int, height: int, width: int, channels: int) -> float:
  """Floating-point operations of the two matrix products of `dense_match`."""
  return 2 * 2.0 * num_queries * channels * height * width


__all__ = ["dense_match", "dense_match_batched", "auto_chunk_size", "query_bucket",
           "matching_flops"]
