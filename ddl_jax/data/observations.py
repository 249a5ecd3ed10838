"""Ground-truth observations of a sequence: COLMAP tracks projected into processed frames.

An observation (frame ``k``, point ``p``) is kept when ``p``'s COLMAP *track* contains frame
``k``'s image, the point is in front of the camera (``Z > min_depth``) and its nearest pixel
``(floor(x + 0.5), floor(y + 0.5))`` is inside the processed image and inside the mask
(:func:`ddl_jax.geometry.visible_projections`). Correspondences of a pair ``(i, j)`` are the
points observed in both (``pairs.py``).

Optional outlier pruning (as the paper's authors did for endoscopy, where the light source is
at the camera so brightness ~ 1 / depth^2): per frame, the value ``depth^2 * brightness``
(brightness = HSV value ``max(R, G, B) / 255`` of the processed frame at the projection) is
computed for every observation; values outside the central ``inlier_percentage`` percentile
range of that frame are flagged; a point flagged in more than ``outlier_frame_fraction`` of
its observing frames is removed everywhere.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from ddl_jax.geometry import CameraSpec, visible_projections


def track_observations(
  rec, reg: list, cameras: list[CameraSpec], poses: np.ndarray, mask: np.ndarray, min_depth: float
):
  """Valid (frame, point) observations of a COLMAP model's tracks in the processed frames.

  Args:
    rec: the ``pycolmap.Reconstruction``; reg: its registered images, frame order;
    cameras: processed camera of each frame; poses: ``(N, 3, 4)`` cam_from_world;
    mask: ``(H, W)`` processed mask; min_depth: minimum camera-frame depth.

  Returns point ids ``(P,)``, xyz ``(P, 3)`` and the observations' frame, point index
  ``(M,)``, xy ``(M, 2)`` and depth ``(M,)``, sorted by frame then point.
  """
  frame_of_image = {im.image_id: k for k, im in enumerate(reg)}
  pids = np.array(sorted(rec.points3D.keys()), np.int64)
  xyz = (
    np.stack([np.asarray(rec.points3D[int(p)].xyz, np.float64) for p in pids])
    if pids.size
    else np.zeros((0, 3))
  )
  tf, tp = [], []
  for pidx, pid in enumerate(pids):
    for el in rec.points3D[int(pid)].track.elements:
      k = frame_of_image.get(el.image_id)
      if k is not None:
        tf.append(k)
        tp.append(pidx)
  pairs = np.unique(np.array([tf, tp], np.int64).reshape(2, -1).T, axis=0)  # sorted by frame, point
  keep_all = np.zeros(pairs.shape[0], bool)
  xy_all = np.zeros((pairs.shape[0], 2))
  depth_all = np.zeros(pairs.shape[0])
  starts = np.searchsorted(pairs[:, 0], np.arange(len(reg) + 1))
  for k in range(len(reg)):
    a, b = starts[k], starts[k + 1]
    if a == b:
      continue
    keep, xy, depth = visible_projections(cameras[k], poses[k], xyz[pairs[a:b, 1]], mask, min_depth)
    keep_all[a:b], xy_all[a:b], depth_all[a:b] = keep, xy, depth
  obs = (pairs[keep_all, 0], pairs[keep_all, 1], xy_all[keep_all], depth_all[keep_all])
  return (pids, xyz, *obs)


def prune_outliers(
  obs_frame: np.ndarray,
  obs_point: np.ndarray,
  obs_xy: np.ndarray,
  obs_depth: np.ndarray,
  images: Callable[[int], np.ndarray],
  num_frames: int,
  inlier_percentage: float,
  outlier_frame_fraction: float,
) -> np.ndarray:
  """Flag outlier observations by ``depth^2 * brightness`` per frame; return removed points.

  Args:
    obs_frame, obs_point: ``(M,)`` int frame and point index of each observation.
    obs_xy: ``(M, 2)`` float64; obs_depth: ``(M,)`` float64.
    images: frame index -> ``(H, W, 3)`` uint8 processed frame.
    num_frames: N.
    inlier_percentage: central fraction of each frame's values considered inliers.
    outlier_frame_fraction: remove a point flagged in more than this fraction of its frames.
  Returns:
    Sorted ``(R,)`` array of removed point indices.
  """
  flagged = np.zeros(obs_point.shape[0], bool)
  lo_q, hi_q = 50.0 * (1.0 - inlier_percentage), 50.0 * (1.0 + inlier_percentage)
  for k in range(num_frames):
    sel = np.nonzero(obs_frame == k)[0]
    if sel.size == 0:
      continue
    img = images(k)
    ij = np.floor(obs_xy[sel] + 0.5).astype(np.int64)
    brightness = img[ij[:, 1], ij[:, 0]].max(axis=-1).astype(np.float64) / 255.0
    value = obs_depth[sel] ** 2 * brightness
    lo, hi = np.percentile(value, [lo_q, hi_q])
    flagged[sel] = (value < lo) | (value > hi)
  num_points = int(obs_point.max()) + 1 if obs_point.size else 0
  seen = np.bincount(obs_point, minlength=num_points)
  bad = np.bincount(obs_point, weights=flagged.astype(np.float64), minlength=num_points)
  return np.nonzero((seen > 0) & (bad > outlier_frame_fraction * seen))[0]
