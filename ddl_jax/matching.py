"""Cycle-consistent dense matching (the paper's "Dense Feature Matching").

For each query pixel in map A, the target is the arg-max of its heatmap (dot products)
over map B; the target's descriptor is then matched back into map A, and the query is
kept when the round trip lands strictly within `cycle_threshold` px of where it started.

The work is two matrix products per query plus arg-maxes, inside one jitted program:

* queries are processed in chunks (`lax.map`), pixels in blocks (`lax.scan`), so only a
  `(chunk, pixel_block)` tile of responses exists at a time (a few MB, cache-resident):
  peak memory is O(chunk x pixel_block), never O(N x H x W);
* each tile's arg-max is two-level: a max over groups of `_GROUP` adjacent pixels (a
  cheap vectorised reduction), the arg-max over the group maxima, then the arg-max inside
  the winning group. This returns exactly the first maximal index, like `jnp.argmax`,
  at a fraction of the cost of XLA:CPU's variadic arg-max reduction, which is otherwise
  as expensive as the matrix product itself. Blocks are merged with a strict `>`, so ties
  keep the lowest pixel index;
* a NaN anywhere in either map makes the first query's responses NaN there, so it is
  detected from one row per tile, without an extra pass over the maps.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ddl_jax.losses import check_points
from ddl_jax.ops import resolve_precision

DEFAULT_MAX_CHUNK_BYTES = 96 * 2**20  # per (chunk, pixel_block) response tile (upper bound)
DEFAULT_PIXEL_BLOCK = 2048  # pixels per response tile
DEFAULT_MAX_CHUNK = 1024  # queries per chunk
_GRANULE = 16
_POW2_LIMIT = 128  # query buckets: powers of two up to here
_GROUP = 32  # pixels per group of the two-level arg-max
_TILE_ELEMENTS = DEFAULT_MAX_CHUNK * DEFAULT_PIXEL_BLOCK  # default tile: 8 MB of float32
_MAX_AUTO_BLOCK = 4096


def auto_chunk_size(num_pixels: int, max_chunk_bytes: int = DEFAULT_MAX_CHUNK_BYTES) -> int:
  """Largest multiple of 16 queries (at most 1024) whose `(chunk, num_pixels)` float32 tile fits.

  `num_pixels` is the width of one response tile (`pixel_block`, or H*W when the map is
  smaller than a block).
  """
  c = max_chunk_bytes // (4 * max(num_pixels, 1))
  return int(max(_GRANULE, min(DEFAULT_MAX_CHUNK, c // _GRANULE * _GRANULE)))


def query_bucket(n: int, chunk_size: int) -> tuple[int, int]:
  """Padded query count and chunk size used for `n` queries.

  Below one chunk, queries are padded (one chunk of that size) to the next power of two
  from 16 up to 128, then to a multiple of 128, so that evaluating many pairs with
  different N compiles few programs (11 below a 1024-query chunk) and pads less
  than 2x; where that would exceed `chunk_size`, to a multiple of 16. Above one chunk,
  to a whole number of chunks. Calls with N in the same bucket share a compiled program.
  """
  if n <= chunk_size:
    if n <= _POW2_LIMIT:
      c = max(_GRANULE, 1 << max(0, int(n) - 1).bit_length())
    else:
      c = -(-n // _POW2_LIMIT) * _POW2_LIMIT
    if c > chunk_size:
      c = max(_GRANULE, -(-n // _GRANULE) * _GRANULE)
    return c, c
  return -(-n // chunk_size) * chunk_size, chunk_size


def pixel_block_size(
  num_pixels: int, pixel_block: int | None = None, chunk: int | None = None
) -> int:
  """Pixels per response tile, a multiple of the arg-max group (32).

  Default: about `_TILE_ELEMENTS` responses per tile (2048 pixels for 1024-query chunks,
  4096 for chunks of up to 512 queries, where per-block overheads show), and
  never more than the map (rounded up to a group).
  """
  if pixel_block is None:
    q = DEFAULT_MAX_CHUNK if chunk is None else max(int(chunk), 1)
    p = min(_MAX_AUTO_BLOCK, max(DEFAULT_PIXEL_BLOCK, _TILE_ELEMENTS // q))
  else:
    p = int(pixel_block)
    if p < 1:
      raise ValueError(f"pixel_block must be >= 1, got {pixel_block}")
  p = max(_GROUP, p // _GROUP * _GROUP)
  return min(p, -(-num_pixels // _GROUP) * _GROUP)


# ----------------------------------------------------------------------------- kernels


def _tile_argmax(s, offset):
  """`(Q, P)` responses (P a multiple of `_GROUP`) -> first arg-max + offset `(Q,)`, max `(Q,)`,
  and a NaN flag `()`.

  XLA:CPU's vectorised max-reduction does not propagate NaN, so NaNs are detected
  separately from the sum of the first query's responses: a NaN in the map makes that
  query's response NaN at that pixel (and a NaN query makes its whole row NaN).
  """
  q, p = s.shape
  g = s.reshape(q, p // _GROUP, _GROUP)
  gmax = jnp.max(g, axis=-1)  # (Q, P / G)
  k = jnp.argmax(gmax, axis=-1).astype(jnp.int32)  # first group with the max
  best = jnp.take_along_axis(gmax, k[:, None], axis=1)[:, 0]
  inner = jnp.take_along_axis(g, k[:, None, None], axis=1)[:, 0]  # (Q, G)
  j = jnp.argmax(inner, axis=-1).astype(jnp.int32)  # first position in it
  return offset + k * _GROUP + j, best, jnp.isnan(jnp.sum(s[0]))


def _merge(acc, new):
  """Keep the earlier block unless the new one is strictly better (first index on ties)."""
  (i0, m0, n0), (i1, m1, n1) = acc, new
  take = m1 > m0
  return jnp.where(take, i1, i0), jnp.where(take, m1, m0), n0 | n1


def _best_match(q, maps, pixel_block: int, prec):
  """Arg-max over pixels of `q (Q, C) @ maps (HW, C)^T`, blockwise.

  Returns `(Q,) int32` indices, `(Q,) float32` maxima and a `()` NaN flag.
  """
  hw, c = maps.shape
  nq = q.shape[0]
  nb = hw // pixel_block
  tail = hw - nb * pixel_block

  def dot(block):
    return jnp.dot(q, block.T, precision=prec, preferred_element_type=jnp.float32)

  acc = None
  if nb == 1:
    acc = _tile_argmax(dot(maps[:pixel_block]), 0)
  elif nb > 1:
    # Blocks are read in place (dynamic slices of the whole map): slicing off the tail
    # first would copy the map.
    def body(carry, off):
      block = jax.lax.dynamic_slice_in_dim(maps, off, pixel_block, axis=0)
      return _merge(carry, _tile_argmax(dot(block), off)), None

    init = (
      jnp.zeros((nq,), jnp.int32),
      jnp.full((nq,), -jnp.inf, jnp.float32),
      jnp.zeros((), bool),
    )
    offsets = jnp.arange(nb, dtype=jnp.int32) * pixel_block
    acc, _ = jax.lax.scan(body, init, offsets)
  if tail:
    # Pad the last block to a whole group with copies of the last pixel: a copy can only
    # tie with it and comes later, so the first-index rule never picks one.
    last = maps[nb * pixel_block :]
    pad = (-tail) % _GROUP
    if pad:
      last = jnp.concatenate([last, jnp.broadcast_to(maps[-1:], (pad, c))], axis=0)
    new = _tile_argmax(dot(last), nb * pixel_block)
    acc = new if acc is None else _merge(acc, new)
  return acc


def _match_indices(desc_a, desc_b, idx_a, chunk: int, compute_dtype, pixel_block: int, prec):
  """Core: `(H,W,C), (H,W,C), (Np,) -> t, r, score (Np,), has_nan ()` (1D pixel indices)."""
  h, w, c = desc_a.shape
  a = desc_a.reshape(h * w, c).astype(compute_dtype)
  b = desc_b.reshape(h * w, c).astype(compute_dtype)

  def one_chunk(idx):
    t, score, nan_b = _best_match(jnp.take(a, idx, axis=0), b, pixel_block, prec)
    r, _, nan_a = _best_match(jnp.take(b, t, axis=0), a, pixel_block, prec)
    return t, r, score, nan_a | nan_b

  t, r, score, nan = jax.lax.map(one_chunk, idx_a.reshape(-1, chunk))
  # Every chunk's forward pass sees all of map B and its backward pass all of map A.
  return t.reshape(-1), r.reshape(-1), score.reshape(-1), jnp.any(nan)


def _finish(idx_a, t, r, score, w: int, cycle_threshold):
  xa = jnp.stack([idx_a % w, idx_a // w], -1).astype(jnp.float32)
  xr = jnp.stack([r % w, r // w], -1).astype(jnp.float32)
  err = jnp.sqrt(jnp.sum(jnp.square(xr - xa), -1))
  points_b = jnp.stack([t % w, t // w], -1).astype(jnp.int32)
  return {
    "points_b": points_b,
    "valid": err < cycle_threshold,
    "cycle_error": err,
    "score": score,
    "points_a_back": xr.astype(jnp.int32),
  }


_STATIC = ("chunk", "compute_dtype", "pixel_block", "prec")


@functools.partial(jax.jit, static_argnames=_STATIC)
def _dense_match_jit(
  desc_a, desc_b, idx_a, cycle_threshold, chunk, compute_dtype, pixel_block, prec
):
  t, r, score, nan = _match_indices(desc_a, desc_b, idx_a, chunk, compute_dtype, pixel_block, prec)
  out = _finish(idx_a, t, r, score, desc_a.shape[1], cycle_threshold)
  out["has_nan"] = nan
  return out


@functools.partial(jax.jit, static_argnames=_STATIC)
def _dense_match_batched_jit(
  desc_a, desc_b, idx_a, cycle_threshold, chunk, compute_dtype, pixel_block, prec
):
  def one(da, db, ia):
    t, r, score, nan = _match_indices(da, db, ia, chunk, compute_dtype, pixel_block, prec)
    out = _finish(ia, t, r, score, da.shape[1], cycle_threshold)
    out["has_nan"] = nan
    return out

  out = jax.vmap(one)(desc_a, desc_b, idx_a)
  out["has_nan"] = jnp.any(out["has_nan"])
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
    raise ValueError(
      f"points_a must be {'(P, N, 2)' if batched else '(N, 2)'} (x, y), got {pts.shape}"
    )
  h, w = desc_a.shape[-3:-1]
  check_points(pts, h, w, "points_a")
  p = np.rint(pts).astype(np.int64)
  return (p[..., 0] + p[..., 1] * w).astype(np.int32), h, w


def _empty(lead=()):
  return {
    "points_b": np.zeros((*lead, 0, 2), np.int32),
    "valid": np.zeros((*lead, 0), bool),
    "cycle_error": np.zeros((*lead, 0), np.float32),
    "score": np.zeros((*lead, 0), np.float32),
    "points_a_back": np.zeros((*lead, 0, 2), np.int32),
  }


def _run(jitted, desc_a, desc_b, idx, n, cycle_threshold, opts: dict):
  chunk_size, max_chunk_bytes, pixel_block = (
    opts["chunk_size"],
    opts["max_chunk_bytes"],
    opts["pixel_block"],
  )
  prec = resolve_precision(opts["precision"])
  h, w = desc_a.shape[-3:-1]
  if chunk_size is not None and int(chunk_size) < 1:
    raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
  if chunk_size:
    chunk = int(chunk_size)
  else:
    chunk = auto_chunk_size(pixel_block_size(h * w, pixel_block), max_chunk_bytes)
  padded, chunk = query_bucket(n, chunk)
  block = pixel_block_size(h * w, pixel_block, chunk)
  pad = [(0, 0)] * (idx.ndim - 1) + [(0, padded - n)]
  idx = np.pad(idx, pad)  # padding queries point at pixel 0 and are cut off below
  out = jitted(
    desc_a,
    desc_b,
    jnp.asarray(idx),
    jnp.float32(cycle_threshold),
    chunk=chunk,
    compute_dtype=jnp.dtype(opts["compute_dtype"]),
    pixel_block=block,
    prec=prec,
  )
  if bool(out.pop("has_nan")):
    raise ValueError("dense_match: desc_a or desc_b contains NaN (check the model/variables)")
  out = jax.device_get(out)  # numpy: cutting the padding off on the host compiles nothing
  if padded == n:
    return out
  return {k: v[..., :n, :] if v.ndim == idx.ndim + 1 else v[..., :n] for k, v in out.items()}


def dense_match(
  desc_a,
  desc_b,
  points_a,
  cycle_threshold: float = 3.0,
  chunk_size: int | None = None,
  max_chunk_bytes: int = DEFAULT_MAX_CHUNK_BYTES,
  compute_dtype="float32",
  pixel_block: int | None = None,
  precision: str = "auto",
):
  """Cycle-consistent dense matching of query points from map A into map B.

  Args:
    desc_a, desc_b: `(H, W, C)` descriptor maps (unit norm, as from `describe`).
    points_a: `(N, 2)` query (x, y) pixel coordinates in A (rounded to the nearest pixel).
    cycle_threshold: keep a query when the back-match lands strictly closer than this (px).
    chunk_size: queries per chunk; default from `max_chunk_bytes` per response tile
      (at most 1024).
    max_chunk_bytes: upper bound on one `(chunk, pixel_block)` float32 response tile.
    compute_dtype: `"float32"` (default) or `"bfloat16"` for the matrix products
      (accumulated in float32).
    pixel_block: pixels per response tile (a multiple of 32; default about 2M responses
      per tile: 2048 pixels for 1024-query chunks, 4096 for small N).
    precision: matrix-product precision, `"auto"` (float32 on the CPU, the fast TF32/bf16
      pass on GPU/TPU), `"highest"`, `"high"` or `"default"` (`ddl_jax.ops.precision_name`).

  Returns:
    dict of numpy arrays: `points_b (N, 2)` int32 (x, y) arg-max in B, `valid (N,)` bool,
    `cycle_error (N,)` float32 px, `score (N,)` float32 similarity at the match, and
    `points_a_back (N, 2)` int32. N = 0 gives empty arrays. The result does not depend
    on `chunk_size` or `pixel_block` (ties go to the lowest pixel index).

  Memory: besides the two maps, O(chunk x pixel_block) (about 8 MB by default) at any N.
  The pixel tiles are cached, so this runs at about the matrix-product rate.
  """
  idx, _, _ = _prepare(desc_a, desc_b, points_a, batched=False)
  n = idx.shape[0]
  if n == 0:
    return _empty()
  return _run(
    _dense_match_jit,
    desc_a,
    desc_b,
    idx,
    n,
    cycle_threshold,
    dict(
      chunk_size=chunk_size,
      max_chunk_bytes=max_chunk_bytes,
      compute_dtype=compute_dtype,
      pixel_block=pixel_block,
      precision=precision,
    ),
  )


def dense_match_batched(
  desc_a,
  desc_b,
  points_a,
  cycle_threshold: float = 3.0,
  chunk_size: int | None = None,
  max_chunk_bytes: int = DEFAULT_MAX_CHUNK_BYTES,
  compute_dtype="float32",
  pixel_block: int | None = None,
  precision: str = "auto",
):
  """`dense_match` over P image pairs at once (vmapped).

  Shapes: `(P, H, W, C), (P, H, W, C), (P, N, 2) -> dict of (P, N, ...)`. Pad query sets
  of different sizes to a common N yourself and ignore the padded results. Memory is
  O(P x chunk x pixel_block).
  """
  idx, _, _ = _prepare(desc_a, desc_b, points_a, batched=True)
  n = idx.shape[1]
  if n == 0:
    return _empty((idx.shape[0],))
  return _run(
    _dense_match_batched_jit,
    desc_a,
    desc_b,
    idx,
    n,
    cycle_threshold,
    dict(
      chunk_size=chunk_size,
      max_chunk_bytes=max_chunk_bytes,
      compute_dtype=compute_dtype,
      pixel_block=pixel_block,
      precision=precision,
    ),
  )


def refine_subpixel(desc_a, desc_b, points_a, points_b) -> np.ndarray:
  """Sub-pixel targets: a parabola through the responses around each integer match.

  Args:
    desc_a, desc_b: `(H, W, C)` descriptor maps; points_a `(N, 2)` (x, y) queries in A
      (rounded to the pixel, as in `dense_match`); points_b `(N, 2)` integer (x, y)
      targets in B (`dense_match`'s `points_b`).

  Returns:
    `(N, 2)` float32 (x, y): per axis, the vertex of the parabola through the query's
    responses at target - 1, target, target + 1 (offsets clipped to +-0.5 px; none at the
    image border or where the three responses are not peaked).
  """
  if getattr(desc_a, "ndim", None) != 3 or getattr(desc_b, "ndim", None) != 3:
    raise ValueError(
      f"desc_a, desc_b must be (H, W, C), got {getattr(desc_a, 'shape', None)}, "
      f"{getattr(desc_b, 'shape', None)}"
    )
  pa = np.rint(np.asarray(points_a)).astype(np.int64).reshape(-1, 2)
  pb = np.rint(np.asarray(points_b)).astype(np.int64).reshape(-1, 2)
  if len(pa) != len(pb):
    raise ValueError(f"points_a {pa.shape} and points_b {pb.shape} must have the same length")
  h, w = desc_b.shape[:2]
  check_points(pa, *desc_a.shape[:2], "points_a")
  check_points(pb, h, w, "points_b")
  out = pb.astype(np.float32)
  if len(pa) == 0:
    return out
  # gather on the maps' own device (jax arrays stay there: only 5 descriptors per match move)
  xp = jnp if isinstance(desc_b, jax.Array) or isinstance(desc_a, jax.Array) else np
  q = xp.asarray(desc_a)[pa[:, 1], pa[:, 0]].astype(xp.float32)  # (N, C)
  db = xp.asarray(desc_b)

  def resp(dx, dy):
    x, y = np.clip(pb[:, 0] + dx, 0, w - 1), np.clip(pb[:, 1] + dy, 0, h - 1)
    return np.asarray(xp.einsum("nc,nc->n", q, db[y, x].astype(xp.float32)), np.float64)

  r0 = resp(0, 0)
  for axis, size in ((0, w), (1, h)):
    step = (1, 0) if axis == 0 else (0, 1)
    rm, rp = resp(-step[0], -step[1]), resp(*step)
    curv = rm - 2 * r0 + rp
    ok = (pb[:, axis] > 0) & (pb[:, axis] < size - 1) & (curv < 0)
    off = np.where(ok, 0.5 * (rm - rp) / np.where(ok, curv, -1.0), 0.0)
    out[:, axis] += np.clip(off, -0.5, 0.5).astype(np.float32)
  return out


def matching_flops(num_queries: int, height: int, width: int, channels: int) -> float:
  """Floating-point operations of the two matrix products of `dense_match`."""
  return 2 * 2.0 * num_queries * channels * height * width


__all__ = [
  "dense_match",
  "dense_match_batched",
  "refine_subpixel",
  "auto_chunk_size",
  "query_bucket",
  "pixel_block_size",
  "matching_flops",
]
