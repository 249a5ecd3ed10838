"""Low-level array operations used by the network.

Kept in one place so that the convolution implementation can be swapped without
touching the model definition.

Convolution implementations (`conv2d(..., impl=...)`; the network passes its
`FCDenseNet.conv_impl` field, set by training from `config.model.conv_impl`):

* `"xla"`: `lax.conv_general_dilated` and XLA's own gradient.
* `"custom"`: the same forward convolution (on the explicitly padded input, which is kept
  as the residual) with a custom VJP: the input gradient is a convolution of the output
  gradient with the flipped, transposed kernel; the weight gradient, where the layer has
  at least as many input as output channels (all DenseNet layers but the first: 16..226
  -> 10, 30 -> 30), is one matrix product of the padded input's rows with the `kh * kw`
  row-shifted copies of the (narrower) output gradient, im2col-style on the small side,
  instead of XLA's weight-gradient convolution (transposes + a window reduction, slow on
  XLA:CPU); other layers keep XLA's weight gradient. 1x1 convolutions are plain matrix products in both
  directions. Same results as `"xla"` to float rounding (tests: float64 to 1e-10).
* `"auto"` (default): `"custom"` when JAX's default backend is the CPU, `"xla"` otherwise
  (GPU/TPU convolution gradients are library calls there).

The choice is an argument, read when a function is traced: a model with another
`conv_impl` is another (hashable) module, so a jitted function of it is traced anew.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

_DN = ("NHWC", "HWIO", "NHWC")
CONV_IMPLS = ("auto", "custom", "xla")
PRECISIONS = ("auto", "highest", "high", "default")


# ----------------------------------------------------------------------------- convolution


def _conv_xla(x, kernel, padding, prec):
  return jax.lax.conv_general_dilated(
    x,
    kernel,
    window_strides=(1, 1),
    padding=((padding, padding), (padding, padding)),
    dimension_numbers=_DN,
    precision=prec,
  )


def _matmul_1x1(x, kernel, prec):
  """1x1 convolution as a matrix product over channels."""
  return jnp.einsum("bhwc,co->bhwo", x, kernel[0, 0], precision=prec)


def _pad_hw(x, padding):
  if not padding:
    return x
  return jnp.pad(x, ((0, 0), (padding, padding), (padding, padding), (0, 0)))


def _conv_valid(xp, kernel, prec):
  return jax.lax.conv_general_dilated(
    xp, kernel, (1, 1), "VALID", dimension_numbers=_DN, precision=prec
  )


def _is_1x1(kernel, padding):
  return kernel.shape[:2] == (1, 1) and padding == 0


def _input_grad(g, kernel, padding, x_shape, prec):
  """d conv / d x: correlate `g` with the spatially flipped kernel, in/out channels swapped."""
  kh, kw = kernel.shape[:2]
  if (kh, kw) == (1, 1) and padding == 0:
    return jnp.einsum("bhwo,co->bhwc", g, kernel[0, 0], precision=prec)
  k_t = jnp.flip(kernel, (0, 1)).transpose(0, 1, 3, 2)
  ph, pw = kh - 1 - padding, kw - 1 - padding
  dx = jax.lax.conv_general_dilated(
    g,
    k_t,
    window_strides=(1, 1),
    padding=((ph, ph), (pw, pw)),
    dimension_numbers=_DN,
    precision=prec,
  )
  assert dx.shape == tuple(x_shape), (dx.shape, x_shape)
  return dx


# 3x3 weight gradients with at least this many input channels per output channel use the
# shifted-output-gradient matrix product below (every 3x3 layer of the default network
# but the first); the others XLA's own weight gradient. Measured in the full train step:
# 1.0 was 6-9 % faster than 2.5 (which left the 30 -> 30 up-sampling convolutions to XLA).
_SHIFTED_DW_MIN_RATIO = 1.0


def _kernel_grad_shifted(xp, g, kernel_shape, prec):
  """d conv / d kernel of a VALID convolution of the padded input `xp`, as one matrix product.

  Both arrays are laid out on the padded frame `(B, Hp, Wp)` and flattened to rows
  (`g` is zero-extended to the frame), so kernel tap `(i, j)` is a shift of the rows by
  `i * Wp + j`: `dw[i, j] = sum_q xp[q + off] g[q] = xp^T @ g[q - off]`. Stacking the
  `kh * kw` shifted copies of `g` (the narrow side: `Cout` columns each) gives
  `dw = xp_rows^T @ G_shifted`, a `(Cin, B*Hp*Wp) x (B*Hp*Wp, kh*kw*Cout)` product, instead
  of `kh * kw` thin products over strided views (or XLA's transposes + window reduction).
  """
  kh, kw, cin, cout = kernel_shape
  b, hp, wp, _ = xp.shape
  n = b * hp * wp
  xf = xp.reshape(n, cin)
  gf = jnp.pad(g, ((0, 0), (0, hp - g.shape[1]), (0, wp - g.shape[2]), (0, 0))).reshape(n, cout)
  offs = [i * wp + j for i in range(kh) for j in range(kw)]
  m = max(offs)
  gp = jnp.pad(gf, ((m, 0), (0, 0)))
  shifted = jnp.concatenate([gp[m - o : m - o + n] for o in offs], axis=1)  # (n, kh*kw*Cout)
  dw = jnp.dot(xf.T, shifted, precision=prec)  # (Cin, kh*kw*Cout)
  return dw.reshape(cin, kh, kw, cout).transpose(1, 2, 0, 3)


def _kernel_grad(xp, g, kernel_shape, prec):
  """d conv / d kernel of `_conv_valid(xp, kernel)` (1x1: one matrix product)."""
  kh, kw, cin, cout = kernel_shape
  if (kh, kw) == (1, 1):
    return jnp.dot(xp.reshape(-1, cin).T, g.reshape(-1, cout), precision=prec).reshape(kernel_shape)
  if cin >= _SHIFTED_DW_MIN_RATIO * cout:
    return _kernel_grad_shifted(xp, g, kernel_shape, prec)
  # More outputs than inputs (the first layer, 3 -> 16): shifting the wider output
  # gradient would copy more than XLA's weight gradient costs there.
  # The zero kernel must vary like the data (inside shard_map), or the vjp would insert a
  # cast whose transpose already sums the weight gradient over devices
  zero = _match_vma(jnp.zeros(kernel_shape, g.dtype), xp)
  return jax.vjp(lambda k: _conv_valid(xp, k, prec), zero)[1](g)[0]


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _conv_custom(x, kernel, padding, prec):
  return _conv_custom_fwd(x, kernel, padding, prec)[0]


def _conv_custom_fwd(x, kernel, padding, prec):
  if _is_1x1(kernel, padding):
    return _matmul_1x1(x, kernel, prec), (x, kernel)
  # The padded input is the residual: the pad fuses into the producer of `x`, and the
  # weight gradient needs exactly this frame.
  xp = _pad_hw(x, padding)
  return _conv_valid(xp, kernel, prec), (xp, kernel)


def _conv_custom_bwd(padding, prec, res, g):
  xp, kernel = res
  b, hp, wp, cin = xp.shape
  x_shape = (b, hp - 2 * padding, wp - 2 * padding, cin)
  dx = _input_grad(g, kernel, padding, x_shape, prec)
  dk = _kernel_grad(xp, g, kernel.shape, prec)
  # cotangents must carry their primal's varying axes (inside shard_map)
  return _match_vma(dx, xp), _match_vma(dk, kernel)


_conv_custom.defvjp(_conv_custom_fwd, _conv_custom_bwd)


def _match_vma(kernel, x):
  """Inside `shard_map`, mark a replicated kernel as varying over the axes `x` varies on.

  A `custom_vjp` must return cotangents of the same (varying/unvarying) type as its inputs;
  the weight gradient of a sharded batch varies over the batch axis. Casting the kernel to
  varying first makes its cotangent flow back through the cast, whose transpose sums it
  over devices, exactly as XLA's own convolution gradient does.
  """

  def varying(a):
    t = jax.typeof(a)
    if hasattr(t, "manual_axis_type"):  # jax >= 0.10
      return set(t.manual_axis_type.varying)
    return set(getattr(t, "vma", ()))  # older releases

  missing = tuple(sorted(varying(x) - varying(kernel)))
  return jax.lax.pcast(kernel, missing, to="varying") if missing else kernel


def resolve_conv_impl(impl: str = "auto") -> str:
  """`"custom"` or `"xla"`: what `impl` (`"auto"`, `"custom"` or `"xla"`) means on the default backend."""
  impl = str(impl).lower()
  if impl not in CONV_IMPLS:
    raise ValueError(f"conv impl must be one of {CONV_IMPLS}, got {impl!r}")
  if impl == "auto":
    return "custom" if jax.default_backend() == "cpu" else "xla"
  return impl


def precision_name(precision: str = "auto") -> str:
  """`"highest"`, `"high"` or `"default"`: what a name in `PRECISIONS` means here.

  `"auto"`: `"highest"` on the CPU (float32 products, where it costs nothing) and
  `"default"` on GPU/TPU (one TF32 or bf16 pass on tensor cores; docs/results.md has its
  measured effect on the matches); the others as `jax.lax.Precision`'s (`"high"`: bf16x3).
  """
  name = str(precision).lower()
  if name not in PRECISIONS:
    raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
  if name == "auto":
    return "highest" if jax.default_backend() == "cpu" else "default"
  return name


def resolve_precision(precision: str = "auto") -> jax.lax.Precision:
  """The `jax.lax.Precision` of a name in `PRECISIONS` (`precision_name`)."""
  return getattr(jax.lax.Precision, precision_name(precision).upper())


def conv2d(
  x: jax.Array,
  kernel: jax.Array,
  bias: jax.Array | None,
  padding: int,
  impl: str = "auto",
  precision: str = "auto",
) -> jax.Array:
  """Stride-1 2D convolution, NHWC.

  Args:
    x: `(B, H, W, Cin)` input.
    kernel: `(kh, kw, Cin, Cout)` weights (HWIO).
    bias: `(Cout,)` or None.
    padding: symmetric zero padding in pixels (1 for 3x3 "same", 0 for 1x1).
    impl: `"auto"` (default), `"custom"` or `"xla"` (see the module docstring).
    precision: product precision of the convolution and its gradients, one of `PRECISIONS`
      (`resolve_precision`).

  Returns:
    `(B, H + 2p - kh + 1, W + 2p - kw + 1, Cout)`.
  """
  padding = int(padding)
  prec = resolve_precision(precision)
  if resolve_conv_impl(impl) == "custom":
    y = _conv_custom(x, _match_vma(kernel, x), padding, prec)
  else:
    y = _conv_xla(x, kernel, padding, prec)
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
  return x[:, dy : dy + height, dx : dx + width]


def l2_normalize(x: jax.Array, axis: int = -1) -> jax.Array:
  """Divide by the L2 norm along `axis` (tiny floor so an all-zero vector stays finite)."""
  norm = jnp.sqrt(jnp.sum(jnp.square(x), axis=axis, keepdims=True))
  return x / jnp.maximum(norm, 1e-30)
