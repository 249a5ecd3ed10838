"""Featuremetric keypoint adjustment (the "KA" of pixel-perfect-sfm, Lindenberger, Sarlin et
al., ICCV 2021) of matched keypoints, in JAX: before mapping, every observation of a track moves
(by at most `max_shift` px) so that the dense descriptors at the observations agree,

    minimise  sum over matched edges (a, b) of  w_ab rho(|F_a(p_a) - F_b(p_b)|^2).

F_n(p): the descriptor map of n's image (projected onto its `channels` principal directions)
interpolated at the `patch` x `patch` points p + spacing (i, j), each sample re-normalised,
scaled so |F| = 1; rho: a robust loss; w_ab: the match score. Tracks are the connected
components of the match graph, those over half a chunk cut into connected pieces (dense
matches merged per pixel make one component of most keypoints); each track's node of highest
summed score (its root) stays fixed. strategy="reference" compares every observation with its
root alone.

Optimiser: jitted Levenberg-Marquardt, damping and step acceptance per track; the normal
equations (2x2 blocks per node and per edge, segment sums) are solved by block-Jacobi
preconditioned conjugate gradients per track; steps are projected into the disc of radius
`max_shift` around the start and into the image. Tracks are packed into chunks of `chunk_nodes`
nodes and `chunk_edges` edges (one compiled program; working memory O(chunk_edges x patch^2 x
channels) besides the maps). Pixel coordinates (x, y), integers at pixel centres.

The options are in `refine_conf`, the match graph and its chunks in `refine_graph`, the jitted
solver in `refine_solver`; `refine_stage.refine_matches` is the SfM pipeline's stage.
"""

from __future__ import annotations

import time
from typing import NamedTuple, Sequence

import numpy as np

from ddl_jax.errors import ConfigError

from .refine_conf import RefineConf
from .refine_graph import match_graph
from .refine_solver import chunk_solver

__all__ = ["RefineConf", "RefineResult", "FeatureStore", "adjust_keypoints", "refine_keypoints"]

_PCA_MAPS = 4  # the principal directions are fitted on the first maps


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
  nodes, root, ea, eb, ew, node_chunk, local_track = match_graph(a[first], b[first], w, conf)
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

  solve, local, pending = chunk_solver(conf), np.zeros(len(nodes), np.int64), []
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
