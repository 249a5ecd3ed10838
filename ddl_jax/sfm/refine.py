"""Featuremetric keypoint adjustment (the "KA" of pixel-perfect-sfm, Lindenberger, Sarlin et
al., ICCV 2021) of matched keypoints, in JAX.

Dense matches are integer arg-max targets. Before mapping, every observation of a track moves
(at most `max_shift` px) so that the dense descriptors at the observations agree:

    minimise  sum over matched edges (a, b) of  w_ab rho(|F_a(p_a) - F_b(p_b)|^2)

F_n(p) is the feature of observation n at p: the descriptor map of its image interpolated
(bilinear or bicubic) at the `patch` x `patch` points p + spacing (i, j) and each re-normalised
(scaled by 1 / patch so |F| = 1); rho is a robust loss, w_ab the match score. The maps may be
projected first onto their `channels` principal directions (fitted on the first maps). Tracks
are the connected components of the match graph; each track's node of highest summed score
(its "root") stays fixed. strategy="reference" pulls every observation towards its root alone.

The optimiser is a jitted Levenberg-Marquardt with a damping and a step acceptance per track.
The normal equations (a 2x2 block per node and per edge, assembled by segment sums) are solved
by block-Jacobi preconditioned conjugate gradients, one system per track; each step is
projected into the disc of radius `max_shift` around the start and into the image. Tracks are
packed into chunks of `chunk_nodes` nodes and `chunk_edges` edges (one compiled program, peak
working memory O(chunk_edges x patch^2 x channels) besides the maps).

Conventions: (x, y) pixel coordinates, integers at pixel centres (the library's convention).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np

from ddl_jax.errors import ConfigError

_CHOICES = dict(
  strategy=("edges", "reference"),
  loss=("cauchy", "huber", "l2"),
  interpolation=("bilinear", "bicubic"),
  dtype=("float32", "bfloat16", "float16"),
)
_PCA_MAPS = 4  # the principal directions are fitted on the first maps


@dataclass(frozen=True)
class RefineConf:
  """Options of `refine_keypoints` (module docs).

  strategy: "edges" or "reference"; max_shift: px an observation may move from its input
  position (Euclidean); loss, loss_scale: robust loss of the squared feature distance s
  ("cauchy": a^2 log(1 + s / a^2), "huber", "l2"; a = loss_scale); weight_by_score: the match
  scores weight the edges; patch, spacing: patch x patch samples `spacing` px apart per
  feature (1: the descriptor alone); channels: principal directions kept (None: all);
  interpolation: "bilinear" or "bicubic" (Catmull-Rom); iterations: LM iterations;
  cg_iterations: conjugate-gradient iterations per step; damping: initial LM damping
  (relative to the diagonal); dtype: the maps' dtype on the device (float32; bfloat16 or
  float16 halve their memory, the arithmetic stays float32); chunk_nodes, chunk_edges.
  """

  strategy: str = "edges"
  max_shift: float = 2.0
  loss: str = "cauchy"
  loss_scale: float = 0.25
  weight_by_score: bool = True
  patch: int = 3
  spacing: float = 3.0
  channels: int | None = 16
  interpolation: str = "bilinear"
  iterations: int = 10
  cg_iterations: int = 10
  damping: float = 1e-3
  dtype: str = "float32"
  chunk_nodes: int = 2048
  chunk_edges: int = 4096

  def __post_init__(self):
    def bad(name, what):
      raise ConfigError(f"refine.{name} must be {what}, got {getattr(self, name)!r}")

    for name, choices in _CHOICES.items():
      if getattr(self, name) not in choices:
        bad(name, f"one of {choices}")

    def number(v):
      return isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v)

    def integer(v, lowest):
      return isinstance(v, int) and not isinstance(v, bool) and v >= lowest

    for name in ("max_shift", "loss_scale", "spacing"):
      if not (number(getattr(self, name)) and getattr(self, name) > 0):
        bad(name, "a number > 0")
    if not (number(self.damping) and self.damping >= 0):
      bad("damping", "a number >= 0")
    for name, lowest in (("patch", 1), ("iterations", 0), ("cg_iterations", 1)):
      if not integer(getattr(self, name), lowest):
        bad(name, f"an integer >= {lowest}")
    for name in ("chunk_nodes", "chunk_edges"):
      if not integer(getattr(self, name), 2):
        bad(name, "an integer >= 2")
    if not (self.channels is None or integer(self.channels, 1)):
      bad("channels", "None or an integer >= 1")
    if not isinstance(self.weight_by_score, bool):
      bad("weight_by_score", "True or False")

  def replace(self, **changes) -> RefineConf:
    return dataclasses.replace(self, **changes)


class RefineResult(NamedTuple):
  """keypoints: per image (K_n, 2) float32, refined; stats: counts, costs, shifts, seconds."""

  keypoints: list
  stats: dict


# ----------------------------------------------------------------------------- inputs


def _check_inputs(keypoints, matches, scores):
  """-> ([kps (K_n, 2) float64], matches (M, 4) int64, scores (M,) float64)."""
  if isinstance(keypoints, np.ndarray) or not isinstance(keypoints, Sequence):
    raise ValueError("keypoints must be a list of arrays (K_n, 2), one per image")
  kps = []
  for k, kp in enumerate(keypoints):
    a = np.asarray(kp, np.float64)
    if a.ndim != 2 or a.shape[1] != 2:
      raise ValueError(f"keypoints[{k}] must be (K, 2) (x, y), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
      raise ValueError(f"keypoints[{k}] contains NaN or Inf")
    kps.append(a)
  m = np.asarray(matches)
  m = np.zeros((0, 4), np.int64) if m.size == 0 else m
  if m.ndim != 2 or m.shape[1] != 4 or not np.issubdtype(m.dtype, np.integer):
    raise ValueError(
      f"matches must be (M, 4) integer rows (image_i, kp_i, image_j, kp_j), got shape "
      f"{m.shape} dtype {m.dtype}"
    )
  m = m.astype(np.int64)
  n, sizes = len(kps), np.array([len(a) for a in kps], np.int64)
  for c in (0, 2):
    if ((m[:, c] < 0) | (m[:, c] >= n)).any():
      raise ValueError(f"matches: an image index is outside [0, {n}) (the keypoints' images)")
    if ((m[:, c + 1] < 0) | (m[:, c + 1] >= sizes[m[:, c]])).any():
      raise ValueError("matches: a keypoint index is outside its image's keypoints")
  if (m[:, 0] == m[:, 2]).any():
    raise ValueError("matches: a row joins an image to itself (image_i == image_j)")
  s = np.ones(len(m)) if scores is None else np.asarray(scores, np.float64).reshape(-1)
  if s.shape != (len(m),) or not np.all(np.isfinite(s)) or (s < 0).any():
    raise ValueError(f"scores must be ({len(m)},) finite and >= 0, got shape {s.shape}")
  return kps, m, s


def _getter(features, n: int):
  """i -> map i of features: (N, H, W, C), N maps (H, W, C) or a function i -> (H, W, C)."""
  if callable(features):
    return features
  elif getattr(features, "ndim", None) == 4 or isinstance(features, (list, tuple)):
    if len(features) != n:
      raise ValueError(f"features has {len(features)} maps for {n} keypoint arrays (images)")
    return features.__getitem__
  raise ValueError(
    "features must be (N, H, W, C) maps, a list of (H, W, C) or a function i -> (H, W, C), "
    f"got {type(features).__name__} of shape {getattr(features, 'shape', None)}"
  )


def _maps(get, n: int, conf: RefineConf):
  """(N, H, W, k) device maps in conf.dtype from get(i) (each map fetched once, in order):
  k = conf.channels principal directions of the first maps, or all C channels."""
  import jax.numpy as jnp

  raw, maps, shape, basis = [], [], None, None
  for i in range(n):
    f = get(i)
    if shape is None:
      shape = tuple(getattr(f, "shape", ()))
      if len(shape) != 3 or min(shape) < 1:
        raise ValueError(f"features[{i}] must be an (H, W, C) map, got shape {shape}")
      reduce = conf.channels is not None and conf.channels < shape[2]
    if tuple(getattr(f, "shape", ())) != shape:
      raise ValueError(f"features[{i}] has shape {getattr(f, 'shape', None)}, features[0] {shape}")
    raw.append(jnp.asarray(f, jnp.float32))
    if reduce and basis is None:
      if len(raw) < min(n, _PCA_MAPS):
        continue
      x = np.concatenate([np.asarray(m).reshape(-1, shape[2])[::3] for m in raw], 0)
      _, vec = np.linalg.eigh(x.T.astype(np.float64) @ x)  # uncentred: the cost compares dots
      basis = jnp.asarray(vec[:, ::-1][:, : conf.channels], jnp.float32)
    maps += [(m @ basis if reduce else m).astype(conf.dtype) for m in raw]
    raw = []
  return jnp.stack(maps)


# ----------------------------------------------------------------------------- graph


def _graph(a: np.ndarray, b: np.ndarray, weight: np.ndarray, conf: RefineConf):
  """Tracks, roots, edges and chunks of the match graph over global node ids a, b (E,).

  Returns nodes (P,) the used ids, root (P,) bool, edges ea, eb into nodes with weights,
  node_chunk (P,) and local_track (P,) (track ids within their chunk). A component with more
  than chunk_nodes / 2 nodes is cut into pieces of that size (edges between them dropped);
  a track keeps its chunk_edges best edges.
  """
  from scipy.sparse import coo_matrix
  from scipy.sparse.csgraph import connected_components

  nodes, inv = np.unique(np.concatenate([a, b]), return_inverse=True)
  ea, eb, p = inv[: len(a)], inv[len(a) :], len(nodes)
  _, track = connected_components(coo_matrix((np.ones(len(ea)), (ea, eb)), (p, p)), False)
  piece = conf.chunk_nodes // 2
  if np.bincount(track).max() > piece:
    order = np.argsort(track, kind="stable")
    rank = np.empty(p, np.int64)
    rank[order] = np.arange(p) - np.searchsorted(track[order], track[order])
    _, track = np.unique(track * (p // piece + 1) + rank // piece, return_inverse=True)
  score = np.bincount(ea, weight, p) + np.bincount(eb, weight, p)
  order = np.lexsort((-score, track))  # by track, the best score first
  root = np.zeros(p, bool)
  root[order[np.r_[True, track[order][1:] != track[order][:-1]]]] = True
  if conf.strategy == "reference":  # every other node against its track's root
    degree = np.bincount(ea, minlength=p) + np.bincount(eb, minlength=p)
    root_of = np.zeros(track.max() + 1, np.int64)
    root_of[track[root]] = np.flatnonzero(root)
    ea = np.flatnonzero(~root)
    eb = root_of[track[ea]]
    weight = score[ea] / degree[ea] if conf.weight_by_score else np.ones(len(ea))
  keep = track[ea] == track[eb]
  ea, eb, weight = ea[keep], eb[keep], np.asarray(weight, np.float64)[keep]
  o = np.lexsort((-weight, track[ea]))
  ea, eb, weight = ea[o], eb[o], weight[o]
  te = track[ea]
  keep = np.arange(len(te)) - np.searchsorted(te, te) < conf.chunk_edges
  ea, eb, weight = ea[keep], eb[keep], weight[keep]
  # whole tracks, in order, into chunks (next fit)
  n_tracks = track.max() + 1
  chunk_of = np.zeros(n_tracks, np.int64)
  cur = used_n = used_e = 0
  t_edges = np.bincount(track[ea], minlength=n_tracks).tolist()
  for t, (nn, ne) in enumerate(zip(np.bincount(track).tolist(), t_edges)):
    if used_n + nn > conf.chunk_nodes or used_e + ne > conf.chunk_edges:
      cur, used_n, used_e = cur + 1, 0, 0
    chunk_of[t] = cur
    used_n, used_e = used_n + nn, used_e + ne
  node_chunk = chunk_of[track]
  local_track = track - np.searchsorted(chunk_of, np.arange(cur + 1))[node_chunk]
  return nodes, root, ea, eb, weight, node_chunk, local_track


# ----------------------------------------------------------------------------- solver


def _taps(t, interpolation: str):
  """Offsets (T,) and weights w, dw/dt (P, T) of the interpolation at fractions t (P,)."""
  import jax.numpy as jnp

  t = t[:, None]
  if interpolation == "bilinear":
    return (0, 1), jnp.concatenate([1 - t, t], 1), jnp.concatenate([-t * 0 - 1, t * 0 + 1], 1)
  t2, t3 = t * t, t * t * t  # Catmull-Rom (cubic convolution, a = -0.5)
  w = jnp.concatenate([-t3 + 2 * t2 - t, 3 * t3 - 5 * t2 + 2, -3 * t3 + 4 * t2 + t, t3 - t2], 1)
  dw = jnp.concatenate(
    [-3 * t2 + 4 * t - 1, 9 * t2 - 10 * t, -9 * t2 + 8 * t + 1, 3 * t2 - 2 * t], 1
  )
  return (-1, 0, 1, 2), 0.5 * w, 0.5 * dw


def _features(maps, img, xy, conf: RefineConf):
  """Features F (P, D) of nodes img (P,) at xy (P, 2) and dF/dxy (P, D, 2), D = patch^2 k."""
  import jax.numpy as jnp

  n, h, w, c = maps.shape
  k = conf.patch
  o = (np.arange(k) - (k - 1) / 2) * conf.spacing
  offs = np.stack(np.meshgrid(o, o, indexing="xy"), -1).reshape(-1, 2).astype(np.float32)
  pts = (xy[:, None, :] + offs[None]).reshape(-1, 2)
  x0, y0 = jnp.floor(pts[:, 0]), jnp.floor(pts[:, 1])
  taps, wx, dwx = _taps(pts[:, 0] - x0, conf.interpolation)
  _, wy, dwy = _taps(pts[:, 1] - y0, conf.interpolation)
  t = jnp.asarray(taps, jnp.int32)
  xs = jnp.clip(x0.astype(jnp.int32)[:, None] + t, 0, w - 1)
  ys = jnp.clip(y0.astype(jnp.int32)[:, None] + t, 0, h - 1)
  im = jnp.repeat(img, k * k)
  idx = (im[:, None, None] * h + ys[:, :, None]) * w + xs[:, None, :]  # (S, T, T)
  v = jnp.take(maps.reshape(-1, c), idx.reshape(len(pts), -1), axis=0).astype(jnp.float32)
  v = v.reshape(len(pts), len(taps), len(taps), c)
  f = jnp.einsum("si,sj,sijc->sc", wy, wx, v)
  g = jnp.stack(
    [jnp.einsum("si,sj,sijc->sc", wy, dwx, v), jnp.einsum("si,sj,sijc->sc", dwy, wx, v)], -1
  )
  norm = jnp.maximum(jnp.linalg.norm(f, axis=-1), 1e-12) * k  # unit samples, |F| = 1
  f = f / norm[:, None]
  fg = jnp.einsum("sc,sck->sk", f, g) * (k * k) / norm[:, None]
  g = g / norm[:, None, None] - f[:, :, None] * fg[:, None, :]
  return f.reshape(len(img), -1), g.reshape(len(img), -1, 2)


def _robust(s, conf: RefineConf):
  """rho(s) of squared distances s and rho'(s) (the IRLS weight)."""
  import jax.numpy as jnp

  a = conf.loss_scale
  if conf.loss == "cauchy":
    return a * a * jnp.log1p(s / (a * a)), 1.0 / (1.0 + s / (a * a))
  if conf.loss == "huber":
    r = jnp.sqrt(jnp.maximum(s, a * a))
    return jnp.where(s > a * a, 2 * a * r - a * a, s), jnp.where(s > a * a, a / r, 1.0)
  return s, jnp.ones_like(s)


def _solve2(m, v):
  """m (P, 2, 2) x = v (P, 2), closed form."""
  import jax.numpy as jnp

  det = m[:, 0, 0] * m[:, 1, 1] - m[:, 0, 1] * m[:, 1, 0]
  det = jnp.where(jnp.abs(det) > 1e-30, det, 1e-30)
  x = jnp.stack(
    [m[:, 1, 1] * v[:, 0] - m[:, 0, 1] * v[:, 1], m[:, 0, 0] * v[:, 1] - m[:, 1, 0] * v[:, 0]], -1
  )
  return x / det[:, None]


def _lm_chunk(maps, img, xy0, free, track, ea, eb, ew, *, conf: RefineConf):
  """LM over one chunk: maps (N, H, W, k); nodes img (P,) int32, xy0 (P, 2), free (P,) bool,
  track (P,) int32 < P; edges ea, eb (E,) int32, ew (E,) (0: padding).
  Returns xy (P, 2) and the cost per track (P,) before and after."""
  import jax
  import jax.numpy as jnp

  p = img.shape[0]
  seg = functools.partial(jax.ops.segment_sum, num_segments=p)
  lim = jnp.asarray([maps.shape[2] - 1, maps.shape[1] - 1], jnp.float32)
  te, couple = track[ea], (free[ea] & free[eb]).astype(jnp.float32)
  fr = free[:, None].astype(jnp.float32)
  eye = jnp.eye(2, dtype=jnp.float32)

  def evaluate(xy):
    f, g = _features(maps, img, xy, conf)
    r = f[ea] - f[eb]
    return f, g, r, seg(ew * _robust(jnp.sum(r * r, -1), conf)[0], te)

  def tdot(u, v):  # inner products per track of (P, 2) fields
    return seg(jnp.sum(u * v, -1), track)[track]

  def step(state, _):
    xy, f, g, r, cost, lam = state
    wr = ew * _robust(jnp.sum(r * r, -1), conf)[1]
    wrr = wr[:, None] * r
    grad = jnp.einsum("pdk,pd->pk", g, seg(wrr, ea) - seg(wrr, eb)) * fr
    hd = (seg(wr, ea) + seg(wr, eb))[:, None, None] * jnp.einsum("pdk,pdl->pkl", g, g)
    ho = -(wr * couple)[:, None, None] * jnp.einsum("edk,edl->ekl", g[ea], g[eb])  # block (a, b)
    damp = hd + (lam[track][:, None] * (jnp.einsum("pkk->pk", hd) + 1e-9))[:, :, None] * eye
    damp = jnp.where(free[:, None, None], damp, eye)

    def matvec(v):
      out = jnp.einsum("pkl,pl->pk", damp, v) + seg(jnp.einsum("ekl,el->ek", ho, v[eb]), ea)
      return out + seg(jnp.einsum("elk,el->ek", ho, v[ea]), eb)

    def cg(_, s):  # preconditioned conjugate gradients, one system per track
      x, res, z, d, rz = s
      ad = matvec(d)
      dad = tdot(d, ad)
      alpha = jnp.where(dad > 0, rz / jnp.where(dad > 0, dad, 1.0), 0.0)[:, None]
      x, res = x + alpha * d, res - alpha * ad
      z = _solve2(damp, res)
      rz_new = tdot(res, z)
      beta = jnp.where(rz > 0, rz_new / jnp.where(rz > 0, rz, 1.0), 0.0)[:, None]
      return x, res, z, z + beta * d, rz_new

    z = _solve2(damp, -grad)
    delta = jax.lax.fori_loop(0, conf.cg_iterations, cg, (0 * grad, -grad, z, z, tdot(-grad, z)))
    moved = xy + delta[0] * fr - xy0  # into the disc around the start, and the image
    n = jnp.linalg.norm(moved, axis=-1, keepdims=True)
    xy_new = jnp.clip(
      xy0 + moved * jnp.minimum(1.0, conf.max_shift / jnp.maximum(n, 1e-12)), 0, lim
    )
    f_n, g_n, r_n, cost_n = evaluate(xy_new)
    ok = cost_n < cost  # per track
    okn, oke = ok[track], ok[te]
    xy, f = jnp.where(okn[:, None], xy_new, xy), jnp.where(okn[:, None], f_n, f)
    g, r = jnp.where(okn[:, None, None], g_n, g), jnp.where(oke[:, None], r_n, r)
    lam = jnp.clip(jnp.where(ok, lam * 0.3, lam * 10.0), 1e-9, 1e9)
    return (xy, f, g, r, jnp.where(ok, cost_n, cost), lam), None

  f, g, r, cost0 = evaluate(xy0)
  lam = jnp.full((p,), conf.damping, jnp.float32)
  state, _ = jax.lax.scan(step, (xy0, f, g, r, cost0, lam), None, length=conf.iterations)
  return state[0], cost0, state[4]


@functools.lru_cache(maxsize=8)
def _chunk_solver(conf: RefineConf):
  import jax

  return jax.jit(functools.partial(_lm_chunk, conf=conf))


# ----------------------------------------------------------------------------- API


def adjust_keypoints(
  features, keypoints: Sequence, matches, conf: RefineConf | None = None, scores=None
) -> RefineResult:
  """Featuremetric keypoint adjustment (module docs): `refine_keypoints` with statistics.

  Args:
    features: the N images' descriptor maps: `(N, H, W, C)` (numpy or jax, any float dtype),
      a list of N `(H, W, C)`, or a function `i -> (H, W, C)` (called once per image, in
      order, e.g. `DescriptorCache.get`). Unit-norm descriptors, as from `ddl_jax.describe`.
    keypoints: list of N arrays `(K_n, 2)` (x, y), integers at pixel centres.
    matches: `(M, 4)` integer rows `(image_i, kp_i, image_j, kp_j)`: the match graph.
    conf: `RefineConf` (default `RefineConf()`).
    scores: `(M,)` match scores >= 0 (edge weights with `weight_by_score`; roots) or None.

  Returns:
    `RefineResult(keypoints, stats)`: a list of N `(K_n, 2)` float32, each matched
    observation moved by at most `conf.max_shift` px and kept inside the image (others
    unchanged); stats: nodes, edges, tracks, chunks, cost_before/after, mean_shift and
    max_shift (px), seconds. The maps are needed only if there is a match.
  """
  import jax

  t0 = time.perf_counter()
  conf = RefineConf() if conf is None else conf
  if not isinstance(conf, RefineConf):
    raise ConfigError(f"conf must be a RefineConf, got {type(conf).__name__}")
  kps, m, s = _check_inputs(keypoints, matches, scores)
  get = _getter(features, len(kps))
  out = [k.astype(np.float32) for k in kps]
  stats = dict(nodes=0, edges=0, tracks=0, chunks=0, cost_before=0.0, cost_after=0.0)
  stats.update(mean_shift=0.0, max_shift=0.0)
  if not len(m):
    return RefineResult(out, {**stats, "seconds": time.perf_counter() - t0})
  sizes = [len(k) for k in kps]
  start = np.concatenate([[0], np.cumsum(sizes)])
  a, b = start[m[:, 0]] + m[:, 1], start[m[:, 2]] + m[:, 3]
  _, first = np.unique(np.minimum(a, b) * start[-1] + np.maximum(a, b), return_index=True)
  a, b, s = a[first], b[first], s[first]  # one edge per node pair (either direction)
  nodes, root, ea, eb, ew, node_chunk, local_track = _graph(
    a, b, s if conf.weight_by_score else np.ones_like(s), conf
  )
  maps = _maps(get, len(kps), conf)
  h, w = maps.shape[1:3]
  xy = np.concatenate(out)
  bad = (xy < -0.5).any(1) | (xy[:, 0] > w - 0.5) | (xy[:, 1] > h - 0.5)
  if bad.any():
    k = int(np.searchsorted(start, np.flatnonzero(bad)[0], "right")) - 1
    raise ValueError(f"keypoints[{k}] has points outside the {w}x{h} maps")
  image = np.repeat(np.arange(len(kps)), sizes)
  n_chunks = int(node_chunk.max()) + 1
  # chunk sizes: the conf's, or the next power of two of the largest chunk's if smaller
  cn = min(conf.chunk_nodes, 1 << int(np.bincount(node_chunk).max() - 1).bit_length())
  ce = min(conf.chunk_edges, 1 << int(np.bincount(node_chunk[ea]).max() - 1).bit_length())
  solve = _chunk_solver(conf)
  n_order, e_order = (
    np.argsort(node_chunk, kind="stable"),
    np.argsort(node_chunk[ea], kind="stable"),
  )
  n_start = np.searchsorted(node_chunk[n_order], np.arange(n_chunks + 1))
  e_start = np.searchsorted(node_chunk[ea][e_order], np.arange(n_chunks + 1))
  local = np.zeros(len(nodes), np.int64)
  pending = []
  for c in range(n_chunks):  # dispatched asynchronously, gathered below
    idx, e = n_order[n_start[c] : n_start[c + 1]], e_order[e_start[c] : e_start[c + 1]]
    local[idx] = np.arange(len(idx))
    pn, pe = (0, cn - len(idx)), (0, ce - len(e))
    args = (
      np.pad(image[nodes[idx]], pn).astype(np.int32),
      np.pad(xy[nodes[idx]], (pn, (0, 0))),
      np.pad(~root[idx], pn),
      np.pad(local_track[idx], pn, constant_values=cn - 1).astype(np.int32),
      np.pad(local[ea[e]], pe).astype(np.int32),
      np.pad(local[eb[e]], pe).astype(np.int32),
      np.pad(ew[e], pe).astype(np.float32),
    )
    pending.append((nodes[idx], solve(maps, *args)))
  shift = []
  for ids, res in pending:
    new, c0, c1 = jax.device_get(res)
    shift.append(np.linalg.norm(new[: len(ids)] - xy[ids], axis=-1))
    xy[ids] = new[: len(ids)]
    stats["cost_before"] += float(c0.sum())
    stats["cost_after"] += float(c1.sum())
  shift = np.concatenate(shift)
  stats.update(nodes=len(nodes), edges=len(ea), tracks=int(root.sum()), chunks=n_chunks)
  stats.update(mean_shift=float(shift.mean()), max_shift=float(shift.max()))
  stats["seconds"] = time.perf_counter() - t0
  return RefineResult(np.split(xy, start[1:-1]), stats)


def refine_keypoints(
  features, keypoints: Sequence, matches, conf: RefineConf | None = None, scores=None
) -> list:
  """Refined keypoints, a list of N `(K_n, 2)` float32 (the input's shapes).

  features `(N, H, W, C)` descriptor maps (a list of `(H, W, C)` or a function i -> map),
  keypoints a list of N `(K_n, 2)` (x, y), matches `(M, 4)` rows `(image_i, kp_i, image_j,
  kp_j)`, scores `(M,)` or None. See `adjust_keypoints`.
  """
  return adjust_keypoints(features, keypoints, matches, conf, scores).keypoints
