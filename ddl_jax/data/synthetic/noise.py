"""Procedural noise for the synthetic renderer: lattice value noise, fBm, smooth series."""

from __future__ import annotations

import numpy as np

# --------------------------------------------------------------------------
# Lattice value noise (deterministic, seedable, vectorised).
# --------------------------------------------------------------------------

_LBITS = 6
_LSIZE = 1 << _LBITS  # lattice table is (64, 64, 64), flattened
_LMASK = _LSIZE - 1


def make_lattice(seed: int) -> np.ndarray:
  """Random lattice values (64**3,) float64 in [0, 1) for the noise functions."""
  return np.random.default_rng([seed, 99]).random(_LSIZE**3)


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


def fbm3(
  lattice: np.ndarray,
  p: np.ndarray,
  offset: int,
  octaves: int = 4,
  lacunarity: float = 2.03,
  gain: float = 0.5,
) -> np.ndarray:
  """Fractal sum of value noise. p (N, 3) -> (N,) roughly in [0, 1] (mean 0.5)."""
  total = np.zeros(len(p))
  amp, norm, scale = 1.0, 0.0, 1.0
  for o in range(octaves):
    total += amp * value_noise3(lattice, p * scale, offset + 5 * o + 1)
    norm += amp
    amp *= gain
    scale *= lacunarity
  return total / norm


def value_noise2_periodic(
  lattice: np.ndarray, x: np.ndarray, y: np.ndarray, period: int, plane: int
) -> np.ndarray:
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
