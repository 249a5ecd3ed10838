"""The synthetic cavity: centre line, radius function, implicit surface (signed distance)."""

from __future__ import annotations

import dataclasses

import numpy as np

from ddl_jax.data.synthetic.domain import Appearance
from ddl_jax.data.synthetic.noise import make_lattice, value_noise2_periodic

_UP = np.array([0.0, 1.0, 0.0])


# --------------------------------------------------------------------------
# Scene: centre line, radius function, implicit surface.
# --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TubeScene:
  """Random tube parameters (see module docstring).

  curve_*: (2, C) amplitude / angular frequency / phase of the x and y offsets of
  the centre line ``c(u) = (sum a sin(w u + phi), sum ..., u)``.
  folds: (F, 5) rows ``[u, width, depth, theta, partial]``.
  bulges: (B, 5) rows ``[u, theta, amplitude, sigma_u, sigma_theta]``.
  ellipse: (5,) ``[amplitude, w_amp, w_axis, phase_amp, phase_axis]`` of the
  slowly varying elliptic cross-section.
  lattice: (64**3,) noise lattice (bumps, texture).
  appearance: tissue and light parameters (`domain.Appearance`).
  """

  length: float
  curve_amp: np.ndarray
  curve_freq: np.ndarray
  curve_phase: np.ndarray
  radius_amp: np.ndarray
  radius_freq: np.ndarray
  radius_phase: np.ndarray
  cap: float
  ellipse: np.ndarray
  folds: np.ndarray
  bulges: np.ndarray
  bump_amp: float
  lattice: np.ndarray
  texture_strength: float
  appearance: Appearance = Appearance()


def make_scene(rng: np.random.Generator, length: float, texture_scarcity: float) -> TubeScene:
  """Draw a random tube of the given length (in radius units)."""
  curve_freq = rng.uniform(0.22, 0.5, size=(2, 2))
  # curvature <= sum a w^2 <= 0.34 so that the closest centre-line point is
  # unique everywhere inside the tube (radius < 1 / curvature).
  curve_amp = np.minimum(rng.uniform(0.45, 1.0, size=(2, 2)) * 0.17 / curve_freq**2, 2.5)
  folds, u = [], rng.uniform(0.8, 1.8)
  while u < length - 1.0:
    folds.append(
      [
        u,
        rng.uniform(0.09, 0.16),
        rng.uniform(0.12, 0.34),
        rng.uniform(-np.pi, np.pi),
        rng.uniform(0.0, 0.9),
      ]
    )
    u += rng.uniform(1.1, 2.4)
  bulges = []
  for _ in range(int(rng.integers(2, 5))):
    bulges.append(
      [
        rng.uniform(1.5, length - 1.5),
        rng.uniform(-np.pi, np.pi),
        rng.uniform(0.45, 0.85),
        rng.uniform(0.35, 0.6),
        rng.uniform(0.45, 0.7),
      ]
    )
  return TubeScene(
    length=float(length),
    curve_amp=curve_amp,
    curve_freq=curve_freq,
    curve_phase=rng.uniform(0, 2 * np.pi, size=(2, 2)),
    radius_amp=rng.uniform(0.04, 0.1, size=2),
    radius_freq=rng.uniform(0.3, 0.9, size=2),
    radius_phase=rng.uniform(0, 2 * np.pi, size=2),
    cap=1.0,
    ellipse=np.concatenate(
      [rng.uniform(0.06, 0.16, 1), rng.uniform(0.2, 0.5, 2), rng.uniform(0, 2 * np.pi, 2)]
    ),
    folds=np.asarray(folds, dtype=np.float64).reshape(-1, 5),
    bulges=np.asarray(bulges, dtype=np.float64).reshape(-1, 5),
    bump_amp=0.06,
    lattice=make_lattice(int(rng.integers(0, 2**31))),
    texture_strength=float(1.0 - texture_scarcity),
  )


def _curve(scene: TubeScene, u: np.ndarray):
  """Centre line c(u) = (x(u), y(u), u). u (N,) -> x, y, x', y', x'', y'' (each (N,))."""
  x, y = np.zeros_like(u), np.zeros_like(u)
  dx, dy = np.zeros_like(u), np.zeros_like(u)
  ddx, ddy = np.zeros_like(u), np.zeros_like(u)
  for (a, w, ph), axis in [
    ((scene.curve_amp[k, j], scene.curve_freq[k, j], scene.curve_phase[k, j]), k)
    for k in range(2)
    for j in range(scene.curve_amp.shape[1])
  ]:
    arg = w * u + ph
    s, c = np.sin(arg), np.cos(arg)
    if axis == 0:
      x += a * s
      dx += (a * w) * c
      ddx -= (a * w * w) * s
    else:
      y += a * s
      dy += (a * w) * c
      ddy -= (a * w * w) * s
  return x, y, dx, dy, ddx, ddy


def centreline(scene: TubeScene, u: np.ndarray):
  """u (N,) -> c, dc/du, d2c/du2, each (N, 3)."""
  x, y, dx, dy, ddx, ddy = _curve(scene, u)
  return (
    np.stack([x, y, u], 1),
    np.stack([dx, dy, np.ones_like(u)], 1),
    np.stack([ddx, ddy, np.zeros_like(u)], 1),
  )


def tube_frame(d1: np.ndarray):
  """Tangents d1 (N, 3) -> unit T, N1, N2 (each (N, 3)); N1 is 'world up' made normal."""
  t = d1 / np.linalg.norm(d1, axis=1, keepdims=True)
  n1 = _UP[None, :] - (t @ _UP)[:, None] * t
  n1 /= np.linalg.norm(n1, axis=1, keepdims=True)
  return t, n1, np.cross(t, n1)


def _newton(scene: TubeScene, px, py, pz, u, cv):
  """One Newton step for the closest centre-line parameter given curve values cv at u. -> (N,)."""
  x, y, dx, dy, ddx, ddy = cv
  ex, ey, ez = x - px, y - py, u - pz
  f = ex * dx + ey * dy + ez
  fp = dx * dx + dy * dy + 1.0 + ex * ddx + ey * ddy
  return np.clip(u - f / np.maximum(fp, 0.2), 0.0, scene.length)


def _coords(px, py, pz, u, cv):
  """Tube coordinates rho, theta (each (N,)) of points (px, py, pz) with foot parameter u."""
  x, y, dx, dy = cv[:4]
  qx, qy, qz = px - x, py - y, pz - u
  inv = 1.0 / np.sqrt(dx * dx + dy * dy + 1.0)
  tx, ty, tz = dx * inv, dy * inv, inv
  # N1 = (up - ty T) / |.|, N2 = T x N1 = (T x up) / |.| = (-tz, 0, tx) / |.|
  a = qy - ty * (qx * tx + qy * ty + qz * tz)
  b = qz * tx - qx * tz
  return np.sqrt(qx * qx + qy * qy + qz * qz), np.arctan2(b, a)


def tube_coords(scene: TubeScene, p: np.ndarray, u_guess: np.ndarray, iters: int = 3):
  """p (N, 3) -> u (N,), rho (N,), theta (N,) in (-pi, pi]."""
  px, py, pz = p[:, 0], p[:, 1], p[:, 2]
  u = np.asarray(u_guess, dtype=np.float64)
  for _ in range(iters):
    u = _newton(scene, px, py, pz, u, _curve(scene, u))
  rho, theta = _coords(px, py, pz, u, _curve(scene, u))
  return u, rho, theta


def _wrap(a: np.ndarray) -> np.ndarray:
  """Angles -> (-pi, pi]."""
  return np.mod(a + np.pi, 2 * np.pi) - np.pi


def _bump(x: np.ndarray) -> np.ndarray:
  """Smooth (C2) compact bump (1 - x^2)^3 on |x| < 1, 0 outside; ~Gaussian with sigma 1/3."""
  return np.clip(1.0 - x * x, 0.0, None) ** 3


def radius(scene: TubeScene, u: np.ndarray, theta: np.ndarray) -> np.ndarray:
  """Wall distance from the centre line. u, theta (N,) -> (N,)."""
  r = 1.0 + scene.radius_amp[0] * np.sin(scene.radius_freq[0] * u + scene.radius_phase[0])
  r = r + scene.radius_amp[1] * np.sin(scene.radius_freq[1] * u + scene.radius_phase[1])
  ea, ewa, ewx, epa, epx = scene.ellipse
  r = r + ea * (0.6 + 0.4 * np.sin(ewa * u + epa)) * np.cos(2.0 * (theta - ewx * u - epx))
  for fu, fw, fd, fth, fpart in scene.folds:
    near = np.flatnonzero(np.abs(u - fu) < 3.0 * fw)
    if near.size:
      ang = (1.0 - fpart) + fpart * 0.5 * (1.0 + np.cos(theta[near] - fth))
      r[near] -= fd * ang * _bump((u[near] - fu) / (3.0 * fw))
  for bu, bth, ba, bsu, bst in scene.bulges:
    near = np.flatnonzero(np.abs(u - bu) < 3.0 * bsu)
    if near.size:
      e = _bump((u[near] - bu) / (3.0 * bsu)) * _bump(_wrap(theta[near] - bth) / (3.0 * bst))
      r[near] += ba * e
  th = theta + np.pi
  bumps = value_noise2_periodic(scene.lattice, u * 2.2, th * (14 / (2 * np.pi)), 14, 3)
  bumps += 0.5 * value_noise2_periodic(scene.lattice, u * 5.1, th * (31 / (2 * np.pi)), 31, 17)
  r = r + scene.bump_amp * (bumps - 0.75)
  # Closed ends: rounded caps of length scene.cap.
  x = np.maximum(np.maximum(scene.cap - u, u - (scene.length - scene.cap)), 0.0) / scene.cap
  return r * np.sqrt(np.clip(1.0 - x * x, 0.0, 1.0))


def sdf(scene: TubeScene, p: np.ndarray, u_guess: np.ndarray, iters: int = 3):
  """Implicit function g = radius - rho (positive inside). p (N, 3) -> g (N,), foot u (N,).

  The surface is g = 0 with u the converged closest centre-line parameter, i.e. a
  function of p only (iters Newton steps from a nearby guess reach ~1e-12).
  """
  u, rho, theta = tube_coords(scene, p, u_guess, iters)
  return radius(scene, u, theta) - rho, u


def _sdf_step(scene: TubeScene, p: np.ndarray, u: np.ndarray):
  """Cheap g for marching: one Newton step from u with a Taylor-updated curve. -> g, u (N,)."""
  px, py, pz = p[:, 0], p[:, 1], p[:, 2]
  x, y, dx, dy, ddx, ddy = _curve(scene, u)
  u2 = _newton(scene, px, py, pz, u, (x, y, dx, dy, ddx, ddy))
  du = u2 - u
  cv = (
    x + du * (dx + 0.5 * du * ddx),
    y + du * (dy + 0.5 * du * ddy),
    dx + du * ddx,
    dy + du * ddy,
  )
  rho, theta = _coords(px, py, pz, u2, cv)
  return radius(scene, u2, theta) - rho, u2
