"""Photometric augmentation of uint8 RGB frames (numpy/OpenCV), deterministic given an rng.

Used for training only (evaluation pipelines pass ``augment=None``). Each operation is
disabled by setting its magnitude to 0. Geometry is never changed, so correspondences stay
valid. Pixels outside the field-of-view mask keep their original value (the endoscope's dark
border stays dark).
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
  """Augmentation magnitudes (all drawn uniformly per image).

  Attributes:
    brightness: additive shift in ``[-b, b]`` (fraction of full range).
    contrast: multiplicative factor in ``[1 - c, 1 + c]`` around the image mean.
    gamma: exponent in ``[1 / (1 + g), 1 + g]`` (log-uniform).
    hue: hue rotation in ``[-h, h]`` (fraction of the hue circle).
    saturation: saturation factor in ``[1 - s, 1 + s]``.
    blur_prob: probability of a Gaussian blur with sigma in ``blur_sigma``.
    blur_sigma: ``(min, max)`` blur sigma in pixels.
    noise_std: Gaussian noise std drawn in ``[0, noise_std]`` (fraction of full range).
  """

  brightness: float = 0.1
  contrast: float = 0.2
  gamma: float = 0.2
  hue: float = 0.03
  saturation: float = 0.1
  blur_prob: float = 0.3
  blur_sigma: tuple[float, float] = (0.2, 1.2)
  noise_std: float = 0.02


def augment_image(
  image: np.ndarray,
  rng: np.random.Generator,
  config: AugmentConfig | None = None,
  mask: np.ndarray | None = None,
) -> np.ndarray:
  """Apply random photometric changes.

  Args:
    image: ``(H, W, 3)`` uint8 RGB.
    rng: numpy generator (the only source of randomness).
    config: magnitudes (default :class:`AugmentConfig`).
    mask: optional ``(H, W)`` field-of-view mask; pixels where it is 0 are left unchanged.
  Returns:
    ``(H, W, 3)`` uint8 RGB.
  """
  cfg = config or AugmentConfig()
  if image.dtype != np.uint8 or image.ndim != 3 or image.shape[-1] != 3:
    raise ValueError(f"augment_image expects (H, W, 3) uint8, got {image.shape} {image.dtype}")
  # Draw every random number up front, in a fixed order, so results depend only on rng.
  u = rng.uniform(-1.0, 1.0, size=6)
  blur_draw, blur_sigma_u = rng.uniform(size=2)
  noise_u = rng.uniform()
  noise_seed = int(rng.integers(0, 2**31 - 1))

  out = image
  if cfg.hue > 0 or cfg.saturation > 0:
    hsv = cv2.cvtColor(out, cv2.COLOR_RGB2HSV)  # uint8: H in [0, 180)
    h = hsv[..., 0].astype(np.int32)
    h = (h + int(round(u[0] * cfg.hue * 180.0))) % 180
    s = np.clip(hsv[..., 1].astype(np.float32) * (1.0 + u[1] * cfg.saturation), 0, 255)
    hsv = np.stack([h.astype(np.uint8), np.rint(s).astype(np.uint8), hsv[..., 2]], axis=-1)
    out = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
  x = out.astype(np.float32) / 255.0
  if cfg.gamma > 0:
    x = np.power(np.clip(x, 0.0, 1.0), np.float32(np.exp(u[2] * np.log1p(cfg.gamma))))
  if cfg.contrast > 0:
    mean = x.mean()
    x = (x - mean) * np.float32(1.0 + u[3] * cfg.contrast) + mean
  if cfg.brightness > 0:
    x = x + np.float32(u[4] * cfg.brightness)
  if cfg.blur_prob > 0 and blur_draw < cfg.blur_prob:
    lo, hi = cfg.blur_sigma
    sigma = float(lo + (hi - lo) * blur_sigma_u)
    if sigma > 0:
      x = cv2.GaussianBlur(x, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT)
  if cfg.noise_std > 0:
    std = np.float32(noise_u * cfg.noise_std)
    x = x + std * np.random.default_rng(noise_seed).standard_normal(x.shape, dtype=np.float32)
  res = np.clip(np.rint(x * 255.0), 0, 255).astype(np.uint8)
  if mask is not None:
    outside = np.asarray(mask) == 0
    res[outside] = image[outside]
  return res


class Augmenter:
  """Picklable ``(image, rng, mask) -> image`` wrapper around :func:`augment_image`."""

  def __init__(self, config: AugmentConfig | None = None):
    self.config = config or AugmentConfig()

  def __call__(
    self, image: np.ndarray, rng: np.random.Generator, mask: np.ndarray | None = None
  ) -> np.ndarray:
    return augment_image(image, rng, self.config, mask)
