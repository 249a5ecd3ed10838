"""A COLMAP-like sparse model of a rendered sequence: tracked surface points, SfM-like noise."""

from __future__ import annotations

import pathlib
from typing import Sequence

import cv2
import numpy as np

from ddl_jax.data.synthetic.camera import visible_in
from ddl_jax.geometry import CameraSpec, backproject

# --------------------------------------------------------------------------
# Sparse model.
# --------------------------------------------------------------------------


def sample_surface_points(
  rng: np.random.Generator,
  K,
  poses,
  depths,
  masks,
  num_points: int,
  occlusion_tol: float,
  min_track: int = 2,
):
  """Random surface points seen by >= min_track frames.

  Points are back-projected from pixel centres of random frames.  Returns xyz
  (P, 3), source frame (P,), source pixel (P, 2) int, visibility (P, N) bool,
  projections (P, N, 2).
  """
  n = len(poses)
  xyz_all, src_all, pix_all, vis_all, xy_all = [], [], [], [], []
  have, tries = 0, 0
  while have < num_points and tries < 20:
    tries += 1
    m = 2 * (num_points - have) + 16
    src = rng.integers(0, n, size=m)
    xyz, pix, keep_src = [], [], []
    for f in np.unique(src):
      cand = np.flatnonzero((depths[f] > 0).ravel() & (masks[f].ravel() > 0))
      if cand.size == 0:
        continue
      pick = rng.choice(cand, size=int((src == f).sum()))
      px = np.stack([pick % depths[f].shape[1], pick // depths[f].shape[1]], 1)
      z = depths[f].ravel()[pick].astype(np.float64)
      xyz.append(backproject(K, poses[f], px.astype(np.float64), z))
      pix.append(px)
      keep_src.append(np.full(len(pick), f))
    if not xyz:
      break
    xyz, pix, src = np.concatenate(xyz), np.concatenate(pix), np.concatenate(keep_src)
    vis = np.zeros((len(xyz), n), bool)
    xy = np.zeros((len(xyz), n, 2))
    for f in range(n):
      xy[:, f], vis[:, f] = visible_in(K, poses[f], depths[f], masks[f], xyz, occlusion_tol)
    good = vis.sum(1) >= min_track
    for lst, arr in ((xyz_all, xyz), (src_all, src), (pix_all, pix), (vis_all, vis), (xy_all, xy)):
      lst.append(arr[good])
    have += int(good.sum())
  if not xyz_all:
    return (
      np.zeros((0, 3)),
      np.zeros(0, np.int64),
      np.zeros((0, 2), np.int64),
      np.zeros((0, n), bool),
      np.zeros((0, n, 2)),
    )
  return tuple(np.concatenate(a)[:num_points] for a in (xyz_all, src_all, pix_all, vis_all, xy_all))


def _small_rotation(rng: np.random.Generator, sigma_rad: float) -> np.ndarray:
  """Random rotation (3, 3) with angle ~ N(0, sigma) about a random axis (Rodrigues)."""
  axis = rng.normal(size=3)
  axis /= np.linalg.norm(axis)
  return cv2.Rodrigues(axis * rng.normal(0.0, sigma_rad))[0]


def add_sfm_noise(rng: np.random.Generator, xyz, poses, vis, xy, mask, outlier_fraction=0.02):
  """SfM-like corruption of a sparse model.

  xyz (P, 3) points, poses (N, 3, 4), vis (P, N), xy (P, N, 2).  Returns noisy
  xyz (P + O, 3), noisy poses (N, 3, 4), vis (P + O, N), xy (P + O, N, 2) and the
  indices of the O outlier points (their observations are random pixels inside
  the mask of 2-4 random frames).
  """
  n = len(poses)
  centres = np.stack([-p[:, :3].T @ p[:, 3] for p in poses])
  scale = np.median(np.linalg.norm(xyz[:, None] - centres[None, :1], axis=-1)) if len(xyz) else 1.0
  xyz_n = xyz + rng.normal(0.0, 0.01 * scale, size=xyz.shape)
  poses_n = poses.copy()
  for k in range(n):
    r = _small_rotation(rng, np.deg2rad(0.25)) @ poses[k, :, :3]
    c = centres[k] + rng.normal(0.0, 0.01, size=3)
    poses_n[k, :, :3], poses_n[k, :, 3] = r, -r @ c
  n_out = max(1, int(round(outlier_fraction * len(xyz)))) if len(xyz) else 0
  ys, xs = np.nonzero(mask)
  out_xyz = xyz[rng.integers(0, len(xyz), size=n_out)] + rng.normal(0.0, 0.3, size=(n_out, 3))
  out_vis = np.zeros((n_out, n), bool)
  out_xy = np.zeros((n_out, n, 2))
  for o in range(n_out):
    fr = rng.choice(n, size=min(n, int(rng.integers(2, 5))), replace=False)
    out_vis[o, fr] = True
    pick = rng.integers(0, len(xs), size=len(fr))
    out_xy[o, fr] = np.stack([xs[pick], ys[pick]], 1)
  outliers = np.arange(len(xyz), len(xyz) + n_out)
  return (
    np.concatenate([xyz_n, out_xyz]),
    poses_n,
    np.concatenate([vis, out_vis]),
    np.concatenate([xy, out_xy]),
    outliers,
  )


def write_colmap_model(
  path: pathlib.Path, K, poses, height: int, width: int, names: Sequence[str], xyz, colors, vis, xy
) -> None:
  """Write a binary COLMAP model (pycolmap 4.x) with one PINHOLE camera.

  K (3, 3) in our convention; poses (N, 3, 4) cam_from_world; xyz (P, 3); colors
  (P, 3) uint8; vis (P, N) bool; xy (P, N, 2) our convention (written + 0.5).
  """
  import pycolmap

  rec = pycolmap.Reconstruction()
  cam = pycolmap.Camera(
    model="PINHOLE",
    width=int(width),
    height=int(height),
    camera_id=1,
    params=list(CameraSpec.from_k(K, height, width).params),
  )
  rec.add_camera_with_trivial_rig(cam)
  point_ids = np.arange(1, len(xyz) + 1)
  obs_index = np.full(vis.shape, -1, np.int64)
  for f, name in enumerate(names):
    rows = np.flatnonzero(vis[:, f])
    obs_index[rows, f] = np.arange(len(rows))
    pts = pycolmap.Point2DList([pycolmap.Point2D(xy[p, f] + 0.5) for p in rows])
    image = pycolmap.Image(name=name, points2D=pts, camera_id=1, image_id=f + 1)
    rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(poses[f]))
  for p in range(len(xyz)):
    frames = np.flatnonzero(vis[p])
    track = pycolmap.Track(
      [pycolmap.TrackElement(int(f + 1), int(obs_index[p, f])) for f in frames]
    )
    pid = rec.add_point3D(xyz[p].astype(np.float64), track, colors[p].astype(np.uint8))
    assert pid == point_ids[p]
  path.mkdir(parents=True, exist_ok=True)
  rec.write_binary(str(path))
