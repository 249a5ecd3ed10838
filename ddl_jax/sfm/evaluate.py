"""Stage 6: statistics of a reconstruction (paper Tables 2 and 4), pose errors, exports.

Statistics: registered views / total, sparse points, mean track length (observations per
point, as COLMAP reports it), and the mean number of *distinct images* per point (COLMAP
may attach several observations from one image to a point, which inflates track length).
With ground truth (ground_truth.npz), the registered camera centres are aligned to the
true ones by a similarity (Umeyama); rotation error = angle of R_gt R_est_aligned^T (deg),
translation error = distance between aligned and true camera centres (ground-truth units).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ddl_jax.errors import SequenceError
from ddl_jax.sequences import load_image


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True):
  """Similarity (s, R (3,3), t (3,)) minimising sum |dst - (s R src + t)|^2; src, dst (N, 3)."""
  src = np.asarray(src, np.float64)
  dst = np.asarray(dst, np.float64)
  mu_s, mu_d = src.mean(0), dst.mean(0)
  xs, xd = src - mu_s, dst - mu_d
  cov = xd.T @ xs / len(src)
  u, d, vt = np.linalg.svd(cov)
  sign = np.eye(3)
  if np.linalg.det(u) * np.linalg.det(vt) < 0:
    sign[2, 2] = -1
  rot = u @ sign @ vt
  var_s = (xs**2).sum() / len(src)
  scale = float(np.trace(np.diag(d) @ sign) / var_s) if with_scale and var_s > 0 else 1.0
  return scale, rot, mu_d - scale * rot @ mu_s


def rotation_angle_deg(rot: np.ndarray) -> np.ndarray:
  """Angle (deg) of rotation matrices (..., 3, 3): atan2 of its sine (the antisymmetric
  part) and cosine (the trace), accurate near 0 and 180 deg, where arccos is not."""
  rot = np.asarray(rot)
  cos = (np.trace(rot, axis1=-2, axis2=-1) - 1.0) / 2.0
  axis = np.stack(
    [
      rot[..., 2, 1] - rot[..., 1, 2],
      rot[..., 0, 2] - rot[..., 2, 0],
      rot[..., 1, 0] - rot[..., 0, 1],
    ],
    axis=-1,
  )
  return np.degrees(np.arctan2(np.linalg.norm(axis, axis=-1) / 2.0, cos))


def camera_poses(rec) -> dict:
  """{image name: cam_from_world (3, 4)} of the registered images of a reconstruction."""
  out = {}
  for image_id in rec.reg_image_ids():
    img = rec.image(image_id)
    out[img.name] = np.asarray(img.cam_from_world().matrix(), np.float64)
  return out


def pose_errors(est: dict, gt_names, gt_cam_from_world: np.ndarray) -> dict:
  """Pose errors of estimated cameras vs ground truth after Umeyama alignment of centres.

  est {name: (3,4) cam_from_world}; gt_names (N,), gt_cam_from_world (N,3,4).
  Returns rotation_error_deg / translation_error (means), their medians, per-image arrays,
  the similarity scale, the translation error relative to the true trajectory's extent,
  and rotation_error_deg_rotation_aligned (rotations aligned by the best global rotation
  instead of the centres' similarity: with a near-straight trajectory the centres fix the
  roll about it poorly, which shows up as a constant rotation error). NaN when fewer
  than 3 cameras are registered.
  """
  gt = {str(n): np.asarray(p, np.float64) for n, p in zip(gt_names, gt_cam_from_world)}
  names = [n for n in est if n in gt]
  nan = float("nan")
  if len(names) < 3:
    return dict(
      rotation_error_deg=nan,
      translation_error=nan,
      rotation_error_deg_median=nan,
      rotation_error_deg_rotation_aligned=nan,
      translation_error_median=nan,
      translation_error_relative=nan,
      alignment_scale=nan,
      aligned_images=len(names),
    )

  def centre(p):
    return -p[:, :3].T @ p[:, 3]

  c_est = np.stack([centre(est[n]) for n in names])
  c_gt = np.stack([centre(gt[n]) for n in names])
  s, r, t = umeyama(c_est, c_gt)
  c_al = (s * (r @ c_est.T)).T + t
  terr = np.linalg.norm(c_al - c_gt, axis=1)
  r_est = np.stack([est[n][:, :3] for n in names])
  r_gt = np.stack([gt[n][:, :3] for n in names])
  # aligned camera rotation (world_gt -> cam) = R_est R^T  =>  error = R_gt (R_est R^T)^T
  rerr = rotation_angle_deg(r_gt @ r @ np.transpose(r_est, (0, 2, 1)))
  # alignment-robust variant: best global rotation W (R_est W ~ R_gt), projected to SO(3);
  # centre-only alignment leaves the rotation about a near-straight trajectory ill-posed
  u, _, vt = np.linalg.svd(np.sum(np.transpose(r_est, (0, 2, 1)) @ r_gt, axis=0))
  w_rot = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
  rerr_rot = rotation_angle_deg(r_gt @ np.transpose(r_est @ w_rot, (0, 2, 1)))
  all_gt_c = np.stack([centre(p) for p in gt.values()])
  extent = float(np.linalg.norm(all_gt_c - all_gt_c.mean(0), axis=1).max()) or 1.0
  return dict(
    rotation_error_deg=float(rerr.mean()),
    translation_error=float(terr.mean()),
    rotation_error_deg_median=float(np.median(rerr)),
    rotation_error_deg_rotation_aligned=float(rerr_rot.mean()),
    translation_error_median=float(np.median(terr)),
    translation_error_relative=float(terr.mean() / extent),
    alignment_scale=float(s),
    aligned_images=len(names),
    per_image=dict(names=names, rotation_error_deg=rerr.tolist(), translation_error=terr.tolist()),
  )


def reconstruction_stats(rec, total: int, ground_truth: dict | None = None) -> dict:
  """Paper-style statistics of a reconstruction (None = mapping failed).

  Keys: registered, total, points, track_length, distinct_images_per_track,
  mean_reprojection_error, observations; rotation_error_deg, translation_error (+ medians,
  relative error) when ground_truth (load_ground_truth dict) is given. Undefined values
  (mapping failed, fewer than 3 registered cameras) are None.
  """
  if rec is None:
    stats = dict(
      registered=0,
      total=int(total),
      points=0,
      track_length=0.0,
      distinct_images_per_track=0.0,
      mean_reprojection_error=None,
      observations=0,
    )
  else:
    lengths, distinct = [], []
    for p in rec.points3D.values():
      ids = [el.image_id for el in p.track.elements]
      lengths.append(len(ids))
      distinct.append(len(set(ids)))
    stats = dict(
      registered=int(rec.num_reg_images()),
      total=int(total),
      points=int(rec.num_points3D()),
      track_length=float(np.mean(lengths)) if lengths else 0.0,
      distinct_images_per_track=float(np.mean(distinct)) if distinct else 0.0,
      mean_reprojection_error=float(rec.compute_mean_reprojection_error()),
      observations=int(sum(lengths)),
    )
  if ground_truth is not None:
    est = {} if rec is None else camera_poses(rec)
    errs = pose_errors(est, ground_truth["names"], ground_truth["cam_from_world"])
    errs.pop("per_image", None)
    stats.update(errs)
  # undefined values (no model, < 3 registered cameras) are None, not NaN (strict JSON)
  return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in stats.items()}


def export_ply(rec, path) -> Path:
  """Binary little-endian PLY of the sparse points: x, y, z float32; red, green, blue uint8."""
  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  pts = list(rec.points3D.values()) if rec is not None else []
  xyz = np.array([p.xyz for p in pts], np.float32).reshape(-1, 3)
  rgb = np.array([p.color for p in pts], np.uint8).reshape(-1, 3)
  rec_dtype = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
  )
  arr = np.empty(len(pts), rec_dtype)
  arr["x"], arr["y"], arr["z"] = xyz.T
  arr["red"], arr["green"], arr["blue"] = rgb.T
  header = (
    "ply\nformat binary_little_endian 1.0\n"
    f"element vertex {len(pts)}\n"
    "property float x\nproperty float y\nproperty float z\n"
    "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
  )
  with open(path, "wb") as f:
    f.write(header.encode("ascii"))
    f.write(arr.tobytes())
  return path


def read_ply_xyz(path) -> np.ndarray:
  """Points (N, 3) float32 of a PLY written by export_ply."""
  data = Path(path).read_bytes()
  end = data.index(b"end_header\n") + len(b"end_header\n")
  n = int(
    [ln for ln in data[:end].decode().splitlines() if ln.startswith("element vertex")][0].split()[
      -1
    ]
  )
  dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
  arr = np.frombuffer(data[end : end + n * dt.itemsize], dt)
  return np.stack([arr["x"], arr["y"], arr["z"]], 1)


def save_reprojection_overlay(
  rec,
  seq_dir,
  image_name: str,
  out_png,
  scale: int | None = None,
  max_points: int = 1500,
  seed: int = 0,
) -> Path:
  """Picture of one registered frame: observed keypoints (green), reprojected 3D points (red),
  joined by yellow lines; count and mean reprojection error (over all observations) in the
  corner. At most `max_points` observations are drawn (random subset). Returns out_png.

  Coordinates drawn in our convention (COLMAP's minus 0.5). Small images are upscaled.
  """
  if rec is None:
    raise SequenceError("no reconstruction to draw")
  img = rec.find_image_with_name(image_name)
  if img is None or not img.has_pose:
    raise SequenceError(f"image {image_name} is not registered in the reconstruction")
  rgb = load_image(seq_dir, image_name)
  h, w = rgb.shape[:2]
  scale = scale or max(1, int(np.ceil(640 / max(h, w))))
  canvas = cv2.resize(
    cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), (w * scale, h * scale), interpolation=cv2.INTER_NEAREST
  )
  obs, prj = [], []
  for p2d in img.points2D:
    if not p2d.has_point3D():
      continue
    proj = img.project_point(rec.point3D(p2d.point3D_id).xyz)
    if proj is not None:
      obs.append(np.asarray(p2d.xy, np.float64).ravel())
      prj.append(np.asarray(proj, np.float64).ravel())
  obs, prj = np.array(obs).reshape(-1, 2), np.array(prj).reshape(-1, 2)
  errs = np.linalg.norm(obs - prj, axis=1)
  draw = np.arange(len(obs))
  if len(draw) > max_points:
    draw = np.sort(np.random.default_rng(seed).choice(len(obs), max_points, replace=False))
  for k in draw:
    # COLMAP x_c = ours + 0.5; our pixel centre x lands at (x + 0.5) * scale - 0.5 upscaled
    o = tuple(int(v) for v in np.rint(obs[k] * scale - 0.5))
    q = tuple(int(v) for v in np.rint(prj[k] * scale - 0.5))
    cv2.line(canvas, o, q, (0, 255, 255), 1)
    cv2.circle(canvas, o, 2, (0, 255, 0), -1)
    cv2.circle(canvas, q, 1, (0, 0, 255), -1)
  text = (
    f"{image_name}: {len(errs)} obs, reproj {errs.mean() if len(errs) else float('nan'):.2f}px"
    f" (green observed, red reprojected)"
  )
  cv2.rectangle(canvas, (0, 0), (min(canvas.shape[1], 8 * len(text)), 22), (0, 0, 0), -1)
  return _write_captioned(canvas, text, (5, 15), out_png)


def _write_captioned(canvas: np.ndarray, text: str, origin, out_png) -> Path:
  """Write `text` in white at `origin` (x, y) on the BGR `canvas`, save it as out_png."""
  cv2.putText(canvas, text, origin, cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
  out_png = Path(out_png)
  out_png.parent.mkdir(parents=True, exist_ok=True)
  cv2.imwrite(str(out_png), canvas)
  return out_png


def top_view_axes(points: np.ndarray, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Origin (3,) and axes (2, 3) of a reconstruction's top view.

  points (N, 3), centres (K, 3) camera centres in frame order. The axes are the two main
  directions of the points (with the cameras) about their median, the spread of a few far
  outliers left out; the first one points along the camera's way (first to last centre).
  """
  xyz = np.concatenate([np.asarray(points, np.float64).reshape(-1, 3), centres], 0)
  origin = np.median(xyz, axis=0)
  d = np.linalg.norm(xyz - origin, axis=1)
  core = xyz[d <= np.percentile(d, 98)] - origin
  if len(core) >= 2:  # (N, 3) with N >= 2: at least 2 right singular vectors
    axes = np.linalg.svd(core, full_matrices=False)[2][:2]
  else:
    axes = np.eye(3)[:2]
  if len(centres) > 1 and axes[0] @ (centres[-1] - centres[0]) < 0:
    axes = -axes  # a rotation by 180 degrees about the view direction: still a top view
  return origin, axes


def _view_transform(points, centres, size: tuple[int, int], margin: int = 24):
  """(to_pixels: 3D (M, 3) -> pixels (M, 2) of the top view fitted into size (W, H), axes)."""
  origin, axes = top_view_axes(points, centres)
  xyz = np.concatenate([np.asarray(points, np.float64).reshape(-1, 3), centres], 0)
  uv = (xyz - origin) @ axes.T
  lo = np.minimum(np.percentile(uv, 1, axis=0), uv[len(uv) - len(centres) :].min(0))
  hi = np.maximum(np.percentile(uv, 99, axis=0), uv[len(uv) - len(centres) :].max(0))
  w, h = size
  scale = min(
    (w - 2 * margin) / max(hi[0] - lo[0], 1e-9), (h - 2 * margin) / max(hi[1] - lo[1], 1e-9)
  )
  mid = (lo + hi) / 2

  def to_pixels(p):
    q = (np.asarray(p, np.float64).reshape(-1, 3) - origin) @ axes.T
    return np.stack([w / 2 + (q[:, 0] - mid[0]) * scale, h / 2 - (q[:, 1] - mid[1]) * scale], 1)

  return to_pixels, axes


def save_trajectory_view(rec, out_png, size: tuple[int, int] = (800, 600)) -> Path:
  """Top view of a reconstruction: its points in their colours, the registered cameras'
  centres joined in frame (name) order (red, the first one circled) with their viewing
  directions (blue). size: (W, H) px. Returns out_png."""
  if rec is None or not rec.num_reg_images():
    raise SequenceError("no reconstruction to draw")
  images = sorted((rec.image(i) for i in rec.reg_image_ids()), key=lambda im: im.name)
  poses = [im.cam_from_world() for im in images]
  centres = np.array([np.asarray(p.inverse().translation, np.float64) for p in poses])
  axes_z = np.array([np.asarray(p.rotation.matrix(), np.float64)[2] for p in poses])
  pts = list(rec.points3D.values())
  xyz = np.array([p.xyz for p in pts], np.float64).reshape(-1, 3)
  rgb = np.array([p.color for p in pts], np.uint8).reshape(-1, 3)
  to_px, axes = _view_transform(xyz, centres, size)
  w, h = size
  canvas = np.full((h, w, 3), 40, np.uint8)  # dark grey: bright and dark points both show
  uv = np.rint(to_px(xyz)).astype(np.int64)
  inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
  canvas[uv[inside, 1], uv[inside, 0]] = rgb[inside, ::-1]  # BGR
  c = to_px(centres)
  view = (axes_z @ axes.T) * [12.0, -12.0]  # 12 px for a view direction in the drawing plane
  for k in range(len(c)):
    a, b = (tuple(int(v) for v in np.rint(x)) for x in (c[k], c[k] + view[k]))
    cv2.line(canvas, a, b, (255, 200, 0), 1, cv2.LINE_AA)
  cv2.polylines(canvas, [np.rint(c).astype(np.int32).reshape(-1, 1, 2)], False, (60, 60, 255), 2)
  for k, p in enumerate(np.rint(c).astype(np.int64)):
    cv2.circle(canvas, (int(p[0]), int(p[1])), 6 if k == 0 else 2, (60, 60, 255), -1 if k else 2)
  text = f"top view: {len(c)} cameras (red, frame order; blue: view direction), {len(xyz)} points"
  return _write_captioned(canvas, text, (8, 16), out_png)
