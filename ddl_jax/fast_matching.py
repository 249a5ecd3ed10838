"""Certified fast dense matching: `dense_match`'s answers with less work.

`fast_dense_match` gives exhaustive `ddl_jax.dense_match`'s answers (same arguments, same
dict) with less work. Its coarse level is a low-rank view of the descriptors, not a
low-resolution one: learned descriptors differ between neighbouring pixels, so pooled maps
are a poor proxy (shipped model, 256x320, DoG queries: the pooled 4x4 cell holding the
exhaustive arg-max ranks first for about half of the queries, and bounds over pooled cells
leave hundreds of the 5120 cells in play). Per direction (A -> B for the target, B -> A
for the cycle check) and query q:

1. Basis `V (C, rank)`, orthonormal: the maps' main directions (top eigenvectors of the
   Gram matrix of a pixel subsample of both). A descriptor x splits into `V^T x` and a
   residual of norm `rho(x)`, so (Cauchy-Schwarz) `q . b <= U(q, b) = (V^T q) . (V^T b) +
   rho(q) rho(b)` for every q, b: a `rank + 1`-dimensional product.
2. Coarse pass: U of q against every pixel, reduced to its maximum per `tile x tile`
   square; the best `groups` squares are the candidates.
3. Refinement: U of their pixels, then the exact response (all C channels) of the best
   `pixels` of those; the best of these (lowest pixel index on ties) is the answer.
4. Certificate: the answer beats the bound of every pixel not scored exactly (the next
   square's and the next pixel's) by a rounding margin; then it is the exhaustive arg-max.
5. Fallback (`fallback=True`): queries whose search is not certified are searched over the
   whole map, with `dense_match`'s blocked arithmetic.

Each distinct query, and each distinct target for the cycle check, is searched once. So
every answer is exhaustive matching's, up to responses equal within float rounding (~1e-6)
that two implementations may order differently (and `score` may differ in the last bits).
The work is about `(rank + 1) / C` of `dense_match`'s products plus the reductions, the
candidates and the uncertified share (`return_certified=True`); `benchmarks/
sfm_matching.py` measures time and agreement on synthetic sequences.
"""

from __future__ import annotations

import functools
import inspect
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ddl_jax import matching, ops
from ddl_jax.errors import DDLError
from ddl_jax.losses import check_points

_PRECISIONS = {k: getattr(jax.lax.Precision, k.upper()) for k in ("highest", "high", "default")}
# Input rounding of one product pass (float32: none; bf16x3; one bf16 or TF32 pass)
_INPUT_ROUNDING = {"highest": 0.0, "high": 2.0**-16, "default": 2.0**-8}
_BASIS_SAMPLES = 8192  # pixels per map for the Gram matrix of the basis
_OVERSAMPLE, _ITERATIONS = 8, 4  # the basis' subspace iteration: extra vectors, steps
_CHUNKS_PER_CALL = 4  # query chunks per compiled search call (few compiled shapes)
_GROUP = 32  # pixels per group of the exhaustive two-level arg-max


class _Plan(NamedTuple):
  """Static configuration of one compiled search (hashable)."""

  rank: int
  groups: int
  tile: int  # the candidates are tile x tile squares
  pixels: int
  rows: int  # map rows per coarse step (a multiple of tile)
  chunk: int
  precision: str
  eps: float  # rounding margin relative to |q| max|b|: 8 (C + rank) u + 4 input rounding


def _dot(x, y, precision):
  return jnp.dot(x, y, precision=_PRECISIONS[precision], preferred_element_type=jnp.float32)


def _top_k(x, k: int):
  """`lax.top_k` kept a TopK call: XLA:CPU turns a top-k whose outputs are sliced into a
  sort of the whole rows (~50x slower here); the barrier hides the slices from it."""
  return jax.lax.optimization_barrier(jax.lax.top_k(x, k))


# ----------------------------------------------------------------------------- certified search


@functools.partial(jax.jit, static_argnames=("rank", "dtype"))
def _basis_jit(desc_a, desc_b, rank, dtype):
  """`(C, rank)` basis of both maps' main directions, its orthogonality error, a NaN flag.

  Subspace iteration on the Gram matrix (small QRs: XLA:CPU's full eigen-solver, and
  LAPACK's beside a busy XLA, take up to a second). Any orthonormal basis keeps the bounds
  valid (a better one only tightens them); the orthogonality error widens the margin.
  """
  c = desc_a.shape[-1]
  gram = 0.0
  for d in (desc_a, desc_b):
    x = d.reshape(-1, c)[:: max(1, d.size // c // _BASIS_SAMPLES)].astype(dtype)
    gram = gram + _dot(x.T.astype(jnp.float32), x.astype(jnp.float32), "highest")
  v = jnp.linalg.qr(gram[:, jnp.argsort(-jnp.diag(gram))[: min(c, rank + _OVERSAMPLE)]])[0]
  for _ in range(_ITERATIONS):
    v = jnp.linalg.qr(_dot(gram, v, "highest"))[0]
  _, u = jnp.linalg.eigh(_dot(v.T, _dot(gram, v, "highest"), "highest"))
  basis = _dot(v, u[:, ::-1][:, :rank], "highest")
  orth = jnp.max(jnp.abs(_dot(basis.T, basis, "highest") - jnp.eye(rank)))
  return basis, orth, ~jnp.all(jnp.isfinite(gram))


@functools.partial(jax.jit, static_argnames=("precision", "dtype"))
def _augment_jit(desc, basis, precision, dtype):
  """`(H, W, C) -> (H W, rank + 1)` coarse map (coordinates, residual norm), a NaN flag."""
  x = desc.reshape(-1, desc.shape[-1]).astype(dtype).astype(jnp.float32)
  xv = _dot(x, basis, precision)
  res = jnp.linalg.norm(x - _dot(xv, basis.T, "highest"), axis=-1, keepdims=True)
  aug = jnp.concatenate([xv, res], axis=-1)
  return aug, jnp.isnan(jnp.sum(aug))


def _grid_index(y, x, rows: int, t: int, wp: int):
  """Position of pixel (y, x) in the coarse grid: steps of `rows` map rows, each ordered
  (offset in the square, square), so that a square's maximum is a maximum of t^2 contiguous
  vectors (XLA:CPU reduces along the minor axis several times slower)."""
  inner = (y % t * t + x % t) * (rows // t * (wp // t)) + y % rows // t * (wp // t) + x // t
  return y // rows * (rows * wp) + inner


def _search(q, q_aug, grid, full, h: int, w: int, plan: _Plan, tol):
  """Certified arg-max over the `h x w` pixels of `full (H W, C)` for queries `q (Q, C)`.

  `grid (Hp Wp, rank + 1)`: `full`'s coarse map in `_grid_index` order, zero-padded (a zero
  row's bound, 0, only loosens its square's). `tol (Q,)`: the rounding margin. Returns the
  answer `(Q,)` int32, its exact response `(Q,)` float32 and whether it is certified.
  """
  t, k, m, nq = plan.tile, plan.groups, plan.pixels, q.shape[0]
  wp = -(-w // t) * t
  tx, ty, step = wp // t, grid.shape[0] // wp // t, plan.rows * wp

  def body(_, i):
    u = _dot(q_aug, jax.lax.dynamic_slice_in_dim(grid, i * step, step).T, plan.precision)
    return None, jnp.max(u.reshape(nq, t * t, step // (t * t)), axis=1)

  gmax = jax.lax.scan(body, None, jnp.arange(ty * t // plan.rows, dtype=jnp.int32))[1]
  gmax = jnp.moveaxis(gmax, 0, 1).reshape(nq, ty, tx)
  real = (jnp.arange(ty)[:, None] * t < h) & (jnp.arange(tx) * t < w)  # squares with a pixel
  gmax = jnp.where(real, gmax, -jnp.inf).reshape(nq, ty * tx)
  k = min(k, ty * tx)
  gv, gi = _top_k(gmax, min(k + 1, ty * tx))
  thr = gv[:, k] if k < ty * tx else jnp.full(nq, -jnp.inf)
  d = jnp.arange(t * t, dtype=jnp.int32)
  y = (gi[:, :k, None] // tx * t + d // t).reshape(nq, k * t * t)
  x = (gi[:, :k, None] % tx * t + d % t).reshape(nq, k * t * t)
  pos = _grid_index(y, x, plan.rows, t, wp)
  up = jnp.einsum("qd,qkd->qk", q_aug, grid[pos], precision=_PRECISIONS[plan.precision])
  up = jnp.where((y < h) & (x < w), up, -jnp.inf)
  m = min(m, k * t * t)
  pv, pi = _top_k(up, min(m + 1, k * t * t))
  if m < k * t * t:
    thr = jnp.maximum(thr, pv[:, m])
  px = jnp.take_along_axis(jnp.minimum(y, h - 1) * w + jnp.minimum(x, w - 1), pi[:, :m], axis=1)
  prec = _PRECISIONS[plan.precision]
  s = jnp.einsum(
    "qc,qmc->qm", q, full[px].astype(q.dtype), precision=prec, preferred_element_type=jnp.float32
  )
  s = jnp.where(pv[:, :m] > -jnp.inf, s, -jnp.inf)
  best = jnp.max(s, axis=-1)
  idx = jnp.min(jnp.where(s == best[:, None], px, h * w), axis=-1).astype(jnp.int32)
  return idx, best, best > thr + tol


@functools.partial(jax.jit, static_argnames=("plan", "dtype"))
def _search_jit(src, src_aug, dst, dst_aug, idx, orth, plan, dtype):
  """Certified search of the pixels `idx (Np,)` of `src (H, W, C)` over all of `dst`:
  `(Np,)` answer, exact response, certified. `*_aug`: the coarse maps; `orth`: the basis'
  orthogonality error."""
  h, w, c = dst.shape
  t, rows = plan.tile, plan.rows
  hp, wp = -(-h // rows) * rows, -(-w // t) * t
  grid = jnp.pad(dst_aug.reshape(h, w, -1), ((0, hp - h), (0, wp - w), (0, 0)))
  grid = grid.reshape(hp // rows, rows // t, t, wp // t, t, -1).transpose(0, 2, 4, 1, 3, 5)
  grid = grid.reshape(hp * wp, -1)
  # the margin is proportional to |q| max|b| (a coarse row has its descriptor's norm)
  tol = (plan.eps + 4 * orth) * jnp.max(jnp.linalg.norm(dst_aug, axis=-1))
  a, b = src.reshape(-1, c), dst.reshape(-1, c)  # cast after gathering: no copy of the maps

  def one_chunk(ids):
    qa, q = jnp.take(src_aug, ids, axis=0), jnp.take(a, ids, axis=0).astype(dtype)
    return _search(q, qa, grid, b, h, w, plan, tol * jnp.linalg.norm(qa, axis=-1))

  t, score, ok = jax.lax.map(one_chunk, idx.reshape(-1, plan.chunk))
  return t.reshape(-1), score.reshape(-1), ok.reshape(-1)


# ----------------------------------------------------------------------------- exhaustive search


def _pad_last(x, size: int):
  """Pad rows to `size` with copies of the last row (they can only tie with it, and come later)."""
  if size <= x.shape[0]:
    return x
  return jnp.concatenate([x, jnp.broadcast_to(x[-1:], (size - x.shape[0], x.shape[1]))], axis=0)


def _argmax_rows(q, b, block: int, precision: str):
  """First arg-max and maximum `(Q,)` of `q b^T` over the rows of `b (HWp, C)` (whole blocks):
  per block, the arg-max of the maxima of groups of `_GROUP`, then inside the winning group
  (cheaper than XLA:CPU's arg-max reduction); blocks merged with a strict `>`."""

  def body(acc, off):
    s = _dot(q, jax.lax.dynamic_slice_in_dim(b, off, block, axis=0).T, precision)
    grp = s.reshape(s.shape[0], block // _GROUP, _GROUP)
    gmax = jnp.max(grp, axis=-1)
    g = jnp.argmax(gmax, axis=-1)
    j = jnp.argmax(jnp.take_along_axis(grp, g[:, None, None], axis=1)[:, 0], axis=-1)
    i1, m1 = (off + g * _GROUP + j).astype(jnp.int32), jnp.max(gmax, axis=-1)
    take = m1 > acc[1]
    return (jnp.where(take, i1, acc[0]), jnp.where(take, m1, acc[1])), None

  init = (jnp.zeros(q.shape[0], jnp.int32), jnp.full(q.shape[0], -jnp.inf, jnp.float32))
  return jax.lax.scan(body, init, jnp.arange(b.shape[0] // block, dtype=jnp.int32) * block)[0]


@functools.partial(jax.jit, static_argnames=("chunk", "block", "precision", "dtype"))
def _exhaustive_jit(src, dst, idx, chunk, block, precision, dtype):
  """`dense_match`'s search of the pixels `idx (Np,)` of `src` over all of `dst`: `(Np,)`."""
  c = src.shape[-1]
  a = src.reshape(-1, c).astype(dtype)
  b = dst.reshape(-1, c).astype(dtype)
  b = _pad_last(b, -(-b.shape[0] // block) * block)
  out = jax.lax.map(lambda i: _argmax_rows(jnp.take(a, i, axis=0), b, block, precision), idx)
  return out[0].reshape(-1), out[1].reshape(-1)


def _exhaustive(src, dst, idx: np.ndarray, cfg: dict):
  """Host side of `_exhaustive_jit`: queries padded to a power of two (few compiled shapes)."""
  hw = int(np.prod(dst.shape[:2]))
  chunk = cfg["chunk_size"] or matching.auto_chunk_size(
    matching.pixel_block_size(hw, cfg["pixel_block"]), cfg["max_chunk_bytes"]
  )
  n = max(16, 1 << (len(idx) - 1).bit_length())
  chunk = min(chunk, n)
  n = -(-n // chunk) * chunk
  block = matching.pixel_block_size(hw, cfg["pixel_block"], chunk)
  ids = jnp.asarray(np.pad(idx, (0, n - len(idx))).reshape(-1, chunk))
  t, s = _exhaustive_jit(src, dst, ids, chunk, block, cfg["precision"], cfg["dtype"])
  return np.asarray(t)[: len(idx)], np.asarray(s)[: len(idx)]


# ----------------------------------------------------------------------------- API


def _prepare(desc_a, desc_b, points_a, batched: bool, fn: str):
  """Checked shapes -> `(..., N)` int32 pixel indices of the rounded queries, H, W."""
  nd, shape = (4, "(P, H, W, C)") if batched else (3, "(H, W, C)")
  for name, d in (("desc_a", desc_a), ("desc_b", desc_b)):
    if getattr(d, "ndim", None) != nd:
      raise DDLError(f"{fn}: {name} must be {shape}, got shape {getattr(d, 'shape', None)}")
  if desc_a.shape != desc_b.shape:
    raise DDLError(f"{fn}: desc_a {desc_a.shape} and desc_b {desc_b.shape} differ in shape")
  pts = np.asarray(points_a)
  want = "(P, N, 2)" if batched else "(N, 2)"
  if pts.ndim != nd - 1 or pts.shape[-1] != 2 or (batched and pts.shape[0] != desc_a.shape[0]):
    raise DDLError(f"{fn}: points_a must be {want} (x, y) for maps {desc_a.shape}, got {pts.shape}")
  h, w = desc_a.shape[-3:-1]
  check_points(pts, h, w, "points_a")
  p = np.rint(pts).astype(np.int64)
  return (p[..., 0] + p[..., 1] * w).astype(np.int32), h, w


def _make_plan(h: int, w: int, c: int, cfg: dict) -> _Plan:
  """Checked options -> the static plan of the certified search."""
  for name in ("rank", "groups", "tile", "pixels"):
    if int(cfg[name]) != cfg[name] or cfg[name] < 1:
      raise DDLError(f"fast_dense_match: {name} must be an integer >= 1, got {cfg[name]!r}")
  if cfg["chunk_size"] is not None and int(cfg["chunk_size"]) < 1:
    raise DDLError(f"fast_dense_match: chunk_size must be >= 1, got {cfg['chunk_size']}")
  rank, t, m = min(int(cfg["rank"]), c), int(cfg["tile"]), int(cfg["pixels"])
  wp = -(-w // t) * t
  rows = min(max(1, round((cfg["pixel_block"] or 2048) / wp / t)) * t, -(-h // t) * t)
  squares = -(-h // rows) * rows // t * (wp // t)
  k = min(int(cfg["groups"]), squares)
  # per query: a coarse step, the square maxima, the candidates (coarse, then full)
  per_query = 8 * (rows * wp + squares + k * t * t * (rank + 4) + m * (c + 2))
  chunk = cfg["chunk_size"] or 1 << int(np.log2(max(16, cfg["max_chunk_bytes"] // per_query)))
  eps = 8.0 * (c + rank + 2) * 2.0**-24 + 4.0 * _INPUT_ROUNDING[cfg["precision"]]
  return _Plan(rank, k, t, m, rows, int(min(chunk, 1024)), cfg["precision"], eps)


def _certified(src, src_aug, dst, dst_aug, idx: np.ndarray, orth, plan: _Plan, cfg: dict):
  """`(Np,)` answers for the pixels `idx` of `src` in `dst`, responses, certified flags;
  the uncertified ones searched exhaustively when `cfg["fallback"]`. Calls of at most
  `_CHUNKS_PER_CALL` chunks (the last one padded to whole chunks or a small bucket)."""
  outs = []
  for s in range(0, len(idx), _CHUNKS_PER_CALL * plan.chunk):
    part = idx[s : s + _CHUNKS_PER_CALL * plan.chunk]
    n, chunk = matching.query_bucket(len(part), plan.chunk)
    ids = jnp.asarray(np.pad(part, (0, n - len(part))))
    out = _search_jit(
      src, src_aug, dst, dst_aug, ids, orth, plan._replace(chunk=chunk), cfg["dtype"]
    )
    outs.append([np.asarray(v)[: len(part)] for v in out])
  t, score, ok = (np.concatenate(v) for v in zip(*outs))
  bad = np.flatnonzero(~ok)
  if cfg["fallback"] and bad.size:
    t[bad], score[bad] = _exhaustive(src, dst, idx[bad], cfg)
  return t, score, ok


def _finish(idx, t, r, score, w: int, cycle_threshold) -> dict:
  """`dense_match`'s outputs (numpy) from query, target and back-match pixel indices."""
  xa = np.stack([idx % w, idx // w], -1).astype(np.float32)
  xr = np.stack([r % w, r // w], -1).astype(np.float32)
  err = np.sqrt(np.sum(np.square(xr - xa), -1))
  return {
    "points_b": np.stack([t % w, t // w], -1).astype(np.int32),
    "valid": err < np.float32(cycle_threshold),
    "cycle_error": err.astype(np.float32),
    "score": np.asarray(score, np.float32),
    "points_a_back": xr.astype(np.int32),
  }


def _match_pair(desc_a, desc_b, idx: np.ndarray, w: int, cfg: dict) -> dict:
  """One pair, checked inputs: `(N,)` query pixel indices -> `dense_match`'s dict."""
  plan = _make_plan(desc_a.shape[0], w, desc_a.shape[-1], cfg)
  cycle_threshold = cfg["cycle_threshold"]
  if idx.size == 0:
    out = _finish(idx, idx, idx, idx.astype(np.float32), w, cycle_threshold)
    return {**out, "certified": idx.astype(bool)} if cfg["return_certified"] else out
  basis, orth, nan = _basis_jit(desc_a, desc_b, plan.rank, cfg["dtype"])
  (aug_a, nan_a), (aug_b, nan_b) = (
    _augment_jit(d, basis, plan.precision, cfg["dtype"]) for d in (desc_a, desc_b)
  )
  if bool(nan) or bool(nan_a) or bool(nan_b):
    raise DDLError("fast_dense_match: desc_a or desc_b contains NaN (check the model/variables)")
  # each distinct query, and each distinct target for the cycle check, is searched once
  uq, inv_q = np.unique(idx, return_inverse=True)
  t, score, ok_f = _certified(desc_a, aug_a, desc_b, aug_b, uq, orth, plan, cfg)
  ut, inv_t = np.unique(t, return_inverse=True)
  r, _, ok_b = _certified(desc_b, aug_b, desc_a, aug_a, ut, orth, plan, cfg)
  out = _finish(idx, t[inv_q], r[inv_t][inv_q], score[inv_q], w, cycle_threshold)
  if cfg["return_certified"]:
    out["certified"] = (ok_f & ok_b[inv_t])[inv_q]
  return out


def fast_dense_match(
  desc_a,
  desc_b,
  points_a,
  cycle_threshold: float = 3.0,
  chunk_size: int | None = None,
  max_chunk_bytes: int = matching.DEFAULT_MAX_CHUNK_BYTES,
  compute_dtype="float32",
  pixel_block: int | None = None,
  rank: int = 24,
  groups: int = 16,
  tile: int = 4,
  pixels: int = 64,
  precision: str = "auto",
  fallback: bool = True,
  return_certified: bool = False,
):
  """`dense_match` by a certified coarse-to-fine search (module docs): the same results.

  Args (the first eight as `dense_match`'s):
    desc_a, desc_b: `(H, W, C)` descriptor maps (unit norm, as from `describe`; any float
      dtype, cast to `compute_dtype` inside).
    points_a: `(N, 2)` query (x, y) pixel coordinates in A (rounded to the nearest pixel).
    cycle_threshold: keep a query when the back-match lands strictly closer than this (px).
    chunk_size: queries per chunk (default: a power of two, at most 1024, whose working
      memory fits `max_chunk_bytes`: a coarse step's bounds, the square maxima, the
      gathered candidates).
    compute_dtype: `"float32"` or `"bfloat16"` maps for the products (float32 accumulation).
    pixel_block: about this many pixels per coarse step (whole rows of squares; default
      2048); the exhaustive fallback's tile (as `dense_match`'s).
    rank: dimensions of the coarse descriptors (at most C): more, tighter bounds and a
      slower coarse pass.
    groups: coarse candidates per query, squares of `tile x tile` pixels.
    tile: side of the squares (px).
    pixels: candidates scored with all C channels (the best bounds in the squares).
    precision: matrix-product precision as `dense_match`'s: `"auto"` (default: float32
      on the CPU, `"default"` on GPU/TPU), `"highest"`, `"high"` or `"default"` (the
      certificate's margin grows with their rounding).
    fallback: search uncertified queries exhaustively (default); False keeps their best
      scored candidate (faster, not guaranteed).
    return_certified: add `certified (N,)` bool: both of the query's searches certified
      (else its answer came from the fallback, or is the unguaranteed candidate).

  Returns:
    dict of numpy arrays as `dense_match`'s: `points_b (N, 2)` int32 (x, y) target in B,
    `valid (N,)` bool, `cycle_error (N,)` float32 px, `score (N,)` float32 response at the
    target, `points_a_back (N, 2)` int32 back-match in A. N = 0 gives empty arrays.

  Memory: the maps, their `(H W, rank + 1)` coarse versions and O(chunk x (pixel_block +
  H W / tile^2 + groups tile^2 rank + pixels C)) (at most `max_chunk_bytes`).
  """
  cfg = {k: v for k, v in locals().items() if k not in ("desc_a", "desc_b", "points_a")}
  idx, _, w = _prepare(desc_a, desc_b, points_a, False, "fast_dense_match")
  return _match_pair(desc_a, desc_b, idx, w, _config(cfg))


def fast_dense_match_batched(desc_a, desc_b, points_a, cycle_threshold: float = 3.0, **options):
  """`fast_dense_match` of P pairs, as `dense_match_batched`: `(P, H, W, C), (P, H, W, C),
  (P, N, 2) -> dict of (P, N, ...)`; `options`: `fast_dense_match`'s (`chunk_size`, ...,
  `rank`, ...). The pairs are matched one after the other (the same results)."""
  cfg = _config(dict(options, cycle_threshold=cycle_threshold))
  idx, _, w = _prepare(desc_a, desc_b, points_a, True, "fast_dense_match_batched")
  outs = [_match_pair(desc_a[p], desc_b[p], i, w, cfg) for p, i in enumerate(idx)]
  return {k: np.stack([o[k] for o in outs]) for k in outs[0]}


def _config(options: dict) -> dict:
  """The options with `fast_dense_match`'s defaults (unknown names are an error)."""
  params = inspect.signature(fast_dense_match).parameters.values()
  cfg = {p.name: p.default for p in params if p.default is not inspect.Parameter.empty}
  unknown = sorted(set(options) - set(cfg))
  if unknown:
    raise DDLError(f"fast_dense_match: unknown options {unknown} (known: {list(cfg)})")
  cfg.update(options)
  if str(cfg["precision"]).lower() not in ops.PRECISIONS:
    raise DDLError(f"fast_dense_match: precision must be one of {ops.PRECISIONS}")
  cfg["precision"] = ops.precision_name(cfg["precision"])
  return dict(cfg, dtype=jnp.dtype(cfg.pop("compute_dtype")))


__all__ = ["fast_dense_match", "fast_dense_match_batched"]
