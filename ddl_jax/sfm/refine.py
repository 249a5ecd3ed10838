"""Featuremetric keypoint adjustment (the "KA" of pixel-perfect-sfm, Lindenberger, Sarlin et
al., ICCV 2021) of matched keypoints, in JAX: before mapping, every observation of a track moves
(by at most `max_shift` px) so that the dense descriptors at the observations agree,

    minimise  sum over matched edges (a, b) of  w_ab rho(|F_a(p_a) - F_b(p_b)|^2).

F_n(p): the descriptor map of n's image (projected onto its `channels` principal directions)
interpolated at the `patch` x `patch` points p + spacing (i, j), each sample re-normalised,
scaled so |F| = 1; rho: a robust loss; w_ab: the match score. Tracks are the connected
components of the match graph; each track's node of highest summed score (its root) stays
fixed. strategy="reference" compares every observation with its root alone.

Optimiser: jitted Levenberg-Marquardt, damping and step acceptance per track; the normal
equations (2x2 blocks per node and per edge, segment sums) are solved by block-Jacobi
preconditioned conjugate gradients per track; steps are projected into the disc of radius
`max_shift` around the start and into the image. Tracks are packed into chunks of `chunk_nodes`
nodes and `chunk_edges` edges (one compiled program; working memory O(chunk_edges x patch^2 x
channels) besides the maps). Pixel coordinates (x, y), integers at pixel centres.
"""

from __future__ import annotations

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
_POSITIVE = ("max_shift", "loss_scale", "spacing")
_INTEGERS = dict(patch=1, iterations=0, cg_iterations=1, chunk_nodes=2, chunk_edges=2)
_PCA_MAPS = 4  # the principal directions are fitted on the first maps


@dataclass(frozen=True)
class RefineConf:
  """Options of `refine_keypoints` (module docs).

  enabled: run it as a stage of `run_sfm` (between matching and the database; the functions
  here ignore it); strategy: "edges" or "reference"; max_shift: px an observation may move from its input
  position (Euclidean); loss, loss_scale: robust loss of the squared feature distance s
  ("cauchy": a^2 log(1 + s / a^2), "huber", "l2"; a = loss_scale); weight_by_score: the match
  scores weight the edges; patch, spacing: patch x patch samples `spacing` px apart per
  feature (1: the descriptor alone); channels: principal directions kept (None: all);
  interpolation: "bicubic" (Catmull-Rom) or "bilinear"; iterations: LM iterations;
  cg_iterations: conjugate-gradient iterations per step; damping: initial LM damping
  (relative to the diagonal); dtype: the maps' dtype on the device (bfloat16 or float16
  halve their memory; the arithmetic is float32); chunk_nodes, chunk_edges: per compiled chunk.
  """

  enabled: bool = False
  strategy: str = "edges"
  max_shift: float = 2.0
  loss: str = "cauchy"
  loss_scale: float = 0.25
  weight_by_score: bool = True
  patch: int = 3
  spacing: float = 3.0
  channels: int | None = 16
  interpolation: str = "bicubic"
  iterations: int = 6
  cg_iterations: int = 5
  damping: float = 1e-3
  dtype: str = "float32"
  chunk_nodes: int = 2048
  chunk_edges: int = 4096

  def __post_init__(self):
    def number(v):
      return isinstance(v, (int, float)) and not isinstance(v, bool) and bool(np.isfinite(v))

    def integer(v, lowest):
      return isinstance(v, int) and not isinstance(v, bool) and v >= lowest

    v = self.__dict__
    rules = [(n, v[n] in c, f"one of {c}") for n, c in _CHOICES.items()]
    rules += [(n, number(v[n]) and v[n] > 0, "a number > 0") for n in _POSITIVE]
    rules += [(n, integer(v[n], low), f"an integer >= {low}") for n, low in _INTEGERS.items()]
    rules += [("damping", number(self.damping) and self.damping >= 0, "a number >= 0")]
    rules += [("channels", v["channels"] is None or integer(v["channels"], 1), "None or >= 1")]
    rules += [(n, isinstance(v[n], bool), "True or False") for n in ("enabled", "weight_by_score")]
    for name, ok, what in rules:
      if not ok:
        raise ConfigError(f"refine.{name} must be {what}, got {v[name]!r}")


class RefineResult(NamedTuple):
  """keypoints: per image (K_n, 2) float32, refined; stats: counts, costs, shifts, seconds."""

  keypoints: list
  stats: dict


# ----------------------------------------------------------------------------- inputs


def _check_inputs(keypoints, matches, scores):
  """-> ([kps (K_n, 2) float64], matches (M, 4) int64, scores (M,) float64)."""
  if isinstance(keypoints, np.ndarray) or not isinstance(keypoints, Sequence):
    raise ValueError("keypoints must be a list of arrays (K_n, 2), one per image")
  kps = [np.asarray(kp, np.float64) for kp in keypoints]
  for k, a in enumerate(kps):
    if a.ndim != 2 or a.shape[1] != 2:
      raise ValueError(f"keypoints[{k}] must be (K, 2) (x, y), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
      raise ValueError(f"keypoints[{k}] contains NaN or Inf")
  m = np.asarray(matches)
  m = np.zeros((0, 4), np.int64) if m.size == 0 else m
  if m.ndim != 2 or m.shape[1] != 4 or not np.issubdtype(m.dtype, np.integer):
    raise ValueError(
      "matches must be (M, 4) integer rows (image_i, kp_i, image_j, kp_j), "
      f"got shape {m.shape} dtype {m.dtype}"
    )
  m, n, sizes = m.astype(np.int64), len(kps), np.array([len(a) for a in kps], np.int64)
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


class FeatureStore:
  """The N images' maps as the refinement uses them, kept as they are computed (e.g. during
  matching): `add(i, map (H, W, C))` in any order (returns the map; a repeated i is ignored);
  `maps(needed)` -> (N, H, W, k) on the device in conf.dtype (zeros for images not needed).
  k = conf.channels: the maps are projected onto the principal subspace (uncentred: the cost
  compares dot products) of the first min(N, 4) maps added; else all C channels."""

  def __init__(self, num_images: int, conf: RefineConf | None = None):
    self.n, self.conf = int(num_images), RefineConf() if conf is None else conf
    self.shape, self.basis, self._raw, self._maps = None, None, {}, {}

  def add(self, i: int, f):
    import jax.numpy as jnp

    shape = tuple(getattr(f, "shape", ()))
    if not 0 <= i < self.n:
      raise ValueError(f"features: image {i} outside [0, {self.n})")
    if len(shape) != 3 or min(shape) < 1 or shape != (self.shape or shape):
      raise ValueError(f"features[{i}] must be an (H, W, C) map like the first, got {shape}")
    self.shape = shape
    if i not in self._raw and i not in self._maps:
      self._raw[i] = jnp.asarray(f, jnp.float32)
      self._reduce(len(self._raw) >= min(self.n, _PCA_MAPS))
    return f

  def _reduce(self, fit: bool):
    import jax.numpy as jnp

    c, k = self.shape[2], self.conf.channels
    if k is not None and k < c and self.basis is None:
      if not fit:
        return
      x = jnp.concatenate([m.reshape(-1, c)[::3] for m in self._raw.values()])
      gram, q = np.asarray(x.T @ x, np.float64), np.random.default_rng(0).normal(size=(c, k))
      for _ in range(30):  # subspace iteration (a LAPACK eigh is slow beside XLA's threads)
        q = np.linalg.qr(gram @ q)[0]
      self.basis = jnp.asarray(q, jnp.float32)
    for j, m in self._raw.items():
      self._maps[j] = (m if self.basis is None else m @ self.basis).astype(self.conf.dtype)
    self._raw = {}

  def maps(self, needed=None):
    import jax.numpy as jnp

    needed = set(range(self.n)) if needed is None else {int(i) for i in needed}
    if self._raw:  # fewer maps than the fit waits for: fit on those
      self._reduce(True)
    missing = sorted(needed - set(self._maps))
    if missing:
      raise ValueError(f"features: no map of images {missing[:5]} (of {self.n})")
    zero = jnp.zeros_like(next(iter(self._maps.values())))
    return jnp.stack([self._maps.get(i, zero) for i in range(self.n)])


def _maps(features, n: int, needed, conf: RefineConf):
  """(N, H, W, k) device maps from features (`adjust_keypoints`): the needed images' read once
  each, in order."""
  if isinstance(features, FeatureStore):
    if (features.n, features.conf.channels, features.conf.dtype) != (n, conf.channels, conf.dtype):
      raise ValueError("features: a FeatureStore of other images, channels or dtype than conf's")
    return features.maps(needed)
  if callable(features):
    get = features
  elif hasattr(features, "__len__") and getattr(features, "ndim", 4) == 4:
    if len(features) != n:
      raise ValueError(f"features has {len(features)} maps for {n} keypoint arrays (images)")
    get = features.__getitem__
  else:
    raise ValueError(
      "features must be (N, H, W, C) maps, a list of (H, W, C), a function i -> (H, W, C) or a "
      f"FeatureStore, got {type(features).__name__} of shape {getattr(features, 'shape', None)}"
    )
  store = FeatureStore(n, conf)
  for i in sorted(needed):
    store.add(int(i), get(int(i)))
  return store.maps(needed)


# ----------------------------------------------------------------------------- graph


def _graph(a: np.ndarray, b: np.ndarray, weight: np.ndarray, conf: RefineConf):
  """Match graph over node ids a, b (E,) -> nodes (P,) used, root (P,) bool, edges ea, eb (into
  nodes) and weights, node_chunk (P,), local_track (P,) (track ids within their chunk). A
  component over chunk_nodes / 2 nodes is cut into pieces of that size (edges between them
  dropped); a track keeps its chunk_edges best edges."""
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

  a, b, c, d = m[:, 0, 0], m[:, 0, 1], m[:, 1, 0], m[:, 1, 1]
  det = a * d - b * c
  det = jnp.where(jnp.abs(det) > 1e-30, det, 1e-30)[:, None]
  return jnp.stack([d * v[:, 0] - b * v[:, 1], a * v[:, 1] - c * v[:, 0]], -1) / det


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
      a list of N `(H, W, C)`, a function `i -> (H, W, C)` (called once per image, in order,
      e.g. `DescriptorCache.get`) or a `FeatureStore` filled with them (made with this conf's
      channels and dtype). Unit-norm descriptors, as from `ddl_jax.describe`.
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
  sizes = [len(k) for k in kps]
  start = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
  xy = np.concatenate([np.zeros((0, 2))] + kps).astype(np.float32)
  stats = dict(nodes=0, edges=0, tracks=0, chunks=0, cost_before=0.0, cost_after=0.0)
  if not len(m):
    stats.update(mean_shift=0.0, max_shift=0.0, seconds=time.perf_counter() - t0)
    return RefineResult(np.split(xy, start[1:-1]) if kps else [], stats)
  a, b = start[m[:, 0]] + m[:, 1], start[m[:, 2]] + m[:, 3]
  _, first = np.unique(np.minimum(a, b) * start[-1] + np.maximum(a, b), return_index=True)
  w = s[first] if conf.weight_by_score else np.ones(len(first))  # one edge per node pair
  nodes, root, ea, eb, ew, node_chunk, local_track = _graph(a[first], b[first], w, conf)
  maps = _maps(features, len(kps), np.unique(m[:, [0, 2]]), conf)
  h, w = maps.shape[1:3]
  bad = (xy < -0.5).any(1) | (xy[:, 0] > w - 0.5) | (xy[:, 1] > h - 0.5)
  if bad.any():
    k = int(np.searchsorted(start, np.flatnonzero(bad)[0], "right")) - 1
    raise ValueError(f"keypoints[{k}] has points outside the {w}x{h} maps")
  image = np.repeat(np.arange(len(kps)), sizes)
  n_chunks, edge_chunk = int(node_chunk.max()) + 1, node_chunk[ea]
  # chunk sizes: the conf's, or the next power of two of the largest chunk's if smaller
  cn = min(conf.chunk_nodes, 1 << int(np.bincount(node_chunk).max() - 1).bit_length())
  ce = min(conf.chunk_edges, 1 << int(np.bincount(edge_chunk).max() - 1).bit_length())
  n_order, e_order = np.argsort(node_chunk, kind="stable"), np.argsort(edge_chunk, kind="stable")
  n_start = np.searchsorted(node_chunk[n_order], np.arange(n_chunks + 1))
  e_start = np.searchsorted(edge_chunk[e_order], np.arange(n_chunks + 1))

  def pad(x, size, dtype, value=0):
    width = [(0, size - len(x))] + [(0, 0)] * (x.ndim - 1)
    return np.pad(x, width, constant_values=value).astype(dtype)

  solve, local, pending = _chunk_solver(conf), np.zeros(len(nodes), np.int64), []
  for c in range(n_chunks):  # dispatched asynchronously, gathered below
    idx, e = n_order[n_start[c] : n_start[c + 1]], e_order[e_start[c] : e_start[c + 1]]
    local[idx] = np.arange(len(idx))
    i32, f32, ids = np.int32, np.float32, nodes[idx]
    args = (pad(image[ids], cn, i32), pad(xy[ids], cn, f32), pad(~root[idx], cn, bool))
    args += (pad(local_track[idx], cn, i32, cn - 1), pad(local[ea[e]], ce, i32))
    pending.append((ids, solve(maps, *args, pad(local[eb[e]], ce, i32), pad(ew[e], ce, f32))))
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
  """Refined keypoints: a list of N (K_n, 2) float32, the input's shapes (`adjust_keypoints`)."""
  return adjust_keypoints(features, keypoints, matches, conf, scores).keypoints
