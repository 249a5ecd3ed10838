"""Matching metrics of the paper: PCK (Table 1) and KITTI-style flow metrics (Table 3).

Counting functions return `(sum, count)` pairs so that callers (and devices, with
`psum`) can accumulate before dividing.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

DEFAULT_PCK_THRESHOLDS = (5.0, 10.0, 20.0)


def pck_counts(
  pred_points, gt_points, valid=None, thresholds: Sequence[float] = DEFAULT_PCK_THRESHOLDS
):
  """Correct-keypoint counts: `(..., 2), (..., 2), (...) -> (correct (T,), count ())`.

  A prediction is correct when its Euclidean distance to the ground truth is strictly
  below the threshold (as the original `MatchingAccuracyMetric`). `valid` masks padding.
  """
  xp = _array_module(pred_points, gt_points, valid)
  pred = xp.asarray(pred_points, xp.float32)
  gt = xp.asarray(gt_points, xp.float32)
  d = xp.sqrt(xp.sum(xp.square(pred - gt), -1))
  v = xp.ones(d.shape, xp.float32) if valid is None else xp.asarray(valid, xp.float32)
  th = xp.asarray(thresholds, xp.float32)
  correct = xp.sum((d[..., None] < th) * v[..., None], axis=tuple(range(d.ndim)))
  return correct, xp.sum(v)


def _array_module(*arrays):
  """`jnp` when any input is a JAX array (or tracer), else `np`: host inputs of varying
  sizes (one per image pair in the evaluation tasks) then cost no XLA compilation."""
  return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def pck(pred_points, gt_points, valid=None, thresholds: Sequence[float] = DEFAULT_PCK_THRESHOLDS):
  """PCK at each threshold as a dict `{"pck@5": ..., ...}` (NaN when nothing is valid)."""
  correct, count = pck_counts(pred_points, gt_points, valid, thresholds)
  correct, count = np.asarray(correct, np.float64), float(count)
  return {
    f"pck@{t:g}": (float(c / count) if count else float("nan")) for t, c in zip(thresholds, correct)
  }


def heatmap_argmax_points(heatmaps) -> jax.Array:
  """`(B, S, H, W) -> (B, S, 2)` (x, y) of each heatmap's arg-max (first on ties)."""
  b, s, h, w = heatmaps.shape
  l = jnp.argmax(heatmaps.reshape(b, s, h * w), axis=-1)
  return jnp.stack([l % w, l // w], -1).astype(jnp.float32)


def matching_accuracy(
  heatmaps, tgt_points, thresholds: Sequence[float] = DEFAULT_PCK_THRESHOLDS, valid=None
):
  """The original MatchingAccuracyMetric: fraction of heatmap arg-maxes within each threshold.

  `(B, S, H, W), (B, S, 2) -> (T,)` ratios over all B*S samples (or the valid ones).
  """
  correct, count = pck_counts(heatmap_argmax_points(heatmaps), tgt_points, valid, thresholds)
  return correct / jnp.maximum(count, 1.0)


def flow_match_counts(pred_points, pred_valid, gt_points, gt_valid, inlier_threshold: float = 10.0):
  """Counts for the KITTI-style metrics over query pixels.

  Args:
    pred_points: `(..., 2)` estimated target locations.
    pred_valid: `(...)` putative (passed the cycle-consistency check).
    gt_points: `(..., 2)` ground-truth target locations.
    gt_valid: `(...)` where ground truth exists (these are the "#Features").

  Returns:
    dict of float counts: `features`, `putative`, `inliers` (putative and within
    `inlier_threshold` px of the ground truth, inclusive as "within").
  """
  gv = np.asarray(gt_valid, bool)
  pv = np.asarray(pred_valid, bool) & gv
  d = np.linalg.norm(
    np.asarray(pred_points, np.float64) - np.asarray(gt_points, np.float64), axis=-1
  )
  inl = pv & (d <= inlier_threshold)
  return {"features": float(gv.sum()), "putative": float(pv.sum()), "inliers": float(inl.sum())}


def flow_metrics_from_counts(counts) -> dict[str, float]:
  """Putative match ratio, precision and matching score (Table 3 definitions)."""
  f, p, i = counts["features"], counts["putative"], counts["inliers"]
  nan = float("nan")
  return {
    "putative_match_ratio": p / f if f else nan,
    "precision": i / p if p else nan,
    "matching_score": i / f if f else nan,
  }


def flow_metrics(pred_points, pred_valid, gt_points, gt_valid, inlier_threshold: float = 10.0):
  """`flow_metrics_from_counts(flow_match_counts(...))`."""
  return flow_metrics_from_counts(
    flow_match_counts(pred_points, pred_valid, gt_points, gt_valid, inlier_threshold)
  )
