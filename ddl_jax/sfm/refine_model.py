"""Keypoint adjustment after mapping: `adjust_model` moves the observations of every 3D point
of a COLMAP model so that the dense descriptors at them agree, then bundle-adjusts the model.

The match graph is the model's tracks (verified by the mapper, outliers filtered, so no
component needs cutting): in each track, every observation is joined to the next two of other
images in frame order. `ddl_jax.sfm.refine.adjust_keypoints` solves it (`RefineConf`: at most
`max_shift` px per observation, robust loss, patches); pycolmap's bundle adjustment then
refines the poses and points against the moved observations (intrinsics kept unless asked).
`benchmarks/sfm_geometry.py` (candidates ending in `+tracks`) measures it against the model
it starts from, with and without the adjustment before mapping (`RefineConf.enabled`).
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from .output import colmap_output
from .refine import RefineConf, adjust_keypoints

__all__ = ["track_graph", "adjust_model"]


def track_graph(rec, names=None) -> tuple[list, list, np.ndarray, list]:
  """The tracks of model `rec` (pycolmap.Reconstruction) as a match graph.

  names: the frame order (default: the registered images' names, sorted). Returns
  (order: the registered images' names in that order, keypoints: per image `(K_n, 2)`
  float64 (x, y) of its observations with a 3D point, integers at pixel centres,
  matches `(M, 4)` int64 rows (image_i, kp_i, image_j, kp_j), where: per image the
  `(K_n,)` indices of those observations among its points2D).
  """
  reg = {rec.images[i].name: i for i in rec.reg_image_ids()}
  order = [n for n in (sorted(reg) if names is None else names) if n in reg]
  index = {reg[n]: k for k, n in enumerate(order)}
  keypoints, where, lookup = [], [], {}
  for n in order:
    pts = rec.images[reg[n]].points2D
    idx = np.array([j for j, p in enumerate(pts) if p.has_point3D()], np.int64)
    xy = np.array([pts[int(j)].xy for j in idx], np.float64).reshape(-1, 2) - 0.5  # COLMAP: +0.5
    lookup[reg[n]] = {int(j): r for r, j in enumerate(idx)}
    keypoints.append(xy)
    where.append(idx)
  rows = []
  for p in rec.points3D.values():
    el = sorted(
      (index[e.image_id], lookup[e.image_id][e.point2D_idx])
      for e in p.track.elements
      if e.image_id in index
    )
    for a in range(len(el)):
      for b in range(a + 1, min(len(el), a + 3)):
        if el[a][0] != el[b][0]:
          rows.append(el[a] + el[b])
  return order, keypoints, np.array(rows, np.int64).reshape(-1, 4), where


def adjust_model(
  rec,
  features: Callable,
  conf: RefineConf | None = None,
  refine_intrinsics: bool = False,
  max_reproj_error: float | None = None,
  min_tri_angle: float = 1.5,
  log_path=None,
) -> dict:
  """Adjust the observations of `rec` (pycolmap.Reconstruction, changed in place) and
  bundle-adjust it (module docs).

  features: `name -> (H, W, C)` descriptor map of a registered image (e.g. the model's
  `describe_fn` on its frame), called once per image; conf: `RefineConf` (its `enabled`
  and `verify` are `run_sfm`'s and ignored). max_reproj_error (px): after the bundle
  adjustment, points with a larger reprojection error, negative depth or a triangulation
  angle under `min_tri_angle` (deg) are removed (as the mapper's filter) and the model is
  adjusted once more; None: none removed. Returns statistics: observations, edges,
  mean_shift and max_shift (px), reprojection error (px) and points before and after,
  filtered observations, seconds. log_path: COLMAP's messages appended to this file (None:
  on standard error).
  """
  import pycolmap

  t0 = time.perf_counter()
  conf = RefineConf() if conf is None else conf
  if not isinstance(conf, RefineConf):
    raise ValueError(f"conf must be a RefineConf, got {type(conf).__name__}")
  if rec.num_reg_images() < 2 or rec.num_points3D() == 0:
    raise ValueError(
      f"the model has {rec.num_reg_images()} registered images and {rec.num_points3D()} "
      "points: nothing to adjust"
    )
  rec.update_point_3d_errors()  # a model read from disk or built in memory may not have them
  before, points = float(rec.compute_mean_reprojection_error()), rec.num_points3D()
  order, kps, rows, where = track_graph(rec)
  res = adjust_keypoints(lambda k: features(order[k]), kps, rows, conf)
  reg = {rec.images[i].name: i for i in rec.reg_image_ids()}
  for n, idx, xy in zip(order, where, res.keypoints):
    pts = rec.images[reg[n]].points2D
    for j, p in zip(idx.tolist(), np.asarray(xy, np.float64) + 0.5):
      pts[j].xy = p
  t1 = time.perf_counter()
  options = pycolmap.BundleAdjustmentOptions()
  if not refine_intrinsics:
    options.refine_focal_length = False
    options.refine_principal_point = False
    options.refine_extra_params = False
  filtered = 0
  with colmap_output(log_path, verbose=log_path is None, what="adjust_model"):
    pycolmap.bundle_adjustment(rec, options)
    if max_reproj_error is not None:
      manager = pycolmap.ObservationManager(rec)
      filtered = manager.filter_all_points3D(max_reproj_error, min_tri_angle)
      if filtered:
        pycolmap.bundle_adjustment(rec, options)
  rec.update_point_3d_errors()
  after = float(rec.compute_mean_reprojection_error())
  if not np.isfinite(after):
    raise ValueError("bundle adjustment after the keypoint adjustment diverged (NaN reprojection)")
  return dict(
    observations=int(res.stats["nodes"]),
    edges=int(res.stats["edges"]),
    mean_shift=float(res.stats.get("mean_shift", 0.0)),
    max_shift=float(res.stats.get("max_shift", 0.0)),
    reprojection_before=before,
    reprojection_after=after,
    points_before=int(points),
    points_after=int(rec.num_points3D()),
    filtered_observations=int(filtered),
    adjust_s=round(t1 - t0, 3),
    bundle_s=round(time.perf_counter() - t1, 3),
  )
