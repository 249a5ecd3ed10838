"""Sequences of textured planes (a room with boxes) with exact ground truth.

A pinhole camera moves slowly along a smooth path inside a closed room: floor, walls and
ceiling, with a few boxes standing on the floor, every rectangle textured with a photograph.
Frames are ray cast per pixel in numpy (ray-rectangle intersection, z-buffer, bilinear texture
lookup in a mip pyramid chosen from each sample's footprint, 2x2 supersampling), lit by one
directional light plus ambient light, and finished by the tube generator's camera model
(exposure with a slow random drift, mild blur, sensor noise).  Presets:

- ``slow``: about 2.5 cm of camera travel per frame at 2-7 m from the surfaces;
- ``planar``: one dominant distant wall (8-11 m), small parallax, no boxes;
- ``pause``: as ``slow``, but the camera stops for several frames (identical poses, so the
  frames differ only by noise and exposure), then moves again.

Textures come from the photographs of ``/usr/share/doc/opencv-doc/examples/data`` (Debian's
``opencv-doc``) and scikit-image's data files when either is installed, or from a folder given
with ``textures=``; with none, procedural textures are used and meta.json says so.  Files
reserved for independent evaluation are never used (`planes_textures.RESERVED_PREFIXES`).

The output folder has the layout of :func:`ddl_jax.data.synthetic.generate_sequence`
(docs/CONVENTIONS.md) without ``mask.png`` (every pixel sees a surface)::

    SEQ/images/{:08d}.png  depth/{:08d}.npy  ground_truth.npz  meta.json  sparse/0/*.bin

Units are metres; world axes x right, y down, z forward (a camera with the identity rotation
looks along +z with its y axis down).  The geometry and camera paths are in
``planes_scene``, the textures in ``planes_textures``.

Usage::

    python -m ddl_jax.data.synthetic.planes OUT --seed 0 --preset slow --frames 40
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import tempfile
import zipfile
from typing import Sequence

import cv2
import numpy as np

from ddl_jax.data.synthetic.camera import DEFAULT_OCCLUSION_TOL, intrinsics
from ddl_jax.data.synthetic.planes_scene import (
  PlaneScene,
  cast_rays,
  planes_camera_path,
  room_and_boxes,
  smooth_wave,
)
from ddl_jax.data.synthetic.planes_textures import load_textures
from ddl_jax.data.synthetic.render import exposure_gain, finish_image
from ddl_jax.data.synthetic.sparse import sample_surface_points, write_colmap_model

FORMAT_VERSION = 1
MIN_SIZE = 32
PRESETS = ("slow", "planar", "pause")
_SUPERSAMPLE = 2
_GAMMA = 1.8  # photo values -> linear radiance; finish_image applies the inverse


def _pyramid(img: np.ndarray) -> list:
  lin = (img.astype(np.float32) / 255.0) ** _GAMMA
  levels = [lin]
  while min(levels[-1].shape[:2]) >= 32 and len(levels) < 7:
    levels.append(cv2.pyrDown(levels[-1]))
  return levels


def build_planes_scene(seed: int, preset: str, frames: int, textures="auto"):
  """(PlaneScene, cam_from_world (N, 3, 4), texture provenance); independent of image size."""
  rng = np.random.default_rng([seed, 10])
  rects, room = room_and_boxes(rng, preset == "planar")
  q = len(rects)
  imgs, info = load_textures(textures, np.random.default_rng([seed, 11]), q)
  origin, axes = np.array([r[0] for r in rects]), np.array([r[1] for r in rects])
  size = np.array([r[2] for r in rects])
  tex_hw = np.array([im.shape[:2] for im in imgs], float)
  tex_wh = tex_hw[:, ::-1]
  # metres per texel: one photo covers a face (no seam) unless that makes texels over 2 cm;
  # then the mirror-tiled photo is centred where the face is nearest the start of the path
  texel = np.clip(np.max(size / tex_wh, axis=1) * rng.uniform(1.0, 1.25, q), 0.005, 0.02)
  span = size / texel[:, None]
  near = np.clip(np.einsum("qki,qi->qk", axes, -origin), 0.0, size)
  offset = np.where(
    span <= tex_wh, rng.random((q, 2)) * (tex_wh - span), tex_wh / 2 - near / texel[:, None]
  )
  light = np.array([rng.uniform(-0.5, 0.5), -1.0, rng.uniform(-0.8, -0.2)])
  light /= np.linalg.norm(light)
  normal = np.array([r[3] for r in rects])
  lam = 0.35 + 0.65 * np.clip(normal @ light, 0.0, None)
  scene = PlaneScene(
    origin=origin,
    axes=axes,
    size=size,
    normal=normal,
    texture=np.arange(q),
    texel=texel,
    offset=offset,
    shade=lam[:, None] * rng.uniform(0.85, 1.15, (q, 3)),
    pyramids=[_pyramid(im) for im in imgs],
  )
  poses = planes_camera_path(np.random.default_rng([seed, 12]), preset, frames, room)
  return scene, poses, info


# --------------------------------------------------------------------------
# Rendering.
# --------------------------------------------------------------------------


def _reflect(i: np.ndarray, n: int) -> np.ndarray:
  period = 2 * (n - 1)
  i = np.mod(i, period)
  return np.where(i >= n, period - i, i)


def _bilinear(tex: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
  """Mirror-tiled bilinear lookup of tex (h, w, 3) at texel coordinates x, y (M,) -> (M, 3)."""
  h, w = tex.shape[:2]
  x0, y0 = np.floor(x), np.floor(y)
  fx, fy = (x - x0)[:, None], (y - y0)[:, None]
  xa, xb = _reflect(x0.astype(np.int64), w), _reflect(x0.astype(np.int64) + 1, w)
  ya, yb = _reflect(y0.astype(np.int64), h), _reflect(y0.astype(np.int64) + 1, h)
  top = tex[ya, xa] * (1 - fx) + tex[ya, xb] * fx
  return top * (1 - fy) + (tex[yb, xa] * (1 - fx) + tex[yb, xb] * fx) * fy


def _rays(K, pose, pix):
  """Camera centre (3,) and world directions (N, 3) with unit camera z (t = z depth)."""
  d = np.concatenate([(pix - K[:2, 2]) / K[[0, 1], [0, 1]], np.ones((len(pix), 1))], 1)
  return -pose[:, :3].T @ pose[:, 3], d @ pose[:, :3]


def render_planes_frame(scene: PlaneScene, K, pose, height: int, width: int):
  """Linear radiance (H, W, 3) float32 (2x2 supersampled) and z depth at pixel centres (H, W)."""
  ys, xs = np.mgrid[0:height, 0:width]
  origin, dirs = _rays(K, pose, np.stack([xs.ravel(), ys.ravel()], 1).astype(float))
  depth = cast_rays(scene, origin, dirs)[0].reshape(height, width)
  ss = _SUPERSAMPLE
  off = 0.5 / ss - 0.5  # sub-sample centres of pixel 0: -0.25, 0.25 for ss = 2
  ys, xs = np.mgrid[0 : height * ss, 0 : width * ss] / ss
  pix = np.stack([xs.ravel() + off, ys.ravel() + off], 1)
  _, dirs = _rays(K, pose, pix)
  t, q = cast_rays(scene, origin, dirs)
  rad = np.zeros((len(pix), 3), np.float32)
  ok = q >= 0
  t, qq, d = t[ok], q[ok], dirs[ok]
  rel = origin + t[:, None] * d - scene.origin[qq]
  ab = np.einsum("mi,mki->mk", rel, scene.axes[qq])
  uv = (ab / scene.texel[qq, None] + scene.offset[qq]) - 0.5
  cos = np.abs(np.einsum("mi,mi->m", d, scene.normal[qq])) / np.linalg.norm(d, axis=1)
  # sample footprint: geometric mean of its short and long axes on the face (metres)
  foot = t * np.linalg.norm(d, axis=1) / (K[0, 0] * ss) / np.sqrt(np.maximum(cos, 0.01))
  level = np.floor(np.log2(np.maximum(foot / scene.texel[qq], 1.0)) + 0.5).astype(np.int64)
  tid = scene.texture[qq]
  col = np.zeros((len(t), 3), np.float32)
  for k in np.unique(tid):
    pyr = scene.pyramids[k]
    for lev in np.unique(level[tid == k]):
      m = (tid == k) & (level == lev)
      lv = min(int(lev), len(pyr) - 1)
      c = (uv[m] + 0.5) / 2.0**lv - 0.5
      col[m] = _bilinear(pyr[lv], c[:, 0], c[:, 1])
  rad[ok] = col * scene.shade[qq]
  rad = rad.reshape(height * ss, width * ss, 3)
  rad = cv2.resize(rad, (width, height), interpolation=cv2.INTER_AREA)
  return rad.astype(np.float32), np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)


# --------------------------------------------------------------------------
# Sequence folder.
# --------------------------------------------------------------------------


def _save_npz(path: pathlib.Path, **arrays) -> None:
  """np.savez with fixed zip timestamps (same arrays -> identical bytes)."""
  with zipfile.ZipFile(path, "w") as zf:
    for key, val in arrays.items():
      with zf.open(zipfile.ZipInfo(key + ".npy", date_time=(1980, 1, 1, 0, 0, 0)), "w") as f:
        np.lib.format.write_array(f, np.asanyarray(val), allow_pickle=False)


def _check_args(seed, preset, frames, height, width, num_points, fov_deg):
  if int(seed) != seed or seed < 0:
    raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
  if preset not in PRESETS:
    raise ValueError(f"preset must be one of {PRESETS}, got {preset!r}")
  low = 8 if preset == "pause" else 2
  if int(frames) != frames or frames < low:
    raise ValueError(f"frames must be an integer >= {low} for preset {preset!r}, got {frames!r}")
  for name, v in (("height", height), ("width", width)):
    if int(v) != v or v < MIN_SIZE:
      raise ValueError(f"{name} must be an integer >= {MIN_SIZE}, got {v!r}")
  if int(num_points) != num_points or num_points < 0:
    raise ValueError(f"num_points must be an integer >= 0, got {num_points!r}")
  if not 20.0 <= float(fov_deg) <= 120.0:
    raise ValueError(f"fov_deg must be in [20, 120], got {fov_deg!r}")


def generate_planes_sequence(
  out_dir,
  seed: int,
  preset: str = "slow",
  frames: int = 40,
  height: int = 240,
  width: int = 320,
  textures="auto",
  num_points: int = 3000,
  fov_deg: float = 60.0,
  overwrite: bool = False,
) -> pathlib.Path:
  """Render a textured-planes sequence into ``out_dir`` (layout: module docstring).

  preset: "slow", "planar" or "pause".  textures: "auto", "procedural" or a photo folder.
  Same arguments (and photo files) -> identical bytes.  Writes into a temporary sibling
  folder renamed at the end; refuses a non-empty ``out_dir`` unless overwrite.
  """
  _check_args(seed, preset, frames, height, width, num_points, fov_deg)
  out_dir = pathlib.Path(out_dir)
  if out_dir.exists() and (not out_dir.is_dir() or (any(out_dir.iterdir()) and not overwrite)):
    raise FileExistsError(f"output {out_dir} exists and is not an empty folder (use overwrite)")
  out_dir.parent.mkdir(parents=True, exist_ok=True)
  tmp = pathlib.Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent))
  try:
    args = (int(seed), preset, int(frames), int(height), int(width), textures)
    _write_sequence(tmp, *args, int(num_points), float(fov_deg))
    if out_dir.exists():
      shutil.rmtree(out_dir)
    os.replace(tmp, out_dir)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  return out_dir


def _write_sequence(root, seed, preset, frames, height, width, textures, num_points, fov_deg):
  scene, poses, tex_info = build_planes_scene(seed, preset, frames, textures)
  K = intrinsics(height, width, fov_deg)
  mask = np.full((height, width), 255, np.uint8)
  yy, xx = np.mgrid[0:height, 0:width]
  r2 = ((xx - K[0, 2]) ** 2 + (yy - K[1, 2]) ** 2) / (K[0, 2] ** 2 + K[1, 2] ** 2)
  vig = (1.0 - 0.15 * r2).astype(np.float32)
  drift = 0.12 * smooth_wave(
    np.random.default_rng([seed, 13]), np.arange(frames, dtype=float), 20.0
  )
  names = [f"{k:08d}.png" for k in range(frames)]
  (root / "images").mkdir()
  (root / "depth").mkdir()
  depths, images, gain = [], [], None
  for k in range(frames):
    radiance, depth = render_planes_frame(scene, K, poses[k], height, width)
    target = exposure_gain(radiance, mask)
    gain = target if gain is None else float(np.exp(0.6 * np.log(gain) + 0.4 * np.log(target)))
    img = finish_image(
      radiance, gain * np.exp(drift[k]), vig, mask, np.random.default_rng([seed, 1, k])
    )
    cv2.imwrite(str(root / "images" / names[k]), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    np.save(root / "depth" / f"{k:08d}.npy", depth)
    depths.append(depth)
    images.append(img)
  prng = np.random.default_rng([seed, 2])
  xyz, src, pix, vis, xy = sample_surface_points(
    prng, K, poses, depths, [mask] * frames, num_points, DEFAULT_OCCLUSION_TOL
  )
  colors = np.stack([images[f][y, x] for f, (x, y) in zip(src, pix)]) if len(src) else None
  colors = np.zeros((0, 3), np.uint8) if colors is None else colors
  write_colmap_model(root / "sparse" / "0", K, poses, height, width, names, xyz, colors, vis, xy)
  _save_npz(root / "ground_truth.npz", K=K, cam_from_world=poses, names=np.array(names))
  meta = {
    "format_version": FORMAT_VERSION,
    "generator": "ddl_jax.data.synthetic.planes",
    "preset": preset,
    "seed": seed,
    "frames": frames,
    "height": height,
    "width": width,
    "fov_deg": fov_deg,
    "num_points": int(len(xyz)),
    "num_points_requested": num_points,
    "occlusion_tol": DEFAULT_OCCLUSION_TOL,
    "textures": tex_info,
    "depth": "float32 camera z at pixel centres (every pixel sees a surface)",
    "pixel_convention": "integer (x, y) = pixel centre; COLMAP xy = ours + 0.5",
    "units": "metres",
  }
  (root / "meta.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")


def main(argv: Sequence[str] | None = None) -> int:
  """CLI entry point; returns the exit status (2 for bad arguments)."""
  p = argparse.ArgumentParser(
    prog="python -m ddl_jax.data.synthetic.planes", description=__doc__.split("\n\n")[0]
  )
  p.add_argument("out_dir", metavar="OUT", help="output sequence folder")
  p.add_argument("--seed", type=int, required=True)
  p.add_argument("--preset", default="slow", choices=PRESETS)
  p.add_argument("--frames", type=int, default=40)
  p.add_argument("--height", type=int, default=240)
  p.add_argument("--width", type=int, default=320)
  p.add_argument("--textures", default="auto", help="'auto', 'procedural' or a photo folder")
  p.add_argument("--num-points", type=int, default=3000)
  p.add_argument("--fov-deg", type=float, default=60.0, help="horizontal field of view")
  p.add_argument("--overwrite", action="store_true", help="replace a non-empty OUT")
  a = p.parse_args(argv)
  try:
    out = generate_planes_sequence(**vars(a))
  except (ValueError, FileExistsError) as e:
    p.error(str(e))
  print(f"wrote {out}")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
