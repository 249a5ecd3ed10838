"""Synthetic endoscopy sequences with exact ground truth.

The scene is a closed, curved, tubular cavity ("a colon / sinus passage") seen by
a pinhole camera that moves along it with a light source at the camera.  The
surface is implicit: with ``c(u)`` the centre line (a smooth curve that advances
along the world ``z`` axis, ``u`` its parameter), a point ``p`` has tube
coordinates ``(u, rho, theta)`` (``c(u)`` is the closest centre-line point,
``rho = |p - c(u)|`` and ``theta`` the angle around the tangent) and the cavity is
``{p : g(p) > 0}`` with ``g(p) = radius(u, theta) - rho``.  ``radius`` carries the
slow radius variation, ring folds, branch-like bulges, small bumps and the closed
end caps.  Frames are rendered on the CPU with numpy by sphere tracing ``g``
(conservative steps, bracketing, regula-falsi refinement).

Appearance: smooth low-contrast pink tissue albedo (fractal value noise and faint
vessel-like curves, all functions of the 3D surface point, so texture is attached
to the surface), co-located point light with inverse-square fall-off, Lambert +
wet specular lobes, vignetting, a circular field-of-view mask, mild optical blur
and sensor noise.  ``texture_scarcity`` in ``[0, 1]`` scales the albedo contrast
(1 = almost uniform tissue).

Output layout (docs/CONVENTIONS.md)::

    SEQ/images/{:08d}.png  mask.png  depth/{:08d}.npy  ground_truth.npz  meta.json
    SEQ/sparse/0/{cameras,images,points3D,rigs,frames}.bin

Conventions: pixel ``(x, y)`` with integer values at pixel centres; ``K`` in
``ground_truth.npz`` uses those coordinates (``x = fx X/Z + cx``).  The COLMAP
camera is PINHOLE with principal point ``(cx + 0.5, cy + 0.5)`` and COLMAP 2D
observations are ``ours + 0.5``.  ``cam_from_world`` maps world to camera
(``X_cam = R X_world + t``; camera x right, y down, z forward).  Units: the mean
tube radius is 1.

Usage::

    python -m ddl_jax.data.synthetic --out /tmp/seq --seed 0 --frames 60 \
        --preview /tmp/seq_pair.png
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import shutil
import sys
import tempfile
from typing import Sequence

import cv2
import numpy as np

FORMAT_VERSION = 1
MIN_SIZE = 32
DEFAULT_OCCLUSION_TOL = 0.01  # relative depth tolerance
_UP = np.array([0.0, 1.0, 0.0])


# --------------------------------------------------------------------------
# Lattice value noise (deterministic, seedable, vectorised).
# --------------------------------------------------------------------------

_LBITS = 6
_LSIZE = 1 << _LBITS  # lattice table is (64, 64, 64), flattened
_LMASK = _LSIZE - 1


def make_lattice(seed: int) -> np.ndarray:
    """Random lattice values (64**3,) float64 in [0, 1) for the noise functions."""
    return np.random.default_rng([seed, 99]).random(_LSIZE ** 3)


def _fade(f: np.ndarray) -> np.ndarray:
    """Quintic smoothstep used for noise interpolation (elementwise)."""
    return f * f * f * (f * (f * 6.0 - 15.0) + 10.0)


def value_noise3(lattice: np.ndarray, p: np.ndarray, offset: int = 0) -> np.ndarray:
    """3D value noise, C2, period 64. lattice (64**3,), p (N, 3) -> (N,) in [0, 1].

    ``offset`` shifts the lattice (different offsets give independent-looking noise).
    """
    i = np.floor(p)
    w = _fade(p - i)
    i = i.astype(np.int64) + np.array([offset, 7 * offset, 13 * offset])
    xs = [((i[:, 0] + d) & _LMASK) << (2 * _LBITS) for d in (0, 1)]
    ys = [((i[:, 1] + d) & _LMASK) << _LBITS for d in (0, 1)]
    zs = [(i[:, 2] + d) & _LMASK for d in (0, 1)]
    wx, wy, wz = w[:, 0], w[:, 1], w[:, 2]
    out = 0.0
    for dx, ax in ((0, 1.0 - wx), (1, wx)):
        acc_y = 0.0
        for dy, ay in ((0, 1.0 - wy), (1, wy)):
            base = xs[dx] + ys[dy]
            v0, v1 = lattice[base + zs[0]], lattice[base + zs[1]]
            acc_y = acc_y + ay * (v0 + wz * (v1 - v0))
        out = out + ax * acc_y
    return out


def fbm3(lattice: np.ndarray, p: np.ndarray, offset: int, octaves: int = 4,
         lacunarity: float = 2.03, gain: float = 0.5) -> np.ndarray:
    """Fractal sum of value noise. p (N, 3) -> (N,) roughly in [0, 1] (mean 0.5)."""
    total = np.zeros(len(p))
    amp, norm, scale = 1.0, 0.0, 1.0
    for o in range(octaves):
        total += amp * value_noise3(lattice, p * scale, offset + 5 * o + 1)
        norm += amp
        amp *= gain
        scale *= lacunarity
    return total / norm


def value_noise2_periodic(lattice: np.ndarray, x: np.ndarray, y: np.ndarray, period: int,
                          plane: int) -> np.ndarray:
    """2D value noise, periodic in y (integer period <= 64) and in x (64). x, y (N,) -> (N,)."""
    ix, iy = np.floor(x), np.floor(y)
    wx, wy = _fade(x - ix), _fade(y - iy)
    ix, iy = ix.astype(np.int64), iy.astype(np.int64)
    xs = [((ix + d) & _LMASK) << (2 * _LBITS) for d in (0, 1)]
    ys = [(np.mod(iy + d, period) << _LBITS) + (plane & _LMASK) for d in (0, 1)]
    v00, v01 = lattice[xs[0] + ys[0]], lattice[xs[0] + ys[1]]
    v10, v11 = lattice[xs[1] + ys[0]], lattice[xs[1] + ys[1]]
    return (v00 + wy * (v01 - v00)) * (1.0 - wx) + (v10 + wy * (v11 - v10)) * wx


def _smooth_series(rng: np.random.Generator, n: int, period: float) -> np.ndarray:
    """Smooth random 1D signal of length n, roughly in [-1, 1], features ~period samples."""
    k = np.arange(n, dtype=np.float64)
    out = np.zeros(n)
    for _ in range(3):
        freq = rng.uniform(0.5, 1.5) / period
        out += np.sin(2 * np.pi * freq * k + rng.uniform(0, 2 * np.pi))
    return out / 3.0 * 1.4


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


def make_scene(rng: np.random.Generator, length: float, texture_scarcity: float) -> TubeScene:
    """Draw a random tube of the given length (in radius units)."""
    curve_freq = rng.uniform(0.22, 0.5, size=(2, 2))
    # curvature <= sum a w^2 <= 0.34 so that the closest centre-line point is
    # unique everywhere inside the tube (radius < 1 / curvature).
    curve_amp = np.minimum(rng.uniform(0.45, 1.0, size=(2, 2)) * 0.17 / curve_freq ** 2, 2.5)
    folds, u = [], rng.uniform(0.8, 1.8)
    while u < length - 1.0:
        folds.append([u, rng.uniform(0.09, 0.16), rng.uniform(0.12, 0.34),
                      rng.uniform(-np.pi, np.pi), rng.uniform(0.0, 0.9)])
        u += rng.uniform(1.1, 2.4)
    bulges = []
    for _ in range(int(rng.integers(2, 5))):
        bulges.append([rng.uniform(1.5, length - 1.5), rng.uniform(-np.pi, np.pi),
                       rng.uniform(0.45, 0.85), rng.uniform(0.35, 0.6), rng.uniform(0.45, 0.7)])
    return TubeScene(
        length=float(length), curve_amp=curve_amp, curve_freq=curve_freq,
        curve_phase=rng.uniform(0, 2 * np.pi, size=(2, 2)),
        radius_amp=rng.uniform(0.04, 0.1, size=2), radius_freq=rng.uniform(0.3, 0.9, size=2),
        radius_phase=rng.uniform(0, 2 * np.pi, size=2), cap=1.0,
        ellipse=np.concatenate([rng.uniform(0.06, 0.16, 1), rng.uniform(0.2, 0.5, 2),
                                rng.uniform(0, 2 * np.pi, 2)]),
        folds=np.asarray(folds, dtype=np.float64).reshape(-1, 5),
        bulges=np.asarray(bulges, dtype=np.float64).reshape(-1, 5),
        bump_amp=0.06, lattice=make_lattice(int(rng.integers(0, 2 ** 31))),
        texture_strength=float(1.0 - texture_scarcity))


def _curve(scene: TubeScene, u: np.ndarray):
    """Centre line c(u) = (x(u), y(u), u). u (N,) -> x, y, x', y', x'', y'' (each (N,))."""
    x, y = np.zeros_like(u), np.zeros_like(u)
    dx, dy = np.zeros_like(u), np.zeros_like(u)
    ddx, ddy = np.zeros_like(u), np.zeros_like(u)
    for (a, w, ph), axis in [((scene.curve_amp[k, j], scene.curve_freq[k, j], scene.curve_phase[k, j]), k)
                             for k in range(2) for j in range(scene.curve_amp.shape[1])]:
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
    return (np.stack([x, y, u], 1), np.stack([dx, dy, np.ones_like(u)], 1),
            np.stack([ddx, ddy, np.zeros_like(u)], 1))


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
    cv = (x + du * (dx + 0.5 * du * ddx), y + du * (dy + 0.5 * du * ddy), dx + du * ddx, dy + du * ddy)
    rho, theta = _coords(px, py, pz, u2, cv)
    return radius(scene, u2, theta) - rho, u2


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


def camera_path(scene: TubeScene, rng: np.random.Generator, frames: int, speed: float,
                u_start: float, clearance: float = 0.18):
    """Camera trajectory along the tube.

    Returns cam_from_world (N, 3, 4) float64 and the centre-line parameter of each
    camera centre (N,).  Speed, lateral offset and view direction jitter smoothly;
    a small white jitter is added to the rotation.
    """
    spd = speed * np.clip(1.0 + 0.55 * _smooth_series(rng, frames, 14.0)
                          + 0.15 * rng.standard_normal(frames), 0.15, None)
    u_cam = u_start + np.concatenate([[0.0], np.cumsum(spd[:-1])])
    off = 0.2 * np.stack([_smooth_series(rng, frames, 20.0), _smooth_series(rng, frames, 20.0)], 1)
    yaw = np.deg2rad(22.0) * _smooth_series(rng, frames, 18.0) + np.deg2rad(0.4) * rng.standard_normal(frames)
    pitch = np.deg2rad(18.0) * _smooth_series(rng, frames, 18.0) + np.deg2rad(0.4) * rng.standard_normal(frames)
    roll = np.deg2rad(30.0) * _smooth_series(rng, frames, 30.0) + np.deg2rad(0.3) * rng.standard_normal(frames)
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
        r = _rot(2, roll[k]) @ _rot(0, pitch[k]) @ _rot(1, yaw[k]) @ _look_rotation(target[k] - centres[k])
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
# Ray marching.
# --------------------------------------------------------------------------

def march(scene: TubeScene, origin: np.ndarray, dirs: np.ndarray, u0: float,
          t_start: np.ndarray | None = None, t_max: float = 40.0, step_scale: float = 0.45,
          max_steps: int = 800, refine_iters: int = 5):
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
    t_hit, u_ok = _refine(scene, origin, dirs[ok], lo[ok], hi[ok], glo[ok], ghi[ok], u_hit[ok], refine_iters)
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


def surface_normals(scene: TubeScene, p: np.ndarray, u: np.ndarray, eps: float = 2e-4) -> np.ndarray:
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
    """Surface-attached appearance. p (N, 3) world points -> albedo (N, 3) linear RGB, wetness (N,)."""
    lat, ts = scene.lattice, scene.texture_strength
    base = np.array([0.80, 0.30, 0.20])
    pale = np.array([0.85, 0.45, 0.30])
    red = np.array([0.66, 0.14, 0.10])
    mott = fbm3(lat, p * 1.3, 0, octaves=4) - 0.5            # large soft blotches
    fine = fbm3(lat, p * 9.0, 20, octaves=2) - 0.5           # mucosal grain
    amp = 0.1 + 1.2 * ts
    a = base[None] + amp * np.clip(mott, 0, None)[:, None] * (pale - base)[None] \
        + amp * np.clip(-mott, 0, None)[:, None] * (red - base)[None]
    a = a * (1.0 + (0.04 + 0.3 * ts) * fine)[:, None]
    warp = np.stack([fbm3(lat, p * 0.9, 30 + 3 * j, octaves=2) for j in range(3)], 1) - 0.5
    vessel = np.zeros(len(p))
    for freq, width, off in ((1.4, 0.05, 45), (3.2, 0.04, 47)):
        n = value_noise3(lat, (p + 0.6 * warp) * freq, off)
        vessel = np.maximum(vessel, np.clip(1.0 - np.abs(n - 0.5) / width, 0.0, 1.0) ** 2)
    presence = np.clip(2.5 * (fbm3(lat, p * 0.7, 50, octaves=2) - 0.4), 0.0, 1.0)
    v = (0.12 + 0.55 * ts) * vessel * presence
    a = a * (1.0 - v[:, None] * np.array([0.3, 0.75, 0.65])[None])
    wet = 0.55 + 1.2 * (fbm3(lat, p * 2.0, 57, octaves=2) - 0.5)
    return np.clip(a, 0.0, 1.0), np.clip(wet, 0.05, 1.0)


def _micro_normals(scene: TubeScene, p: np.ndarray, n: np.ndarray, amount: float = 0.1) -> np.ndarray:
    """Perturb normals n (N, 3) with surface-attached fine noise, unit (N, 3).

    Sparse "mucus droplet" blobs tilt the normal strongly, so that oblique walls
    near the camera also show small specular glints.
    """
    v = np.stack([value_noise3(scene.lattice, p * 16.0, 60 + k) for k in range(3)], 1) - 0.5
    v -= np.einsum("ij,ij->i", v, n)[:, None] * n
    drop = np.clip((value_noise3(scene.lattice, p * 6.0, 63) - 0.78) / 0.1, 0.0, 1.0)
    m = n + (2.0 * amount + 5.0 * drop)[:, None] * v
    return m / np.linalg.norm(m, axis=1, keepdims=True)


def shade(scene: TubeScene, p: np.ndarray, n: np.ndarray, view: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Linear radiance (N, 3) for a point light at the camera.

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
    glint = 8.0 * cos_m ** 300 / (1.0 + (dist / 1.2) ** 2)
    spec = wet * (glint + 0.08 * cos_i ** 10) * fall
    ambient = 0.01 * albedo
    return diffuse + spec[:, None] * np.array([1.0, 0.97, 0.93])[None] + ambient


def _coarse_start(t_coarse: np.ndarray, step: int, height: int, width: int, factor: float = 0.8):
    """Conservative start distances (H, W) from a coarse march t_coarse (h, w) on every step-th pixel."""
    tc = np.where(np.isfinite(t_coarse), t_coarse, 40.0).astype(np.float32)
    tc = cv2.erode(tc, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
    y = np.minimum(np.arange(height) // step, tc.shape[0] - 2)
    x = np.minimum(np.arange(width) // step, tc.shape[1] - 2)
    m = np.minimum(np.minimum(tc[y][:, x], tc[y + 1][:, x]), np.minimum(tc[y][:, x + 1], tc[y + 1][:, x + 1]))
    return factor * m.astype(np.float64)


def render_frame(scene: TubeScene, K: np.ndarray, pose: np.ndarray, mask: np.ndarray, u_cam: float,
                 coarse_step: int = 4):
    """Ray trace one view.

    A coarse march on every coarse_step-th pixel gives conservative start distances
    for the full-resolution rays.  Returns linear radiance (H, W, 3) float32 (0
    outside the mask) and z depth (H, W) float32 (0 outside the mask or no hit).
    """
    h, w = mask.shape
    gy, gx = np.mgrid[0:h + coarse_step:coarse_step, 0:w + coarse_step:coarse_step]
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
    v = (1.0 - 0.55 * r ** 2) * np.clip((1.0 - r) / 0.06, 0.0, 1.0) ** 0.5
    return np.clip(v, 0.0, 1.0).astype(np.float32)


def finish_image(radiance: np.ndarray, gain: float, vig: np.ndarray, mask: np.ndarray,
                 rng: np.random.Generator) -> np.ndarray:
    """Camera model: vignetting, blur, exposure/tone curve, noise, mask. -> (H, W, 3) uint8 RGB."""
    h, w = mask.shape
    x = radiance * vig[..., None]
    sigma = 0.55 * max(w, h) / 320.0
    x = cv2.GaussianBlur(x, (0, 0), sigmaX=max(sigma, 0.3))
    x = 1.0 - np.exp(-gain * x)                       # soft shoulder, then display gamma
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


# --------------------------------------------------------------------------
# Geometry helpers shared by tracks and dense ground truth.
# --------------------------------------------------------------------------

def project(K: np.ndarray, pose: np.ndarray, xyz: np.ndarray):
    """World points xyz (N, 3) -> pixels (N, 2) (our convention) and camera z (N,)."""
    cam = xyz @ pose[:, :3].T + pose[:, 3]
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = cam[:, :2] / z[:, None]
    return uv * K[[0, 1], [0, 1]] + K[:2, 2], z


def backproject(K: np.ndarray, pose: np.ndarray, xy: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Pixels xy (N, 2) with z depth (N,) -> world points (N, 3)."""
    cam = np.concatenate([(xy - K[:2, 2]) / K[[0, 1], [0, 1]], np.ones((len(xy), 1))], 1) * z[:, None]
    return (cam - pose[:, 3]) @ pose[:, :3]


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


def visible_in(K: np.ndarray, pose: np.ndarray, depth: np.ndarray, mask: np.ndarray,
               xyz: np.ndarray, occlusion_tol: float = DEFAULT_OCCLUSION_TOL):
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
    ok &= (np.abs(d - z) <= occlusion_tol * az) & (np.abs(depth[iy, ix] - z) <= 3.0 * occlusion_tol * az)
    return xy, ok


# --------------------------------------------------------------------------
# Sparse model.
# --------------------------------------------------------------------------

def sample_surface_points(rng: np.random.Generator, K, poses, depths, masks, num_points: int,
                          occlusion_tol: float, min_track: int = 2):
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
        return (np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros((0, 2), np.int64),
                np.zeros((0, n), bool), np.zeros((0, n, 2)))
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
    return (np.concatenate([xyz_n, out_xyz]), poses_n, np.concatenate([vis, out_vis]),
            np.concatenate([xy, out_xy]), outliers)


def write_colmap_model(path: pathlib.Path, K, poses, height: int, width: int, names: Sequence[str],
                       xyz, colors, vis, xy) -> None:
    """Write a binary COLMAP model (pycolmap 4.x) with one PINHOLE camera.

    K (3, 3) in our convention; poses (N, 3, 4) cam_from_world; xyz (P, 3); colors
    (P, 3) uint8; vis (P, N) bool; xy (P, N, 2) our convention (written + 0.5).
    """
    import pycolmap

    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="PINHOLE", width=int(width), height=int(height), camera_id=1,
                          params=[K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5])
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
        track = pycolmap.Track([pycolmap.TrackElement(int(f + 1), int(obs_index[p, f])) for f in frames])
        pid = rec.add_point3D(xyz[p].astype(np.float64), track, colors[p].astype(np.uint8))
        assert pid == point_ids[p]
    path.mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(path))


# --------------------------------------------------------------------------
# Sequence generation.
# --------------------------------------------------------------------------

def _check_args(seed, frames, height, width, texture_scarcity, num_points, fov_deg, speed, occlusion_tol):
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
            raise FileExistsError(f"output directory {out_dir} exists and is not empty "
                                  "(pass overwrite=True / --overwrite to replace it)")


def generate_sequence(out_dir, seed: int, frames: int = 60, height: int = 256, width: int = 320,
                      texture_scarcity: float = 0.7, num_points: int = 3000, sfm_noise: bool = False,
                      fov_deg: float = 100.0, speed: float = 0.05,
                      occlusion_tol: float = DEFAULT_OCCLUSION_TOL, overwrite: bool = False,
                      progress: bool = False) -> pathlib.Path:
    """Render a synthetic endoscopy sequence into ``out_dir`` (layout: module docstring).

    seed: scene/path/noise seed (same seed + arguments -> identical bytes).
    texture_scarcity: 0 = clearly textured tissue, 1 = almost uniform albedo.
    num_points: 3D points in ``sparse/0`` (each seen by >= 2 frames, occlusion tested
    with ``occlusion_tol``, a relative depth tolerance).
    sfm_noise: jitter points (1% of scene depth), perturb poses (0.25 deg, 0.01),
    add ~2% outlier points with wrong tracks; ``ground_truth.npz`` keeps the truth.
    speed: mean camera advance per frame in tube radii.
    Writes to a temporary sibling folder and renames it at the end.  Returns the path.
    """
    _check_args(seed, frames, height, width, texture_scarcity, num_points, fov_deg, speed, occlusion_tol)
    frames, height, width, num_points = int(frames), int(height), int(width), int(num_points)
    out_dir = pathlib.Path(out_dir)
    _prepare_out_dir(out_dir, overwrite)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent))
    try:
        _generate_into(tmp, int(seed), frames, height, width, float(texture_scarcity), num_points,
                       bool(sfm_noise), float(fov_deg), float(speed), float(occlusion_tol), progress)
        if out_dir.exists():
            shutil.rmtree(out_dir)
        os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def build_scene(seed: int, frames: int, texture_scarcity: float = 0.7, speed: float = 0.05):
    """The scene and true trajectory of a sequence: (TubeScene, cam_from_world (N, 3, 4), u (N,)).

    Deterministic in its arguments (independent of the image size).
    """
    rng = np.random.default_rng([seed, 0])
    u_start = 2.0
    scene = make_scene(rng, u_start + speed * frames * 1.6 + 14.0, texture_scarcity)
    poses, u_cam = camera_path(scene, rng, frames, speed, u_start)
    return scene, poses, u_cam


def _generate_into(root: pathlib.Path, seed, frames, height, width, texture_scarcity, num_points,
                   sfm_noise, fov_deg, speed, occlusion_tol, progress) -> None:
    """Do the work of generate_sequence inside ``root`` (an empty folder)."""
    scene, poses, u_cam = build_scene(seed, frames, texture_scarcity, speed)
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
    xyz, src, pix, vis, xy = sample_surface_points(prng, K, poses, depths, masks, num_points, occlusion_tol)
    colors = np.stack([images[f][y, x] for f, (x, y) in zip(src, pix)]) if len(src) else np.zeros((0, 3), np.uint8)
    model_poses, outliers = poses, np.zeros(0, np.int64)
    if sfm_noise and len(xyz):
        xyz, model_poses, vis, xy, outliers = add_sfm_noise(np.random.default_rng([seed, 3]), xyz, poses, vis, xy, mask)
        colors = np.concatenate([colors, np.full((len(outliers), 3), 128, np.uint8)])
    write_colmap_model(root / "sparse" / "0", K, model_poses, height, width, names, xyz, colors, vis, xy)
    np.savez(root / "ground_truth.npz", K=K, cam_from_world=poses, names=np.array(names))
    meta = {
        "format_version": FORMAT_VERSION, "generator": "ddl_jax.data.synthetic", "seed": seed,
        "frames": frames, "height": height, "width": width, "texture_scarcity": texture_scarcity,
        "num_points": int(len(xyz) - len(outliers)), "num_points_requested": num_points,
        "sfm_noise": sfm_noise, "outlier_point3D_ids": [int(i + 1) for i in outliers],
        "fov_deg": fov_deg, "speed": speed, "occlusion_tol": occlusion_tol,
        "depth": "float32 camera z, 0 outside mask.png or where no surface",
        "pixel_convention": "integer (x, y) = pixel centre; COLMAP xy = ours + 0.5",
        "units": "mean tube radius = 1",
    }
    (root / "meta.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")


# --------------------------------------------------------------------------
# Ground truth access.
# --------------------------------------------------------------------------

def load_ground_truth(seq_dir):
    """Read ground_truth.npz -> dict(K (3, 3), cam_from_world (N, 3, 4), names list[str])."""
    with np.load(pathlib.Path(seq_dir) / "ground_truth.npz") as z:
        return {"K": z["K"], "cam_from_world": z["cam_from_world"], "names": [str(n) for n in z["names"]]}


def _load_depth_mask(seq_dir: pathlib.Path, name: str, shape=None):
    """Depth (H, W) float32 and mask (H, W) uint8 (all 255 when mask.png is absent) of a frame."""
    depth = np.load(seq_dir / "depth" / (pathlib.Path(name).stem + ".npy"))
    mpath = seq_dir / "mask.png"
    mask = cv2.imread(str(mpath), cv2.IMREAD_GRAYSCALE) if mpath.exists() else np.full(depth.shape, 255, np.uint8)
    return depth, mask


def dense_correspondences(seq_dir, i: int, j: int, occlusion_tol: float = DEFAULT_OCCLUSION_TOL):
    """Where every pixel of frame i lands in frame j.

    Back-projects pixel centres of frame i with its depth, projects into frame j.
    Returns points_j (H, W, 2) float32 (x, y) in frame j (-1 where not valid) and
    valid (H, W) bool: depth_i > 0, inside mask_i, in front of camera j, inside
    frame j and its mask, and bilinear depth_j at the projection agrees with the
    projected z within ``occlusion_tol * z`` (so points hidden in j are invalid).
    """
    seq_dir = pathlib.Path(seq_dir)
    gt = load_ground_truth(seq_dir)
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

def save_preview(seq_dir, out_png, i: int = 0, j: int | None = None, num_matches: int = 30,
                 seed: int = 0, scale: int = 2) -> pathlib.Path:
    """Two frames side by side with lines between COLMAP-model correspondences.

    Uses the points of ``sparse/0`` observed in both frames (their 2D observations
    minus 0.5).  j defaults to i + 10 (clipped).  Returns out_png's path.
    """
    import pycolmap

    seq_dir, out_png = pathlib.Path(seq_dir), pathlib.Path(out_png)
    rec = pycolmap.Reconstruction(str(seq_dir / "sparse" / "0"))
    by_name = {img.name: img for img in rec.images.values()}
    names = sorted(by_name)
    j = min(i + 10, len(names) - 1) if j is None else j
    ia, ib = by_name[names[i]], by_name[names[j]]
    obs_b = {p.point3D_id: p.xy for p in ib.points2D if p.has_point3D()}
    pairs = [(p.xy - 0.5, obs_b[p.point3D_id] - 0.5) for p in ia.points2D
             if p.has_point3D() and p.point3D_id in obs_b]
    rng = np.random.default_rng(seed)
    if len(pairs) > num_matches:
        pairs = [pairs[k] for k in np.sort(rng.choice(len(pairs), num_matches, replace=False))]
    a = cv2.imread(str(seq_dir / "images" / names[i]))
    b = cv2.imread(str(seq_dir / "images" / names[j]))
    h, w = a.shape[:2]
    canvas = cv2.resize(np.concatenate([a, b], 1), (2 * w * scale, h * scale), interpolation=cv2.INTER_CUBIC)
    sh = 4  # fixed-point bits for sub-pixel drawing

    def to_px(xy, off):
        return tuple(int(round(((v + 0.5) * scale - 0.5 + o) * (1 << sh))) for v, o in zip(xy, (off, 0)))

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
        cv2.putText(canvas, text, (x0, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out_png), canvas)
    return out_png


# --------------------------------------------------------------------------
# CLI.
# --------------------------------------------------------------------------

def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m ddl_jax.data.synthetic", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="output sequence folder")
    p.add_argument("--seed", type=int, required=True)
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--height", type=int, default=256)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--texture-scarcity", type=float, default=0.7, help="0 = textured, 1 = almost uniform")
    p.add_argument("--num-points", type=int, default=3000)
    p.add_argument("--sfm-noise", action="store_true", help="add SfM-like noise to sparse/0")
    p.add_argument("--fov-deg", type=float, default=100.0, help="horizontal field of view")
    p.add_argument("--speed", type=float, default=0.05, help="mean advance per frame (tube radii)")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty --out")
    p.add_argument("--preview", metavar="PNG", help="also write a two-frame correspondence preview")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point; returns the exit status (2 for bad arguments)."""
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        out = generate_sequence(args.out, args.seed, frames=args.frames, height=args.height,
                                width=args.width, texture_scarcity=args.texture_scarcity,
                                num_points=args.num_points, sfm_noise=args.sfm_noise,
                                fov_deg=args.fov_deg, speed=args.speed, overwrite=args.overwrite,
                                progress=True)
    except (ValueError, FileExistsError) as e:
        parser.error(str(e))
    print(f"wrote {out}")
    if args.preview:
        print(f"wrote {save_preview(out, args.preview)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
