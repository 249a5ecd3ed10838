"""Low-level array operations used by the network.

Kept in one place so that the convolution implementation can be swapped (for
example for a CPU-friendly custom VJP) without touching the model definition.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


def conv2d(x: jax.Array, kernel: jax.Array, bias: jax.Array | None, padding: int) -> jax.Array:
  """Stride-1 2D convolution, NHWC.

  Args:
    x: `(B, H, W, Cin)` input.
    kernel: `(kh, kw, Cin, Cout)` weights (HWIO).
    bias: `(Cout,)` or None.
    padding: symmetric zero padding in pixels (1 for 3x3 "same", 0 for 1x1).

  Returns:
    `(B, H + 2p - kh + 1, W + 2p - kw + 1, Cout)`.
  """
  y = jax.lax.conv_general_dilated(
      x, kernel, window_strides=(1, 1),
      padding=((padding, padding), (padding, padding)),
      dimension_numbers=("NHWC", "HWIO", "NHWC"),
      precision=jax.lax.Precision.HIGHEST)
  if bias is not None:
    y = y + bias
  return y


def max_pool_2x2(x: jax.Array) -> jax.Array:
  """2x2 max-pool with stride 2: `(B, H, W, C) -> (B, H // 2, W // 2, C)`."""
  b, h, w, c = x.shape
  x = x[:, : h // 2 * 2, : w // 2 * 2]
  return x.reshape(b, h // 2, 2, w // 2, 2, c).max(axis=(2, 4))


def upsample_nearest_2x(x: jax.Array) -> jax.Array:
  """Nearest-neighbour x2 upsampling: `(B, H, W, C) -> (B, 2H, 2W, C)`."""
  return jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)


def center_crop(x: jax.Array, height: int, width: int) -> jax.Array:
  """Centre crop `(B, H, W, C)` to `(B, height, width, C)` (offsets `(H - height) // 2`)."""
  dy = (x.shape[1] - height) // 2
  dx = (x.shape[2] - width) // 2
  return x[:, dy:dy + height, dx:dx + width]


def l2_normalize(x: jax.Array, axis: int = -1) -> jax.Array:
  """Divide by the L2 norm along `axis` (tiny floor so an all-zero vector stays finite)."""
  norm = jnp.sqrt(jnp.sum(jnp.square(x), axis=axis, keepdims=True))
  return x / jnp.maximum(norm, 1e-30)
