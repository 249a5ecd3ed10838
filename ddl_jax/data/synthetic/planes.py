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
looks along +z with its y axis down).

Usage::

    python -m ddl_jax.data.synthetic.planes OUT --seed 0 --preset slow --frames 40
"""

from __future__ import annotations

import argparse
import dataclasses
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
from ddl_jax.data.synthetic.planes_textures import load_textures
from ddl_jax.data.synthetic.render import exposure_gain, finish_image
from ddl_jax.data.synthetic.sparse import sample_surface_points, write_colmap_model

FORMAT_VERSION = 1
MIN_SIZE = 32
PRESETS = ("slow", "planar", "pause")
_SUPERSAMPLE = 2
_GAMMA = 1.8  # photo values -> linear radiance; finish_image applies the inverse


# --------------------------------------------------------------------------
# Scene: textured rectangles.
# --------------------------------------------------------------------------


@dataclasses.dataclass
class PlaneScene:
  """Q textured rectangles ``origin + a axes[0] + b axes[1]``, 0 <= (a, b) <= size (metres)."""

  origin: np.ndarray  # (Q, 3)
  axes: np.ndarray  # (Q, 2, 3) unit, orthogonal
  size: np.ndarray  # (Q, 2)
  normal: np.ndarray  # (Q, 3) unit, towards the side that is seen
  texture: np.ndarray  # (Q,) index into pyramids
  texel: np.ndarray  # (Q,) metres per texel
  offset: np.ndarray  # (Q, 2) texture offset in texels
  shade: np.ndarray  # (Q, 3) light x tint
  pyramids: list  # per texture: [(h, w, 3) float32 linear RGB, half size, ...]


def _rect(o, u, v, su, sv, n):
  return np.asarray(o, float), np.stack([u, v]).astype(float), (su, sv), np.asarray(n, float)


def _room_and_boxes(rng: np.random.Generator, planar: bool):
  """Rectangles (origin, axes, size, normal) of a closed room and its boxes."""
  ex, ey, ez = np.eye(3)
  if planar:
    x0, x1, yc, yf, zb = -14.0, 14.0, -7.0, rng.uniform(2.2, 2.8), rng.uniform(8.0, 11.0)
  else:
    x0, x1 = -rng.uniform(3.0, 4.0), rng.uniform(3.0, 4.0)
    yc, yf, zb = -rng.uniform(1.5, 2.0), rng.uniform(1.3, 1.7), rng.uniform(5.5, 7.0)
  zf, w, h, d = -3.0, x1 - x0, yf - yc, zb + 3.0
  rects = [
    _rect((x0, yc, zb), ex, ey, w, h, -ez),  # back wall
    _rect((x0, yf, zf), ex, ez, w, d, -ey),  # floor
    _rect((x0, yc, zf), ez, ey, d, h, ex),  # left wall
    _rect((x1, yc, zf), ez, ey, d, h, -ex),  # right wall
    _rect((x0, yc, zf), ex, ez, w, d, ey),  # ceiling
    _rect((x0, yc, zf), ex, ey, w, h, ez),  # wall behind the start
  ]
  for _ in range(0 if planar else int(rng.integers(2, 5))):
    half = np.array([rng.uniform(0.25, 0.65), rng.uniform(0.2, 0.7), rng.uniform(0.25, 0.65)])
    c = np.array([rng.uniform(x0 + 1.0, x1 - 1.0), yf - half[1], rng.uniform(2.2, zb - 0.8)])
    th = rng.uniform(-0.6, 0.6)
    ax, az = np.array([np.cos(th), 0, -np.sin(th)]), np.array([np.sin(th), 0, np.cos(th)])
    hx, hy, hz = half
    faces = [(-ey, ax, az, hy, hx, hz), (ax, az, ey, hx, hz, hy), (-ax, az, ey, hx, hz, hy)]
    faces += [(az, ax, ey, hz, hx, hy), (-az, ax, ey, hz, hx, hy)]
    for n, u, v, hn, hu, hv in faces:  # top and four sides (normal, edge axes, half sizes)
      rects.append(_rect(c + n * hn - u * hu - v * hv, u, v, 2 * hu, 2 * hv, n))
  return rects, (x0, x1, yc, yf, zb)


def _pyramid(img: np.ndarray) -> list:
  lin = (img.astype(np.float32) / 255.0) ** _GAMMA
  levels = [lin]
  while min(levels[-1].shape[:2]) >= 32 and len(levels) < 7:
    levels.append(cv2.pyrDown(levels[-1]))
  return levels


def build_planes_scene(seed: int, preset: str, frames: int, textures="auto"):
  """(PlaneScene, cam_from_world (N, 3, 4), texture provenance); independent of image size."""
  rng = np.random.default_rng([seed, 10])
  rects, room = _room_and_boxes(rng, preset == "planar")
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
# Camera path.
# --------------------------------------------------------------------------


def _wave(rng: np.random.Generator, s: np.ndarray, wavelength: float) -> np.ndarray:
  """Smooth random function of s, roughly in [-1, 1] (three sinusoids)."""
  lam = wavelength * rng.uniform(0.6, 1.6, 3)
  ph = rng.uniform(0, 2 * np.pi, 3)
  return np.sum(np.sin(2 * np.pi * s[:, None] / lam + ph) * [0.6, 0.3, 0.2], axis=1)


def planes_camera_path(rng: np.random.Generator, preset: str, frames: int, room) -> np.ndarray:
  """cam_from_world (N, 3, 4) along a smooth path; every pose is a function of its arc length.

  Speed varies smoothly around the preset's mean (the mean drops when the path would exceed
  the preset's travel); ``pause`` stops for max(3, N // 5) identical poses from N // 3.
  """
  x0, x1, yc, yf, zb = room
  speed, travel = {"slow": (0.025, 2.0), "planar": (0.03, 3.0), "pause": (0.03, 2.0)}[preset]
  speed = min(speed, travel / frames)
  k = np.arange(frames, dtype=float)
  v = speed * np.clip(1.0 + 0.3 * _wave(rng, k, 15.0), 0.3, None)
  if preset == "pause":
    p0, n = frames // 3, max(3, frames // 5)
    v[p0 - 2 : p0], v[p0 : p0 + n - 1] = v[p0 - 2 : p0] * [0.6, 0.3], 0.0
    v[p0 + n - 1 : p0 + n + 1] *= [0.3, 0.6]
  s = np.concatenate([[0.0], np.cumsum(v[:-1])])
  side = rng.choice([-1.0, 1.0])
  beta = rng.uniform(-0.45, 0.45)
  u = np.array([side * np.cos(beta), rng.uniform(-0.05, 0.05), abs(np.sin(beta)) * 0.6])
  u /= np.linalg.norm(u)
  start = np.array([-side * rng.uniform(0.3, 0.8), rng.uniform(-0.2, 0.2), rng.uniform(-0.5, 0.3)])
  wob = np.stack([_wave(rng, s, 1.2) for _ in range(3)], 1) * [0.03, 0.02, 0.03]
  centres = start + s[:, None] * u + wob
  if preset == "planar":
    target0 = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.8, -0.3), zb])
  else:
    target0 = np.array([rng.uniform(-1.0, 1.0), rng.uniform(0.1, 0.6), 0.7 * zb])
  follow = rng.uniform(0.3, 0.8)
  targets = (
    target0 + follow * s[:, None] * u + 0.1 * np.stack([_wave(rng, s, 1.5) for _ in range(3)], 1)
  )
  roll = np.deg2rad(1.5) * _wave(rng, s, 1.0)
  poses = np.zeros((frames, 3, 4))
  for f in range(frames):
    z = targets[f] - centres[f]
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    r = np.stack([x, np.cross(z, x), z])
    c, sn = np.cos(roll[f]), np.sin(roll[f])
    r = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]]) @ r
    poses[f, :, :3], poses[f, :, 3] = r, -r @ centres[f]
  return poses


# --------------------------------------------------------------------------
# Rendering.
# --------------------------------------------------------------------------


def cast_rays(scene: PlaneScene, origin: np.ndarray, dirs: np.ndarray, chunk: int = 1 << 13):
  """Nearest rectangle along rays ``origin + t dirs``: t (N,) (inf: none) and index (N,) (-1)."""
  num = np.einsum("qi,qi->q", scene.origin - origin, scene.normal)
  front = np.flatnonzero(num < 0)  # faces whose seen side is towards the origin (others: hidden)
  normal, axes, q = scene.normal[front], scene.axes[front], len(front)
  basis = np.concatenate([normal, axes[:, 0], axes[:, 1]])  # (3q, 3)
  ab0 = np.einsum("qki,qi->qk", axes, origin - scene.origin[front])  # (q, 2) at t = 0
  num, size = num[front], scene.size[front]
  best_t, best_q = np.full(len(dirs), np.inf), np.full(len(dirs), -1, np.int64)
  for s in range(0, len(dirs), chunk):
    proj = dirs[s : s + chunk] @ basis.T
    denom, du, dv = proj[:, :q], proj[:, q : 2 * q], proj[:, 2 * q :]
    with np.errstate(divide="ignore", invalid="ignore"):
      t = np.where(np.abs(denom) > 1e-12, num / denom, np.inf)
    a, b, e = ab0[:, 0] + t * du, ab0[:, 1] + t * dv, 1e-9
    hit = (t > 1e-6) & (a >= -e) & (b >= -e)
    hit &= (a <= size[:, 0] + e) & (b <= size[:, 1] + e)
    t = np.where(hit, t, np.inf)
    k = np.argmin(t, axis=1)
    best_t[s : s + chunk] = t[np.arange(len(t)), k]
    best_q[s : s + chunk] = np.where(np.isfinite(best_t[s : s + chunk]), front[k], -1)
  return best_t, best_q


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
  sub = (np.arange(ss) + 0.5) / ss - 0.5
  ys, xs = np.mgrid[0 : height * ss, 0 : width * ss] / ss
  pix = np.stack([xs.ravel() + sub[0], ys.ravel() + sub[0]], 1)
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
  drift = 0.12 * _wave(np.random.default_rng([seed, 13]), np.arange(frames, dtype=float), 20.0)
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
