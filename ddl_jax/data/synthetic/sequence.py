"""Writing, loading and previewing synthetic sequences; the `python -m ddl_jax.data.synthetic` CLI."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import shutil
import tempfile
from typing import Sequence

import cv2
import numpy as np

from ddl_jax.data.synthetic.camera import (
  DEFAULT_OCCLUSION_TOL,
  camera_path,
  fov_mask,
  intrinsics,
  visible_in,
)
from ddl_jax.data.synthetic.domain import DOMAINS, Appearance, get_domain
from ddl_jax.data.synthetic.render import exposure_gain, finish_image, render_frame, vignette
from ddl_jax.data.synthetic.scene import make_scene
from ddl_jax.data.synthetic.sparse import add_sfm_noise, sample_surface_points, write_colmap_model
from ddl_jax.errors import SequenceError
from ddl_jax.geometry import backproject
from ddl_jax.sequences import (
  SPARSE_DIR,
  load_ground_truth,
  load_image,
  natural_sort_key,
  read_mask,
  read_sparse_model,
)

FORMAT_VERSION = 1
MIN_SIZE = 32


# --------------------------------------------------------------------------
# Sequence generation.
# --------------------------------------------------------------------------


def _check_args(
  seed, frames, height, width, texture_scarcity, num_points, fov_deg, speed, occlusion_tol
):
  """Raise ValueError with a clear message for invalid generator arguments."""
  if int(seed) != seed or seed < 0:
    raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
  if int(frames) != frames or frames < 2:
    raise ValueError(f"frames must be an integer >= 2, got {frames!r}")
  for name, v in (("height", height), ("width", width)):
    if int(v) != v or v < MIN_SIZE:
      raise ValueError(f"{name} must be an integer >= {MIN_SIZE}, got {v!r}")
  if not 0.0 <= float(texture_scarcity) <= 1.0:
    raise ValueError(f"texture_scarcity must be in [0, 1], got {texture_scarcity!r}")
  if int(num_points) != num_points or num_points < 0:
    raise ValueError(f"num_points must be an integer >= 0, got {num_points!r}")
  if not 20.0 <= float(fov_deg) <= 150.0:
    raise ValueError(f"fov_deg must be in [20, 150], got {fov_deg!r}")
  if not 0.0 < float(speed) <= 0.5:
    raise ValueError(f"speed must be in (0, 0.5] radius units per frame, got {speed!r}")
  if not 0.0 < float(occlusion_tol) < 0.5:
    raise ValueError(f"occlusion_tol must be in (0, 0.5) (relative depth), got {occlusion_tol!r}")


def _prepare_out_dir(out_dir: pathlib.Path, overwrite: bool) -> None:
  """Refuse to clobber an existing non-empty folder unless overwrite."""
  if out_dir.exists():
    if not out_dir.is_dir():
      raise FileExistsError(f"output path {out_dir} exists and is not a directory")
    if any(out_dir.iterdir()) and not overwrite:
      raise FileExistsError(
        f"output directory {out_dir} exists and is not empty "
        "(pass overwrite=True / --overwrite to replace it)"
      )


def generate_sequence(
  out_dir,
  seed: int,
  frames: int = 60,
  height: int = 256,
  width: int = 320,
  texture_scarcity: float = 0.7,
  num_points: int = 3000,
  sfm_noise: bool = False,
  fov_deg: float | None = None,
  speed: float | None = None,
  occlusion_tol: float = DEFAULT_OCCLUSION_TOL,
  overwrite: bool = False,
  progress: bool = False,
  domain: str = "default",
  appearance: Appearance | None = None,
) -> pathlib.Path:
  """Render a synthetic endoscopy sequence into ``out_dir`` (layout: module docstring).

  seed: scene/path/noise seed (same seed + arguments -> identical bytes).
  texture_scarcity: 0 = clearly textured tissue, 1 = almost uniform albedo.
  num_points: 3D points in ``sparse/0`` (each seen by >= 2 frames, occlusion tested
  with ``occlusion_tol``, a relative depth tolerance).
  sfm_noise: jitter points (1% of scene depth), perturb poses (0.25 deg, 0.01),
  add ~2% outlier points with wrong tracks; ``ground_truth.npz`` keeps the truth.
  speed: mean camera advance per frame in tube radii; fov_deg: horizontal field of view.
  domain: a name of `domain.DOMAINS` (its appearance, field of view and speed; `fov_deg`,
  `speed` and `appearance` given here win over it).
  Writes to a temporary sibling folder and renames it at the end.  Returns the path.
  """
  dom = get_domain(domain)
  fov_deg = dom.fov_deg if fov_deg is None else fov_deg
  speed = dom.speed if speed is None else speed
  appearance = dom.appearance if appearance is None else appearance
  _check_args(
    seed, frames, height, width, texture_scarcity, num_points, fov_deg, speed, occlusion_tol
  )
  frames, height, width, num_points = int(frames), int(height), int(width), int(num_points)
  out_dir = pathlib.Path(out_dir)
  _prepare_out_dir(out_dir, overwrite)
  out_dir.parent.mkdir(parents=True, exist_ok=True)
  tmp = pathlib.Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent))
  try:
    _generate_into(
      tmp,
      int(seed),
      frames,
      height,
      width,
      float(texture_scarcity),
      num_points,
      bool(sfm_noise),
      float(fov_deg),
      float(speed),
      float(occlusion_tol),
      progress,
      domain,
      appearance,
    )
    if out_dir.exists():
      shutil.rmtree(out_dir)
    os.replace(tmp, out_dir)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  return out_dir


def build_scene(
  seed: int,
  frames: int,
  texture_scarcity: float = 0.7,
  speed: float = 0.05,
  appearance: Appearance | None = None,
):
  """The scene and true trajectory of a sequence: (TubeScene, cam_from_world (N, 3, 4), u (N,)).

  Deterministic in its arguments (independent of the image size and of `appearance`).
  """
  rng = np.random.default_rng([seed, 0])
  u_start = 2.0
  scene = make_scene(rng, u_start + speed * frames * 1.6 + 14.0, texture_scarcity)
  if appearance is not None:
    scene = dataclasses.replace(scene, appearance=appearance)
  poses, u_cam = camera_path(scene, rng, frames, speed, u_start)
  return scene, poses, u_cam


def _generate_into(
  root: pathlib.Path,
  seed,
  frames,
  height,
  width,
  texture_scarcity,
  num_points,
  sfm_noise,
  fov_deg,
  speed,
  occlusion_tol,
  progress,
  domain,
  appearance,
) -> None:
  """Do the work of generate_sequence inside ``root`` (an empty folder)."""
  scene, poses, u_cam = build_scene(seed, frames, texture_scarcity, speed, appearance)
  K = intrinsics(height, width, fov_deg)
  mask = fov_mask(height, width)
  vig = vignette(height, width)
  names = [f"{k:08d}.png" for k in range(frames)]
  (root / "images").mkdir()
  (root / "depth").mkdir()
  cv2.imwrite(str(root / "mask.png"), mask)
  depths, images, gain = [], [], None
  it = range(frames)
  if progress:
    from tqdm import tqdm

    it = tqdm(it, desc="rendering", unit="frame")
  for k in it:
    radiance, depth = render_frame(scene, K, poses[k], mask, float(u_cam[k]))
    target = exposure_gain(radiance, mask)
    gain = target if gain is None else float(np.exp(0.6 * np.log(gain) + 0.4 * np.log(target)))
    img = finish_image(radiance, gain, vig, mask, np.random.default_rng([seed, 1, k]))
    cv2.imwrite(str(root / "images" / names[k]), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    np.save(root / "depth" / f"{k:08d}.npy", depth)
    depths.append(depth)
    images.append(img)
  masks = [mask] * frames
  prng = np.random.default_rng([seed, 2])
  xyz, src, pix, vis, xy = sample_surface_points(
    prng, K, poses, depths, masks, num_points, occlusion_tol
  )
  colors = (
    np.stack([images[f][y, x] for f, (x, y) in zip(src, pix)])
    if len(src)
    else np.zeros((0, 3), np.uint8)
  )
  model_poses, outliers = poses, np.zeros(0, np.int64)
  if sfm_noise and len(xyz):
    xyz, model_poses, vis, xy, outliers = add_sfm_noise(
      np.random.default_rng([seed, 3]), xyz, poses, vis, xy, mask
    )
    colors = np.concatenate([colors, np.full((len(outliers), 3), 128, np.uint8)])
  write_colmap_model(
    root / "sparse" / "0", K, model_poses, height, width, names, xyz, colors, vis, xy
  )
  np.savez(root / "ground_truth.npz", K=K, cam_from_world=poses, names=np.array(names))
  meta = {
    "format_version": FORMAT_VERSION,
    "generator": "ddl_jax.data.synthetic",
    "seed": seed,
    "frames": frames,
    "height": height,
    "width": width,
    "texture_scarcity": texture_scarcity,
    "num_points": int(len(xyz) - len(outliers)),
    "num_points_requested": num_points,
    "sfm_noise": sfm_noise,
    "outlier_point3D_ids": [int(i + 1) for i in outliers],
    "fov_deg": fov_deg,
    "speed": speed,
    "occlusion_tol": occlusion_tol,
    "domain": domain,
    "appearance": appearance.to_dict(),
    "depth": "float32 camera z, 0 outside mask.png or where no surface",
    "pixel_convention": "integer (x, y) = pixel centre; COLMAP xy = ours + 0.5",
    "units": "mean tube radius = 1",
  }
  (root / "meta.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")


# --------------------------------------------------------------------------
# Dense ground truth (ground_truth.npz is read by ddl_jax.sequences.load_ground_truth).
# --------------------------------------------------------------------------


def _load_depth_mask(seq_dir: pathlib.Path, name: str):
  """Depth (H, W) float32 and mask (H, W) uint8 0/1 (all 1 when mask.png is absent) of a frame."""
  path = seq_dir / "depth" / (pathlib.Path(name).stem + ".npy")
  try:
    depth = np.load(path)
  except (OSError, ValueError) as exc:
    raise SequenceError(f"cannot read depth map {path}: {exc}") from exc
  mask = read_mask(seq_dir, depth.shape)
  return depth, (np.ones(depth.shape, np.uint8) if mask is None else mask)


def dense_correspondences(seq_dir, i: int, j: int, occlusion_tol: float = DEFAULT_OCCLUSION_TOL):
  """Where every pixel of frame i lands in frame j.

  Back-projects pixel centres of frame i with its depth, projects into frame j.
  Returns points_j (H, W, 2) float32 (x, y) in frame j (-1 where not valid) and
  valid (H, W) bool: depth_i > 0, inside mask_i, in front of camera j, inside
  frame j and its mask, and bilinear depth_j at the projection agrees with the
  projected z within ``occlusion_tol * z`` (so points hidden in j are invalid).
  """
  seq_dir = pathlib.Path(seq_dir)
  gt = load_ground_truth(seq_dir, required=True)
  n = len(gt["names"])
  if not (0 <= i < n and 0 <= j < n):
    raise IndexError(f"frame indices must be in [0, {n}), got i={i}, j={j}")
  K, poses = gt["K"], gt["cam_from_world"]
  depth_i, mask_i = _load_depth_mask(seq_dir, gt["names"][i])
  depth_j, mask_j = _load_depth_mask(seq_dir, gt["names"][j])
  h, w = depth_i.shape
  ys, xs = np.mgrid[0:h, 0:w]
  pix = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
  z = depth_i.ravel().astype(np.float64)
  src_ok = (z > 0) & (mask_i.ravel() > 0)
  xyz = backproject(K, poses[i], pix, z)
  xy, vis = visible_in(K, poses[j], depth_j, mask_j, xyz, occlusion_tol)
  valid = (src_ok & vis).reshape(h, w)
  pts = np.where(valid.reshape(-1, 1), xy, -1.0).reshape(h, w, 2).astype(np.float32)
  return pts, valid


# --------------------------------------------------------------------------
# Preview.
# --------------------------------------------------------------------------


def save_preview(
  seq_dir,
  out_png,
  i: int = 0,
  j: int | None = None,
  num_matches: int = 30,
  seed: int = 0,
  scale: int = 2,
) -> pathlib.Path:
  """Two frames side by side with lines between COLMAP-model correspondences.

  Uses the points of ``sparse/0`` observed in both frames (their 2D observations
  minus 0.5).  j defaults to i + 10 (clipped).  Returns out_png's path.
  """
  seq_dir, out_png = pathlib.Path(seq_dir), pathlib.Path(out_png)
  rec = read_sparse_model(seq_dir / SPARSE_DIR)
  by_name = {img.name: img for img in rec.images.values()}
  names = sorted(by_name, key=natural_sort_key)
  j = min(i + 10, len(names) - 1) if j is None else j
  ia, ib = by_name[names[i]], by_name[names[j]]
  obs_b = {p.point3D_id: p.xy for p in ib.points2D if p.has_point3D()}
  pairs = [
    (p.xy - 0.5, obs_b[p.point3D_id] - 0.5)
    for p in ia.points2D
    if p.has_point3D() and p.point3D_id in obs_b
  ]
  rng = np.random.default_rng(seed)
  if len(pairs) > num_matches:
    pairs = [pairs[k] for k in np.sort(rng.choice(len(pairs), num_matches, replace=False))]
  a, b = (cv2.cvtColor(load_image(seq_dir, n), cv2.COLOR_RGB2BGR) for n in (names[i], names[j]))
  h, w = a.shape[:2]
  canvas = cv2.resize(
    np.concatenate([a, b], 1), (2 * w * scale, h * scale), interpolation=cv2.INTER_CUBIC
  )
  sh = 4  # fixed-point bits for sub-pixel drawing

  def to_px(xy, off):
    return tuple(
      int(round(((v + 0.5) * scale - 0.5 + o) * (1 << sh))) for v, o in zip(xy, (off, 0))
    )

  lines = canvas.copy()
  for k, (pa, pb) in enumerate(pairs):
    hue = int(180 * k / max(len(pairs), 1))
    col = cv2.cvtColor(np.uint8([[[hue, 230, 255]]]), cv2.COLOR_HSV2BGR)[0, 0].tolist()
    qa, qb = to_px(pa, 0), to_px(pb, w * scale)
    cv2.line(lines, qa, qb, col, 1, cv2.LINE_AA, sh)
    for q in (qa, qb):
      cv2.circle(canvas, q, 4 << sh, col, 2, cv2.LINE_AA, sh)
  canvas = cv2.addWeighted(canvas, 0.45, np.maximum(lines, canvas), 0.55, 0.0)
  for text, x0 in ((f"frame {i}", 8), (f"frame {j}", w * scale + 8)):
    cv2.putText(
      canvas, text, (x0, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA
    )
  out_png.parent.mkdir(parents=True, exist_ok=True)
  cv2.imwrite(str(out_png), canvas)
  return out_png


# --------------------------------------------------------------------------
# CLI.
# --------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(
    prog="python -m ddl_jax.data.synthetic",
    description="Synthetic endoscopy sequences with exact ground truth.",
  )
  p.add_argument("--out", required=True, help="output sequence folder")
  p.add_argument("--seed", type=int, required=True)
  p.add_argument("--frames", type=int, default=60)
  p.add_argument("--height", type=int, default=256)
  p.add_argument("--width", type=int, default=320)
  p.add_argument(
    "--texture-scarcity", type=float, default=0.7, help="0 = textured, 1 = almost uniform"
  )
  p.add_argument("--num-points", type=int, default=3000)
  p.add_argument("--sfm-noise", action="store_true", help="add SfM-like noise to sparse/0")
  p.add_argument(
    "--domain",
    default="default",
    choices=sorted(DOMAINS),
    help="appearance, field of view and speed (ddl_jax.data.synthetic.domain); 'stained': a "
    "domain the shipped model never saw",
  )
  p.add_argument("--fov-deg", type=float, help="horizontal field of view (default: the domain's)")
  p.add_argument("--speed", type=float, help="mean advance per frame in tube radii (the domain's)")
  p.add_argument("--overwrite", action="store_true", help="replace a non-empty --out")
  p.add_argument("--preview", metavar="PNG", help="also write a two-frame correspondence preview")
  return p


def main(argv: Sequence[str] | None = None) -> int:
  """CLI entry point; returns the exit status (2 for bad arguments)."""
  parser = _parser()
  args = parser.parse_args(argv)
  try:
    out = generate_sequence(
      args.out,
      args.seed,
      frames=args.frames,
      height=args.height,
      width=args.width,
      texture_scarcity=args.texture_scarcity,
      num_points=args.num_points,
      sfm_noise=args.sfm_noise,
      fov_deg=args.fov_deg,
      speed=args.speed,
      overwrite=args.overwrite,
      progress=True,
      domain=args.domain,
    )
  except (ValueError, FileExistsError) as e:
    parser.error(str(e))
  print(f"wrote {out}")
  if args.preview:
    print(f"wrote {save_preview(out, args.preview)}")
  return 0
