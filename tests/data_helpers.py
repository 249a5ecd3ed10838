"""Tiny COLMAP sequence folders with known geometry, written with pycolmap, for data tests."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pycolmap


def rot_y(angle: float) -> np.ndarray:
  c, s = np.cos(angle), np.sin(angle)
  return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], np.float64)


def make_sequence(
  root,
  name: str = "seq",
  *,
  n_frames: int = 5,
  height: int = 64,
  width: int = 96,
  n_points: int = 80,
  seed: int = 0,
  fmt: str = "bin",
  mask: str | None = "circle",
  params=(70.0, 72.0, 48.0, 32.0),
  images=None,
  poses=None,
  points=None,
  track_prob: float = 0.85,
  image_names=None,
  legacy: bool = False,
) -> dict:
  """Write ``root/name`` (images/, sparse/0, optional mask.png) with known geometry.

  Returns a dict: dir, names, K (colmap fx, fy, cx, cy), poses (N, 3, 4), xyz (P, 3),
  point_ids (P,), tracks {point_id: set of frame indices}, images (N, H, W, 3), mask (H, W) 0/1.
  """
  rng = np.random.default_rng(seed)
  d = Path(root) / name
  (d / "images").mkdir(parents=True, exist_ok=True)
  (d / "sparse" / "0").mkdir(parents=True, exist_ok=True)
  names = image_names or [f"{k:08d}.png" for k in range(n_frames)]
  if poses is None:
    poses = np.stack(
      [
        np.concatenate([rot_y(0.02 * k), np.array([[-0.05 * k], [0.02 * k], [0.0]])], axis=1)
        for k in range(n_frames)
      ]
    )
  if points is None:
    z = rng.uniform(3.0, 6.0, n_points)
    x = rng.uniform(-0.9, 0.9, n_points) * z * width / (2 * params[0]) * 1.2
    y = rng.uniform(-0.9, 0.9, n_points) * z * height / (2 * params[1]) * 1.2
    points = np.stack([x, y, z], axis=1)
    points[0] = [0.0, 0.0, -1.0]  # behind every camera
    points[1] = [0.01, 0.01, 4.0]  # near the optical axis: visible everywhere
  if images is None:
    images = rng.integers(0, 256, size=(n_frames, height, width, 3), dtype=np.uint8)
  for k, n in enumerate(names):
    p = d / "images" / n
    p.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(p), cv2.cvtColor(images[k], cv2.COLOR_RGB2BGR))
  m = None
  if isinstance(mask, str) and mask == "circle":
    yy, xx = np.mgrid[:height, :width]
    m = (
      ((xx - width / 2 + 0.5) / (0.45 * width)) ** 2
      + ((yy - height / 2 + 0.5) / (0.45 * height)) ** 2
      <= 1.0
    ).astype(np.uint8)
  elif isinstance(mask, np.ndarray):
    m = mask.astype(np.uint8)
  if m is not None:
    cv2.imwrite(str(d / "mask.png"), m * 255)

  rec = pycolmap.Reconstruction()
  rec.add_camera_with_trivial_rig(
    pycolmap.Camera(camera_id=1, model="PINHOLE", width=width, height=height, params=list(params))
  )
  fx, fy, cx, cy = params
  tracks = {k: set() for k in range(len(points))}
  keypoints = [[] for _ in names]
  elements = {k: [] for k in range(len(points))}
  for p in range(len(points)):
    for k in range(len(names)):
      if p in (0, 1) or rng.uniform() < track_prob:
        pc = poses[k][:, :3] @ points[p] + poses[k][:, 3]
        uv = [fx * pc[0] / pc[2] + cx, fy * pc[1] / pc[2] + cy] if pc[2] > 0 else [1.0, 1.0]
        elements[p].append((k, len(keypoints[k])))
        keypoints[k].append(uv)
        tracks[p].add(k)
  for k, n in enumerate(names):
    kp = np.array(keypoints[k], np.float64).reshape(-1, 2)
    img = pycolmap.Image(name=n, keypoints=kp, camera_id=1, image_id=k + 1)
    rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(np.asarray(poses[k], np.float64)))
  point_ids = []
  for p in range(len(points)):
    tr = pycolmap.Track([pycolmap.TrackElement(k + 1, idx) for k, idx in elements[p]])
    point_ids.append(rec.add_point3D(np.asarray(points[p], np.float64), tr))
  out = d / "sparse" / "0"
  if fmt == "txt":
    rec.write_text(str(out))
  else:
    rec.write(str(out))
  if legacy:
    for f in os.listdir(out):
      if f.startswith(("rigs", "frames")):
        os.remove(out / f)
  tracks = {point_ids[p]: t for p, t in tracks.items()}
  return {
    "dir": d,
    "names": names,
    "K": np.array(params, np.float64),
    "poses": np.asarray(poses, np.float64),
    "xyz": np.asarray(points, np.float64),
    "point_ids": np.array(point_ids, np.int64),
    "tracks": tracks,
    "images": np.asarray(images),
    "mask": m,
  }


def expected_observations(
  gt: dict, height: int, width: int, mask=None, scale=(1.0, 1.0), offset=(0, 0)
):
  """Independent float64 pinhole projection: {(frame, point_id): (x, y)} in our convention.

  Processed-frame coordinates: colmap ``u = fx X / Z + cx`` -> ``u * s - offset`` -> ``- 0.5``.
  Kept when Z > 0, the rounded pixel is inside ``(height, width)`` and inside ``mask``.
  """
  fx, fy, cx, cy = gt["K"]
  out = {}
  for p, pid in enumerate(gt["point_ids"]):
    for k in gt["tracks"][int(pid)]:
      r, t = gt["poses"][k][:, :3], gt["poses"][k][:, 3]
      pc = r @ gt["xyz"][p] + t
      if pc[2] <= 1e-6:
        continue
      u = (fx * pc[0] / pc[2] + cx) * scale[0] - offset[0] - 0.5
      v = (fy * pc[1] / pc[2] + cy) * scale[1] - offset[1] - 0.5
      ix, iy = int(np.floor(u + 0.5)), int(np.floor(v + 0.5))
      if not (0 <= ix < width and 0 <= iy < height):
        continue
      if mask is not None and not mask[iy, ix]:
        continue
      out[(k, int(pid))] = (u, v)
  return out
