"""Geometry of the textured-planes renderer (`ddl_jax.data.synthetic.planes`).

A closed room (floor, four walls, ceiling) with boxes standing on its floor, as textured
rectangles; the camera path of each preset; nearest-rectangle ray casting.  World axes x
right, y down, z forward; metres.
"""

from __future__ import annotations

import dataclasses

import numpy as np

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


def room_and_boxes(rng: np.random.Generator, planar: bool):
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


# --------------------------------------------------------------------------
# Camera path.
# --------------------------------------------------------------------------


def smooth_wave(rng: np.random.Generator, s: np.ndarray, wavelength: float) -> np.ndarray:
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
  v = speed * np.clip(1.0 + 0.3 * smooth_wave(rng, k, 15.0), 0.3, None)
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
  wob = np.stack([smooth_wave(rng, s, 1.2) for _ in range(3)], 1) * [0.03, 0.02, 0.03]
  centres = start + s[:, None] * u + wob
  if preset == "planar":
    target0 = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.8, -0.3), zb])
  else:
    target0 = np.array([rng.uniform(-1.0, 1.0), rng.uniform(0.1, 0.6), 0.7 * zb])
  follow = rng.uniform(0.3, 0.8)
  targets = (
    target0
    + follow * s[:, None] * u
    + 0.1 * np.stack([smooth_wave(rng, s, 1.5) for _ in range(3)], 1)
  )
  roll = np.deg2rad(1.5) * smooth_wave(rng, s, 1.0)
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
# Ray casting.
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
