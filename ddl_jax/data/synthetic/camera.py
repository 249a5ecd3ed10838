"""Pinhole camera, field-of-view mask, camera path along the tube; visibility helpers.

Projection itself (``project``, ``backproject``) is :mod:`ddl_jax.geometry`'s.
"""

from __future__ import annotations

import numpy as np

from ddl_jax.data.synthetic.noise import _smooth_series
from ddl_jax.data.synthetic.scene import _UP, TubeScene, centreline, sdf, tube_frame
from ddl_jax.geometry import project

DEFAULT_OCCLUSION_TOL = 0.01  # relative depth tolerance


# --------------------------------------------------------------------------
# Camera model and path.
# --------------------------------------------------------------------------


def intrinsics(height: int, width: int, fov_deg: float = 100.0) -> np.ndarray:
  """Pinhole K (3, 3) in our pixel convention; fov_deg is the horizontal field of view."""
  f = 0.5 * width / np.tan(np.deg2rad(fov_deg) / 2.0)
  return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def fov_mask(height: int, width: int) -> np.ndarray:
  """Circular field-of-view mask (H, W) uint8, 255 inside (clips top and bottom a bit)."""
  y, x = np.mgrid[0:height, 0:width].astype(np.float64)
  rad = 0.525 * np.sqrt(height * width)
  inside = (x - (width - 1) / 2.0) ** 2 + (y - (height - 1) / 2.0) ** 2 <= rad * rad
  return np.where(inside, 255, 0).astype(np.uint8)


def _rot(axis: int, angle: float) -> np.ndarray:
  """Rotation matrix (3, 3) about a coordinate axis."""
  c, s = np.cos(angle), np.sin(angle)
  i, j = [(1, 2), (2, 0), (0, 1)][axis]
  r = np.eye(3)
  r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
  return r


def _look_rotation(forward: np.ndarray) -> np.ndarray:
  """World->camera rotation (3, 3) whose z axis is ``forward`` and y axis points to world +y."""
  z = forward / np.linalg.norm(forward)
  x = np.cross(_UP, z)
  x /= np.linalg.norm(x)
  return np.stack([x, np.cross(z, x), z])


def camera_path(
  scene: TubeScene,
  rng: np.random.Generator,
  frames: int,
  speed: float,
  u_start: float,
  clearance: float = 0.18,
):
  """Camera trajectory along the tube.

  Returns cam_from_world (N, 3, 4) float64 and the centre-line parameter of each
  camera centre (N,).  Speed, lateral offset and view direction jitter smoothly;
  a small white jitter is added to the rotation.
  """
  spd = speed * np.clip(
    1.0 + 0.55 * _smooth_series(rng, frames, 14.0) + 0.15 * rng.standard_normal(frames), 0.15, None
  )
  u_cam = u_start + np.concatenate([[0.0], np.cumsum(spd[:-1])])
  off = 0.2 * np.stack([_smooth_series(rng, frames, 20.0), _smooth_series(rng, frames, 20.0)], 1)
  yaw = np.deg2rad(22.0) * _smooth_series(rng, frames, 18.0) + np.deg2rad(
    0.4
  ) * rng.standard_normal(frames)
  pitch = np.deg2rad(18.0) * _smooth_series(rng, frames, 18.0) + np.deg2rad(
    0.4
  ) * rng.standard_normal(frames)
  roll = np.deg2rad(30.0) * _smooth_series(rng, frames, 30.0) + np.deg2rad(
    0.3
  ) * rng.standard_normal(frames)
  c, d1, _ = centreline(scene, u_cam)
  _, n1, n2 = tube_frame(d1)
  centres = c + off[:, :1] * n1 + off[:, 1:] * n2
  for _ in range(8):  # pull cameras that are too close to a wall towards the centre line
    g, _ = sdf(scene, centres, u_cam, iters=3)
    bad = g < clearance
    if not bad.any():
      break
    centres[bad] = c[bad] + 0.6 * (centres[bad] - c[bad])
  target, _, _ = centreline(scene, u_cam + 1.6)
  poses = np.zeros((frames, 3, 4))
  for k in range(frames):
    r = (
      _rot(2, roll[k])
      @ _rot(0, pitch[k])
      @ _rot(1, yaw[k])
      @ _look_rotation(target[k] - centres[k])
    )
    poses[k, :, :3] = r
    poses[k, :, 3] = -r @ centres[k]
  return poses, u_cam


def camera_rays(K: np.ndarray, pose: np.ndarray, pix: np.ndarray):
  """Pixels pix (N, 2) (x, y) -> origin (3,), unit world directions (N, 3), z of each unit ray (N,)."""
  d = np.linalg.solve(K, np.concatenate([pix, np.ones((len(pix), 1))], 1).T).T
  d /= np.linalg.norm(d, axis=1, keepdims=True)
  r, t = pose[:, :3], pose[:, 3]
  return -r.T @ t, d @ r, d[:, 2]


# --------------------------------------------------------------------------
# Geometry helpers shared by tracks and dense ground truth.
# --------------------------------------------------------------------------


def sample_bilinear(img: np.ndarray, xy: np.ndarray):
  """Bilinear lookup of img (H, W) at xy (N, 2).

  Returns values (N,) and ok (N,) bool: inside ``[0, W-1] x [0, H-1]`` and the
  neighbours with non-negligible weight (> 1e-6) non-zero (depth maps use 0 = no
  surface).
  """
  h, w = img.shape
  x, y = xy[:, 0], xy[:, 1]
  e = 1e-6
  ok = np.isfinite(x) & np.isfinite(y) & (x >= -e) & (y >= -e) & (x <= w - 1 + e) & (y <= h - 1 + e)
  x = np.clip(np.where(ok, x, 0), 0, w - 1)
  y = np.clip(np.where(ok, y, 0), 0, h - 1)
  x0 = np.clip(np.floor(x), 0, max(w - 2, 0)).astype(np.int64)
  y0 = np.clip(np.floor(y), 0, max(h - 2, 0)).astype(np.int64)
  fx, fy = x - x0, y - y0
  v00, v01 = img[y0, x0], img[y0, x0 + 1]
  v10, v11 = img[y0 + 1, x0], img[y0 + 1, x0 + 1]
  w00, w01, w10, w11 = (1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy
  tiny = 1e-6
  ok &= ((v00 > 0) | (w00 <= tiny)) & ((v01 > 0) | (w01 <= tiny))
  ok &= ((v10 > 0) | (w10 <= tiny)) & ((v11 > 0) | (w11 <= tiny))
  val = v00 * w00 + v01 * w01 + v10 * w10 + v11 * w11
  return val, ok


def visible_in(
  K: np.ndarray,
  pose: np.ndarray,
  depth: np.ndarray,
  mask: np.ndarray,
  xyz: np.ndarray,
  occlusion_tol: float = DEFAULT_OCCLUSION_TOL,
):
  """Occlusion-tested visibility of world points in one view.

  xyz (N, 3); depth (H, W) z depth (0 = none); mask (H, W) (non-zero inside).
  Returns xy (N, 2) projections (our convention) and visible (N,) bool: in front
  of the camera, inside the image and the mask (nearest pixel),
  ``|depth(xy) - z| <= occlusion_tol * z`` with bilinear depth, and (to reject
  points straddling an occluding edge) the nearest pixel's depth within
  ``3 * occlusion_tol * z``.
  """
  xy, z = project(K, pose, xyz)
  depth = np.asarray(depth, np.float64)
  d, ok = sample_bilinear(depth, xy)
  ok &= z > 1e-6
  ix = np.clip(np.rint(np.nan_to_num(xy[:, 0])), 0, mask.shape[1] - 1).astype(np.int64)
  iy = np.clip(np.rint(np.nan_to_num(xy[:, 1])), 0, mask.shape[0] - 1).astype(np.int64)
  ok &= mask[iy, ix] > 0
  az = np.abs(z)
  ok &= (np.abs(d - z) <= occlusion_tol * az) & (
    np.abs(depth[iy, ix] - z) <= 3.0 * occlusion_tol * az
  )
  return xy, ok
