"""Pairs of frames, their ground-truth correspondences, and fixed-shape sampling.

A pair ``(i, j)`` of a sequence is a *candidate* when ``lo <= |frame_numbers[i] -
frame_numbers[j]| <= hi`` for ``adjacent_range = (lo, hi)`` (paper: 1 to 50) and the two
frames observe at least ``min_common`` common 3D points (see ``colmap.py`` for which
observations are valid). Pairs without common points are *excluded* from pair lists (a
documented skip); asking for the correspondences of such a pair explicitly raises
:class:`~ddl_jax.errors.SequenceError`.

Points in examples are integer pixel centres ``floor(x + 0.5)`` (x, y), int32.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Iterator, Sequence

import numpy as np

from ddl_jax.data.colmap import SfmSequence
from ddl_jax.errors import SequenceError

EXAMPLE_KEYS = (
  "image_src",
  "image_tgt",
  "points_src",
  "points_tgt",
  "valid",
  "mask_src",
  "mask_tgt",
)


def round_points(xy: np.ndarray) -> np.ndarray:
  """Nearest pixel centre of float (x, y) points: ``floor(xy + 0.5)``; ``(..., 2)`` -> int32."""
  return np.floor(np.asarray(xy, np.float64) + 0.5).astype(np.int32)


def common_points(seq: SfmSequence, i: int, j: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Ground-truth correspondences between frames ``i`` and ``j``.

  Returns:
    xy_i ``(C, 2)`` float64, xy_j ``(C, 2)`` float64 (pixel-centre (x, y)), and the point
    indices ``(C,)`` int32 into ``seq.points3d``, sorted by point index.
  """
  pi, xyi, _ = seq.observations(i)
  pj, xyj, _ = seq.observations(j)
  common, ai, aj = np.intersect1d(pi, pj, assume_unique=True, return_indices=True)
  return xyi[ai], xyj[aj], common.astype(np.int32)


def num_common(seq: SfmSequence, i: int, j: int) -> int:
  """Number of 3D points observed in both frames ``i`` and ``j``."""
  pi, _, _ = seq.observations(i)
  pj, _, _ = seq.observations(j)
  return int(np.intersect1d(pi, pj, assume_unique=True).size)


def _check_range(adjacent_range: tuple[int, int]) -> tuple[int, int]:
  lo, hi = int(adjacent_range[0]), int(adjacent_range[1])
  if lo < 1 or hi < lo:
    raise SequenceError(f"adjacent_range must satisfy 1 <= lo <= hi, got {adjacent_range!r}")
  return lo, hi


def build_pair_list(
  sequences: SfmSequence | Sequence[SfmSequence],
  adjacent_range: tuple[int, int] = (1, 50),
  min_common: int = 1,
  progress: bool = False,
) -> np.ndarray:
  """All candidate pairs of one or several sequences.

  Args:
    sequences: a sequence or a list of sequences.
    adjacent_range: inclusive ``(lo, hi)`` interval of frame-number differences.
    min_common: minimum number of common points (pairs with fewer are skipped).
    progress: show a tqdm bar over frames.
  Returns:
    ``(K, 4)`` int64 rows ``(sequence index, i, j, number of common points)`` with
    ``frame_numbers[i] < frame_numbers[j]``, sorted.
  """
  if isinstance(sequences, SfmSequence):
    sequences = [sequences]
  lo, hi = _check_range(adjacent_range)
  rows = []
  for s, seq in enumerate(sequences):
    fn = np.asarray(seq.frame_numbers)
    order = np.argsort(fn, kind="stable")
    it = range(len(order))
    if progress:
      from tqdm import tqdm

      it = tqdm(it, desc=f"pairs {seq.name}", unit="frame", leave=False)
    for a in it:
      i = int(order[a])
      pi = seq.observations(i)[0]
      for b in range(a + 1, len(order)):
        j = int(order[b])
        d = fn[j] - fn[i]
        if d > hi:
          break
        if d < lo:
          continue
        c = int(np.intersect1d(pi, seq.observations(j)[0], assume_unique=True).size)
        if c >= max(min_common, 1):
          rows.append((s, i, j, c))
  return np.array(rows, np.int64).reshape(-1, 4)


def rim_distance(mask: np.ndarray) -> np.ndarray:
  """Distance of every pixel to the field-of-view rim.

  Args:
    mask: ``(H, W)`` field of view, nonzero inside.
  Returns:
    ``(H, W)`` float32: for a pixel inside, the distance (px) to the nearest pixel outside
    (OpenCV's 5x5 L2 approximation, as ``experiments/match_lag.py --rim-bins`` bins by); 0
    outside. The frame's edge is not a rim: a mask that is all inside is infinitely far
    from it (a large value).
  """
  import cv2  # lazy: the sampling functions above and below need numpy only

  m = np.asarray(mask)
  if m.ndim != 2 or m.size == 0:
    raise SequenceError(f"rim_distance needs an (H, W) mask, got shape {m.shape}")
  return cv2.distanceTransform((m > 0).astype(np.uint8), cv2.DIST_L2, 5)


def rim_distance_at(rim_dist: np.ndarray, xy: np.ndarray) -> np.ndarray:
  """``(C,)`` :func:`rim_distance` values at float (x, y) points ``(C, 2)`` (rounded, clipped to the frame)."""
  h, w = rim_dist.shape
  q = round_points(xy)
  return rim_dist[np.clip(q[:, 1], 0, h - 1), np.clip(q[:, 0], 0, w - 1)]


def rim_weights(
  rim_dist: np.ndarray, xy_src: np.ndarray, xy_tgt: np.ndarray, band: float, weight: float
) -> np.ndarray:
  """Sampling weights that favour correspondences near the rim.

  Args:
    rim_dist: ``(H, W)`` from :func:`rim_distance` (source and target frames share the mask).
    xy_src, xy_tgt: ``(C, 2)`` float (x, y) matching points.
    band: px; a correspondence whose source or target pixel (rounded, clipped to the frame)
      is less than ``band`` from the rim gets ``weight``, the others 1.
    weight: > 0.
  Returns:
    ``(C,)`` float64 weights.
  """
  if not weight > 0:
    raise SequenceError(f"rim weight must be > 0, got {weight!r}")
  near = np.minimum(rim_distance_at(rim_dist, xy_src), rim_distance_at(rim_dist, xy_tgt)) < band
  return np.where(near, float(weight), 1.0)


def zoom_about_centre(image: np.ndarray, mask: np.ndarray, scale: float) -> np.ndarray:
  """Magnify a frame about its centre, keeping the field-of-view rim where it is.

  The content is scaled by ``scale`` about the pixel-centre point ``((W - 1) / 2, (H - 1) / 2)``
  (bilinear) and everything outside ``mask`` is set to 0, as an endoscope that moved closer
  would see it. A point ``xy`` of the input maps to :func:`zoom_points` ``(xy)``.

  Args:
    image: ``(H, W, 3)`` uint8; mask: ``(H, W)``, nonzero inside; scale: >= 1.
  Returns:
    ``(H, W, 3)`` uint8.
  """
  import cv2  # lazy, as rim_distance

  if not scale >= 1.0:
    raise SequenceError(
      f"zoom scale must be >= 1 (a smaller one would pull the rim inside), got {scale!r}"
    )
  h, w = image.shape[:2]
  cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
  m = np.array([[scale, 0.0, cx * (1 - scale)], [0.0, scale, cy * (1 - scale)]], np.float64)
  out = cv2.warpAffine(image, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
  out[np.asarray(mask) == 0] = 0
  return out


def zoom_points(xy: np.ndarray, height: int, width: int, scale: float) -> np.ndarray:
  """Where :func:`zoom_about_centre` moves float (x, y) points: ``c + scale * (xy - c)``; ``(C, 2)``."""
  c = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
  return c + float(scale) * (np.asarray(xy, np.float64) - c)


def sample_correspondences(
  xy_src: np.ndarray,
  xy_tgt: np.ndarray,
  sampling_size: int,
  rng: np.random.Generator | None,
  weights: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Sample a fixed number of correspondences, padding when fewer are available.

  Args:
    xy_src, xy_tgt: ``(C, 2)`` float (x, y) matching points.
    sampling_size: S.
    rng: sampling generator; ``None`` takes the first ``S`` in the given order.
    weights: optional ``(C,)`` positive relative probabilities of being drawn (successive
      draws without replacement, numpy's ``Generator.choice(p=...)``); ``None`` = uniform.
  Returns:
    points_src ``(S, 2)`` int32, points_tgt ``(S, 2)`` int32 (rounded pixel centres; zeros
    in padding), valid ``(S,)`` bool (``False`` = padding). Without replacement; when
    ``C < S`` all ``C`` are used (in random order) followed by padding.
  """
  c = int(xy_src.shape[0])
  s = int(sampling_size)
  if s < 1:
    raise SequenceError(f"sampling_size must be >= 1, got {sampling_size!r}")
  if weights is not None:
    weights = np.asarray(weights, np.float64)
    if weights.shape != (c,) or not np.all(np.isfinite(weights)) or np.any(weights <= 0):
      raise SequenceError(
        f"sampling weights must be {c} finite positive values, got shape {weights.shape}"
      )
  if rng is None:
    idx = np.arange(min(c, s))
  elif c > s and weights is not None:
    idx = rng.choice(c, size=s, replace=False, p=weights / weights.sum())
  elif c > s:
    idx = rng.choice(c, size=s, replace=False)
  else:
    idx = rng.permutation(c)
  ps = np.zeros((s, 2), np.int32)
  pt = np.zeros((s, 2), np.int32)
  valid = np.zeros((s,), bool)
  ps[: idx.size] = round_points(xy_src[idx])
  pt[: idx.size] = round_points(xy_tgt[idx])
  valid[: idx.size] = True
  return ps, pt, valid


def make_pair_example(
  seq: SfmSequence,
  i: int,
  j: int,
  sampling_size: int,
  rng: np.random.Generator | None,
  augment: Callable[[np.ndarray, np.random.Generator, np.ndarray], np.ndarray] | None = None,
  points: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> dict:
  """One training example (no batch axis) in the CONVENTIONS.md batch format.

  Args:
    seq: the sequence; i, j: source and target frame indices.
    sampling_size: S correspondences (padded with ``valid=False``).
    rng: generator for sampling and augmentation (``None``: first S, no randomness).
    augment: optional ``(image, rng, mask) -> image`` photometric augmentation.
    points: optional precomputed ``(points_src, points_tgt, valid)`` (fixed validation sets).
  Returns:
    dict with image_src/image_tgt ``(H, W, 3)`` uint8, points_src/points_tgt ``(S, 2)`` int32,
    valid ``(S,)`` bool, mask_src/mask_tgt ``(H, W)`` uint8.
  Raises:
    SequenceError: the pair has no common point.
  """
  if points is None:
    xy_i, xy_j, _ = common_points(seq, i, j)
    if xy_i.shape[0] == 0:
      raise SequenceError(
        f"sequence {seq.name}: frames {seq.names[i]!r} and {seq.names[j]!r} have no common 3D point"
      )
    points = sample_correspondences(xy_i, xy_j, sampling_size, rng)
  ps, pt, valid = points
  img_s, img_t = seq.image(i), seq.image(j)
  if augment is not None:
    if rng is None:
      raise SequenceError("augmentation needs an rng")
    img_s = augment(img_s, rng, seq.mask)
    img_t = augment(img_t, rng, seq.mask)
  return {
    "image_src": img_s,
    "image_tgt": img_t,
    "points_src": ps,
    "points_tgt": pt,
    "valid": valid,
    "mask_src": seq.mask,
    "mask_tgt": seq.mask,
  }


def check_example(
  example: dict, height: int, width: int, sampling_size: int, what: str = "example"
) -> None:
  """Raise :class:`SequenceError` unless ``example`` has the exact keys, shapes and dtypes."""
  spec = {
    "image_src": ((height, width, 3), np.uint8),
    "image_tgt": ((height, width, 3), np.uint8),
    "points_src": ((sampling_size, 2), np.int32),
    "points_tgt": ((sampling_size, 2), np.int32),
    "valid": ((sampling_size,), np.bool_),
    "mask_src": ((height, width), np.uint8),
    "mask_tgt": ((height, width), np.uint8),
  }
  if set(example) != set(spec):
    raise SequenceError(f"{what}: keys {sorted(example)} differ from {sorted(spec)}")
  for k, (shape, dtype) in spec.items():
    v = np.asarray(example[k])
    if v.shape != shape or v.dtype != dtype:
      raise SequenceError(
        f"{what}: {k} has {v.shape} {v.dtype}, expected {shape} {np.dtype(dtype)}"
      )


@dataclasses.dataclass
class ValidationPairs:
  """A deterministic list of evaluation pairs with fixed sampled correspondences.

  Attributes:
    sequences: the sequences the pairs refer to.
    pairs: ``(K, 4)`` int64 rows ``(sequence index, i, j, number of common points)``.
    points_src, points_tgt: ``(K, S, 2)`` int32; valid: ``(K, S)`` bool.
  """

  sequences: list
  pairs: np.ndarray
  points_src: np.ndarray
  points_tgt: np.ndarray
  valid: np.ndarray

  @classmethod
  def build(
    cls,
    sequences: Sequence[SfmSequence],
    adjacent_range: tuple[int, int] = (1, 20),
    sampling_size: int = 200,
    seed: int = 0,
    max_pairs: int | None = None,
    min_common: int = 1,
  ) -> "ValidationPairs":
    """Fix the pairs (interval within ``adjacent_range``; paper's PCK uses 1 to 20) and
    the correspondences (``sampling_size`` per pair, padded) from ``seed``.

    ``max_pairs`` keeps a seeded random subset (in list order) when there are more pairs.
    """
    sequences = list(sequences)
    sizes = {(q.height, q.width) for q in sequences}
    if len(sizes) > 1:
      raise SequenceError(f"validation sequences have different frame sizes {sorted(sizes)}")
    pairs = build_pair_list(sequences, adjacent_range, min_common)
    rng = np.random.default_rng(seed)
    if max_pairs is not None and pairs.shape[0] > max_pairs:
      keep = np.sort(rng.choice(pairs.shape[0], size=int(max_pairs), replace=False))
      pairs = pairs[keep]
    k, s = pairs.shape[0], int(sampling_size)
    ps = np.zeros((k, s, 2), np.int32)
    pt = np.zeros((k, s, 2), np.int32)
    valid = np.zeros((k, s), bool)
    for r, (si, i, j, _) in enumerate(pairs):
      xy_i, xy_j, _ = common_points(sequences[si], int(i), int(j))
      ps[r], pt[r], valid[r] = sample_correspondences(xy_i, xy_j, s, rng)
    return cls(sequences, pairs, ps, pt, valid)

  def __len__(self) -> int:
    return int(self.pairs.shape[0])

  def __getitem__(self, index: int) -> dict:
    """Example ``index`` (no augmentation)."""
    si, i, j, _ = (int(v) for v in self.pairs[index])
    return make_pair_example(
      self.sequences[si],
      i,
      j,
      self.points_src.shape[1],
      None,
      points=(self.points_src[index], self.points_tgt[index], self.valid[index]),
    )

  def batches(self, batch_size: int, pad_last: bool = True) -> Iterator[dict]:
    """Yield stacked batches in list order.

    The last batch is padded to ``batch_size`` with zero images and ``valid=False``
    when ``pad_last`` (fixed shapes), else yielded smaller.
    """
    n = len(self)
    for start in range(0, n, batch_size):
      exs = [self[k] for k in range(start, min(start + batch_size, n))]
      if pad_last and len(exs) < batch_size:
        blank = {key: np.zeros_like(v) for key, v in exs[0].items()}
        exs += [blank] * (batch_size - len(exs))
      yield {key: np.stack([e[key] for e in exs]) for key in exs[0]}
