"""Low-level array operations used by the network.

Kept in one place so that the convolution implementation can be swapped without
touching the model definition.

Convolution implementations (`set_conv_impl`, `conv_impl`, env `DDL_JAX_CONV_IMPL`):

* `"xla"`: `lax.conv_general_dilated` and XLA's own gradient.
* `"custom"`: the same forward convolution with a custom VJP: the input gradient is a
  convolution of the output gradient with the flipped, transposed kernel, and the weight
  gradient is a sum of matrix products over the `kh * kw` shifted views of the input
  (im2col-style), instead of XLA's weight-gradient convolution (slow on XLA:CPU). 1x1
  convolutions are plain matrix products in both directions.
* `"auto"` (default): `"custom"` when the program is lowered for the CPU, `"xla"` on other
  platforms (chosen per platform with `lax.platform_dependent`).

The choice is read when a function is traced: switch it before `jax.jit` traces (or
retraces) the code that calls `conv2d`.
"""
from __future__ import annotations

import contextlib
import functools
import os

import jax
import jax.numpy as jnp

_HI = jax.lax.Precision.HIGHEST
_DN = ("NHWC", "HWIO", "NHWC")
CONV_IMPLS = ("auto", "custom", "xla")
_conv_impl = os.environ.get("DDL_JAX_CONV_IMPL", "auto").strip().lower() or "auto"
if _conv_impl not in CONV_IMPLS:
  raise ValueError(f"DDL_JAX_CONV_IMPL must be one of {CONV_IMPLS}, got {_conv_impl!r}")


def set_conv_impl(impl: str) -> str:
  """Select the convolution implementation (`"auto"`, `"custom"` or `"xla"`); returns the old one.

  Takes effect for code traced afterwards (already-compiled `jax.jit` functions keep
  the implementation they were traced with).
  """
  global _conv_impl
  impl = str(impl).lower()
  if impl not in CONV_IMPLS:
    raise ValueError(f"conv impl must be one of {CONV_IMPLS}, got {impl!r}")
  old, _conv_impl = _conv_impl, impl
  return old


def get_conv_impl() -> str:
  """The current convolution implementation name."""
  return _conv_impl


@contextlib.contextmanager
def conv_impl(impl: str):
  """Context manager: `with ops.conv_impl("xla"): ...` (restores the previous choice)."""
  old = set_conv_impl(impl)
  try:
    yield
  finally:
    set_conv_impl(old)


# ----------------------------------------------------------------------------- convolution

def _conv_xla(x, kernel, padding):
  return jax.lax.conv_general_dilated(
      x, kernel, window_strides=(1, 1), padding=((padding, padding), (padding, padding)),
      dimension_numbers=_DN, precision=_HI)


def _matmul_1x1(x, kernel):
  """1x1 convolution as a matrix product over channels."""
  return jnp.einsum("bhwc,co->bhwo", x, kernel[0, 0], precision=_HI)


def _conv_forward(x, kernel, padding):
  if kernel.shape[:2] == (1, 1) and padding == 0:
    return _matmul_1x1(x, kernel)
  return _conv_xla(x, kernel, padding)


def _input_grad(g, kernel, padding, x_shape):
  """d conv / d x: correlate `g` with the spatially flipped kernel, in/out channels swapped."""
  kh, kw = kernel.shape[:2]
  if (kh, kw) == (1, 1) and padding == 0:
    return jnp.einsum("bhwo,co->bhwc", g, kernel[0, 0], precision=_HI)
  k_t = jnp.flip(kernel, (0, 1)).transpose(0, 1, 3, 2)
  ph, pw = kh - 1 - padding, kw - 1 - padding
  dx = jax.lax.conv_general_dilated(
      g, k_t, window_strides=(1, 1), padding=((ph, ph), (pw, pw)), dimension_numbers=_DN,
      precision=_HI)
  assert dx.shape == tuple(x_shape), (dx.shape, x_shape)
  return dx


def _kernel_grad(x, g, kernel_shape, padding):
  """d conv / d kernel: one matrix product per kernel tap over the shifted input views."""
  kh, kw, cin, cout = kernel_shape
  b, ho, wo, _ = g.shape
  g2 = g.reshape(b * ho * wo, cout)
  if (kh, kw) == (1, 1) and padding == 0:
    return jnp.dot(x.reshape(-1, cin).T, g2, precision=_HI).reshape(kernel_shape)
  xp = jnp.pad(x, ((0, 0), (padding, padding), (padding, padding), (0, 0)))
  taps = []
  for i in range(kh):
    for j in range(kw):
      view = xp[:, i:i + ho, j:j + wo, :].reshape(b * ho * wo, cin)
      taps.append(jnp.dot(view.T, g2, precision=_HI))
  return jnp.stack(taps).reshape(kernel_shape)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _conv_custom(x, kernel, padding):
  return _conv_forward(x, kernel, padding)


def _conv_custom_fwd(x, kernel, padding):
  return _conv_forward(x, kernel, padding), (x, kernel)


def _conv_custom_bwd(padding, res, g):
  x, kernel = res
  return _input_grad(g, kernel, padding, x.shape), _kernel_grad(x, g, kernel.shape, padding)


_conv_custom.defvjp(_conv_custom_fwd, _conv_custom_bwd)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _conv_auto(x, kernel, padding):
  return _conv_xla(x, kernel, padding)


def _conv_auto_fwd(x, kernel, padding):
  return _conv_auto(x, kernel, padding), (x, kernel)


def _conv_auto_bwd(padding, res, g):
  x, kernel = res

  def custom(x, kernel, g):
    return _conv_custom_bwd(padding, (x, kernel), g)

  def plain(x, kernel, g):
    return jax.vjp(lambda a, k: _conv_xla(a, k, padding), x, kernel)[1](g)

  return jax.lax.platform_dependent(x, kernel, g, cpu=custom, default=plain)


_conv_auto.defvjp(_conv_auto_fwd, _conv_auto_bwd)


def conv2d(x: jax.Array, kernel: jax.Array, bias: jax.Array | None, padding: int,
           impl: str | None = None) -> jax.Array:
  """Stride-1 2D convolution, NHWC.

  Args:
    x: `(B, H, W, Cin)` input.
    kernel: `(kh, kw, Cin, Cout)` weights (HWIO).
    bias: `(Cout,)` or None.
    padding: symmetric zero padding in pixels (1 for 3x3 "same", 0 for 1x1).
    impl: `"auto"`, `"custom"` or `"xla"`; default the global choice (`set_conv_impl`).

  Returns:
    `(B, H + 2p - kh + 1, W + 2p - kw + 1, Cout)`.
  """
  impl = _conv_impl if impl is None else str(impl).lower()
  padding = int(padding)
  if impl == "xla":
    y = _conv_xla(x, kernel, padding)
  elif impl == "custom":
    y = _conv_custom(x, kernel, padding)
  elif impl == "auto":
    y = _conv_auto(x, kernel, padding)
  else:
    raise ValueError(f"conv impl must be one of {CONV_IMPLS}, got {impl!r}")
  if bias is not None:
    y = y + bias
  return y


# ----------------------------------------------------------------------------- the rest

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
