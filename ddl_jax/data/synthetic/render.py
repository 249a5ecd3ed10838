"""Rendering a frame: sphere tracing the implicit surface, normals, tissue appearance, shading."""

from __future__ import annotations

import cv2
import numpy as np

from ddl_jax.data.synthetic.camera import camera_rays
from ddl_jax.data.synthetic.noise import fbm3, value_noise3
from ddl_jax.data.synthetic.scene import TubeScene, _sdf_step, sdf

# --------------------------------------------------------------------------
# Ray marching.
# --------------------------------------------------------------------------


def march(
  scene: TubeScene,
  origin: np.ndarray,
  dirs: np.ndarray,
  u0: float,
  t_start: np.ndarray | None = None,
  t_max: float = 40.0,
  step_scale: float = 0.45,
  max_steps: int = 800,
  refine_iters: int = 5,
):
  """First intersection of rays with the wall.

  origin (3,) inside the cavity, dirs (N, 3) unit, optional t_start (N,) where to
  begin (rays whose start point is outside the cavity restart from 0).  Steps are
  ``max(step_scale * g, 0.004 + 0.006 t)``; a sign change of g is refined by
  regula falsi.  Returns t (N,) (NaN: no hit before t_max) and foot u (N,).
  """
  n = len(dirs)
  g0, _ = sdf(scene, origin[None], np.array([u0]), iters=6)
  t = np.zeros(n) if t_start is None else np.asarray(t_start, np.float64).copy()
  u = np.full(n, float(u0))
  g = np.full(n, g0[0])
  if t_start is not None:
    moved = np.flatnonzero(t > 0)
    gs, us = sdf(scene, origin + t[moved, None] * dirs[moved], u[moved], iters=4)
    bad = gs <= 0.0
    t[moved[bad]] = 0.0
    g[moved[~bad]], u[moved[~bad]] = gs[~bad], us[~bad]
  lo, hi = np.zeros(n), np.full(n, np.nan)
  glo, ghi, u_hit = np.zeros(n), np.zeros(n), u.copy()
  idx = np.arange(n)
  for _ in range(max_steps):
    t_new = t + np.maximum(step_scale * g, 0.004 + 0.006 * t)
    g_new, u_new = _sdf_step(scene, origin + t_new[:, None] * dirs[idx], u)
    crossed = g_new < 0.0
    if crossed.any():
      j = idx[crossed]
      lo[j], hi[j], glo[j], ghi[j] = t[crossed], t_new[crossed], g[crossed], g_new[crossed]
      u_hit[j] = u_new[crossed]
    keep = np.flatnonzero(~crossed & (t_new < t_max))
    idx, t, g, u = idx[keep], t_new[keep], g_new[keep], u_new[keep]
    if len(idx) == 0:
      break
  ok = np.flatnonzero(np.isfinite(hi))
  t_hit, u_ok = _refine(
    scene, origin, dirs[ok], lo[ok], hi[ok], glo[ok], ghi[ok], u_hit[ok], refine_iters
  )
  out = np.full(n, np.nan)
  out[ok], u_hit[ok] = t_hit, u_ok
  return out, u_hit


def _refine(scene, origin, dirs, lo, hi, glo, ghi, u, iters):
  """Bracket-preserving regula falsi (Illinois) on g along rays. All (M,) -> t (M,), u (M,)."""
  side = np.zeros(len(lo), dtype=np.int8)
  for _ in range(iters):
    tc = np.clip(lo + glo * (hi - lo) / np.maximum(glo - ghi, 1e-300), lo, hi)
    gc, u = sdf(scene, origin + tc[:, None] * dirs, u, iters=1)
    pos = gc >= 0.0
    lo, glo = np.where(pos, tc, lo), np.where(pos, gc, glo)
    hi, ghi = np.where(pos, hi, tc), np.where(pos, ghi, gc)
    ghi = np.where(pos & (side == 1), 0.5 * ghi, ghi)
    glo = np.where(~pos & (side == -1), 0.5 * glo, glo)
    side = np.where(pos, 1, -1).astype(np.int8)
  t = np.clip(lo + glo * (hi - lo) / np.maximum(glo - ghi, 1e-300), lo, hi)
  return t, u


def surface_normals(
  scene: TubeScene, p: np.ndarray, u: np.ndarray, eps: float = 2e-4
) -> np.ndarray:
  """Unit normals pointing into the cavity, (N, 3), by forward differences of g (g(p) ~ 0)."""
  g0, _ = sdf(scene, p, u, iters=1)
  grad = np.zeros_like(p)
  for a in range(3):
    e = np.zeros(3)
    e[a] = eps
    grad[:, a] = sdf(scene, p + e, u, iters=1)[0] - g0
  return grad / np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-12)


# --------------------------------------------------------------------------
# Appearance.
# --------------------------------------------------------------------------


def tissue_albedo(scene: TubeScene, p: np.ndarray):
  """Surface-attached appearance. p (N, 3) world points -> albedo (N, 3) linear RGB, wetness (N,).

  The palette, texture scale and vessels are `scene.appearance`'s (`domain.Appearance`).
  """
  lat, ts, look = scene.lattice, scene.texture_strength, scene.appearance
  base, pale, red = (np.array(c) for c in look.palette)
  f = 1.0 / look.texture_scale
  mott = fbm3(lat, p * (1.3 * f), 0, octaves=4) - 0.5  # large soft blotches
  fine = fbm3(lat, p * (9.0 * f), 20, octaves=2) - 0.5  # mucosal grain
  amp = 0.1 + 1.2 * ts
  a = (
    base[None]
    + amp * np.clip(mott, 0, None)[:, None] * (pale - base)[None]
    + amp * np.clip(-mott, 0, None)[:, None] * (red - base)[None]
  )
  a = a * (1.0 + (0.04 + 0.3 * ts) * fine)[:, None]
  warp = np.stack([fbm3(lat, p * (0.9 * f), 30 + 3 * j, octaves=2) for j in range(3)], 1) - 0.5
  vessel = np.zeros(len(p))
  for freq, width, off in ((1.4, 0.05, 45), (3.2, 0.04, 47)):
    n = value_noise3(lat, (p + 0.6 * warp) * (freq * look.vessel_density * f), off)
    vessel = np.maximum(vessel, np.clip(1.0 - np.abs(n - 0.5) / width, 0.0, 1.0) ** 2)
  presence = np.clip(2.5 * (fbm3(lat, p * (0.7 * f), 50, octaves=2) - 0.4), 0.0, 1.0)
  v = np.minimum((0.12 + 0.55 * ts) * look.vessel_contrast * vessel * presence, 1.0)
  a = a * (1.0 - v[:, None] * np.array([0.3, 0.75, 0.65])[None])
  wet = 0.55 + 1.2 * (fbm3(lat, p * (2.0 * f), 57, octaves=2) - 0.5)
  return np.clip(a, 0.0, 1.0), np.clip(wet, 0.05, 1.0)


def _micro_normals(
  scene: TubeScene, p: np.ndarray, n: np.ndarray, amount: float = 0.1
) -> np.ndarray:
  """Perturb normals n (N, 3) with surface-attached fine noise, unit (N, 3).

  Sparse "mucus droplet" blobs tilt the normal strongly, so that oblique walls
  near the camera also show small specular glints.
  """
  v = np.stack([value_noise3(scene.lattice, p * 16.0, 60 + k) for k in range(3)], 1) - 0.5
  v -= np.einsum("ij,ij->i", v, n)[:, None] * n
  drop = np.clip((value_noise3(scene.lattice, p * 6.0, 63) - 0.78) / 0.1, 0.0, 1.0)
  m = n + (2.0 * amount + 5.0 * drop)[:, None] * v
  return m / np.linalg.norm(m, axis=1, keepdims=True)


def shade(
  scene: TubeScene, p: np.ndarray, n: np.ndarray, view: np.ndarray, dist: np.ndarray
) -> np.ndarray:
  """Linear radiance (N, 3) for a point light at the camera (power and specular strength:
  `scene.appearance`).

  p surface points (N, 3); n normals (N, 3); view unit vectors surface->camera (N, 3);
  dist camera distance (N,).
  """
  albedo, wet = tissue_albedo(scene, p)
  m = _micro_normals(scene, p, n)
  cos_i = np.clip(np.einsum("ij,ij->i", n, view), 0.0, 1.0)
  cos_m = np.clip(np.einsum("ij,ij->i", m, view), 0.0, 1.0)
  fall = 1.0 / np.maximum(dist, 0.05) ** 2
  diffuse = albedo * (cos_i * fall)[:, None]
  # far glints are smaller than a pixel: damp them (a crude anti-aliasing)
  glint = 8.0 * cos_m**300 / (1.0 + (dist / 1.2) ** 2)
  spec = wet * (glint + 0.08 * cos_i**10) * fall * scene.appearance.specular
  ambient = 0.01 * albedo
  lamp = scene.appearance.light_power
  return lamp * (diffuse + spec[:, None] * np.array([1.0, 0.97, 0.93])[None]) + ambient


def _coarse_start(t_coarse: np.ndarray, step: int, height: int, width: int, factor: float = 0.8):
  """Conservative start distances (H, W) from a coarse march t_coarse (h, w) on every step-th pixel."""
  tc = np.where(np.isfinite(t_coarse), t_coarse, 40.0).astype(np.float32)
  tc = cv2.erode(tc, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
  y = np.minimum(np.arange(height) // step, tc.shape[0] - 2)
  x = np.minimum(np.arange(width) // step, tc.shape[1] - 2)
  m = np.minimum(
    np.minimum(tc[y][:, x], tc[y + 1][:, x]), np.minimum(tc[y][:, x + 1], tc[y + 1][:, x + 1])
  )
  return factor * m.astype(np.float64)


def render_frame(
  scene: TubeScene,
  K: np.ndarray,
  pose: np.ndarray,
  mask: np.ndarray,
  u_cam: float,
  coarse_step: int = 4,
):
  """Ray trace one view.

  A coarse march on every coarse_step-th pixel gives conservative start distances
  for the full-resolution rays.  Returns linear radiance (H, W, 3) float32 (0
  outside the mask) and z depth (H, W) float32 (0 outside the mask or no hit).
  """
  h, w = mask.shape
  gy, gx = np.mgrid[0 : h + coarse_step : coarse_step, 0 : w + coarse_step : coarse_step]
  origin, cdirs, _ = camera_rays(K, pose, np.stack([gx.ravel(), gy.ravel()], 1).astype(np.float64))
  t_coarse, _ = march(scene, origin, cdirs, u_cam, refine_iters=2)
  start = _coarse_start(t_coarse.reshape(gy.shape), coarse_step, h, w)
  ys, xs = np.nonzero(mask)
  pix = np.stack([xs, ys], 1).astype(np.float64)
  origin, dirs, zdir = camera_rays(K, pose, pix)
  t, u = march(scene, origin, dirs, u_cam, t_start=start[ys, xs])
  hit = np.isfinite(t)
  p = origin + t[hit, None] * dirs[hit]
  n = surface_normals(scene, p, u[hit])
  rad = shade(scene, p, n, -dirs[hit], t[hit])
  img = np.zeros((h, w, 3), np.float32)
  depth = np.zeros((h, w), np.float32)
  img[ys[hit], xs[hit]] = rad
  depth[ys[hit], xs[hit]] = t[hit] * zdir[hit]
  return img, depth


def vignette(height: int, width: int) -> np.ndarray:
  """Radial vignetting / beam fall-off (H, W) float32 in (0, 1], dark towards the FOV rim."""
  y, x = np.mgrid[0:height, 0:width].astype(np.float64)
  r = np.hypot(x - (width - 1) / 2.0, y - (height - 1) / 2.0) / (0.525 * np.sqrt(height * width))
  v = (1.0 - 0.55 * r**2) * np.clip((1.0 - r) / 0.06, 0.0, 1.0) ** 0.5
  return np.clip(v, 0.0, 1.0).astype(np.float32)


def finish_image(
  radiance: np.ndarray, gain: float, vig: np.ndarray, mask: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
  """Camera model: vignetting, blur, exposure/tone curve, noise, mask. -> (H, W, 3) uint8 RGB."""
  h, w = mask.shape
  x = radiance * vig[..., None]
  sigma = 0.55 * max(w, h) / 320.0
  x = cv2.GaussianBlur(x, (0, 0), sigmaX=max(sigma, 0.3))
  x = 1.0 - np.exp(-gain * x)  # soft shoulder, then display gamma
  x = np.power(np.clip(x, 0.0, 1.0), 1.0 / 1.8)
  x = x + rng.normal(0.0, 1.0, size=x.shape) * (0.006 + 0.012 * np.sqrt(x))
  x = np.clip(np.rint(x * 255.0), 0, 255).astype(np.uint8)
  x[mask == 0] = 0
  return x


def exposure_gain(radiance: np.ndarray, mask: np.ndarray) -> float:
  """Auto-exposure target gain for one frame (bright 97th percentile -> ~0.85 after tone curve)."""
  lum = radiance[mask > 0][:, 0]
  ref = np.percentile(lum, 97.0) if lum.size else 1.0
  return float(1.9 / max(ref, 1e-6))
