"""The lightweight FC-DenseNet descriptor network of Liu et al. (CVPR 2020).

Layout follows the authors' PyTorch implementation exactly (see
`tests/data/original_parity/README.md`), in NHWC:

* DenseLayer: BatchNorm -> ReLU -> 3x3 conv producing `growth_rate` channels.
* DenseBlock: each layer sees the running concatenation `[input, new_0, ...]`;
  down-path blocks return everything, up-path blocks (and the bottleneck) return
  only their new features, except the last up block.
* TransitionDown: BatchNorm -> ReLU -> 1x1 conv -> 2x2 max-pool.
* TransitionUp: nearest x2 upsampling -> 3x3 conv -> centre crop to the skip ->
  `concat([up, skip])`.
* Final 1x1 conv to `feature_length`, then L2 normalisation along channels.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from ddl_jax import ops

# Kaiming normal, fan-in, ReLU gain: what the original `kaiming_weight_zero_bias` uses.
_kaiming = nn.initializers.variance_scaling(2.0, "fan_in", "normal")


class Conv(nn.Module):
  """Stride-1 convolution with bias; params `kernel (k, k, Cin, Cout)`, `bias (Cout,)`."""

  features: int
  kernel_size: int
  conv_impl: str = "auto"
  precision: str = "auto"

  @nn.compact
  def __call__(self, x):
    kernel = self.param(
      "kernel", _kaiming, (self.kernel_size, self.kernel_size, x.shape[-1], self.features)
    )
    bias = self.param("bias", nn.initializers.zeros, (self.features,))
    return ops.conv2d(
      x, kernel, bias, padding=self.kernel_size // 2, impl=self.conv_impl, precision=self.precision
    )


class BatchNorm(nn.Module):
  """BatchNorm2d with PyTorch semantics (eps 1e-5, momentum 0.1).

  Train mode normalises with the batch mean and *biased* variance over (N, H, W)
  (and over devices when `axis_name` is set) and updates the running variance with
  the *unbiased* estimate, exactly as `torch.nn.BatchNorm2d` does.
  """

  axis_name: str | None = None
  momentum: float = 0.1
  epsilon: float = 1e-5

  @nn.compact
  def __call__(self, x, train: bool):
    c = x.shape[-1]
    scale = self.param("scale", nn.initializers.ones, (c,))
    bias = self.param("bias", nn.initializers.zeros, (c,))
    ra_mean = self.variable("batch_stats", "mean", lambda: jnp.zeros((c,), jnp.float32))
    ra_var = self.variable("batch_stats", "var", lambda: jnp.ones((c,), jnp.float32))
    if train:
      axes = tuple(range(x.ndim - 1))
      n = np.prod([x.shape[a] for a in axes])
      mean = jnp.mean(x, axis=axes)
      if self.axis_name is not None:
        mean = jax.lax.pmean(mean, self.axis_name)
        n = n * jax.lax.axis_size(self.axis_name)
      # Biased variance about the (global) batch mean; equal shards, so pmean is exact.
      var = jnp.mean(jnp.square(x - mean), axis=axes)
      if self.axis_name is not None:
        var = jax.lax.pmean(var, self.axis_name)
      if not self.is_initializing():
        unbiased = var * (n / max(n - 1, 1))
        ra_mean.value = (1 - self.momentum) * ra_mean.value + self.momentum * mean
        ra_var.value = (1 - self.momentum) * ra_var.value + self.momentum * unbiased
    else:
      mean, var = ra_mean.value, ra_var.value
    y = (x - mean) * jax.lax.rsqrt(var + self.epsilon)
    return y * scale + bias


class DenseLayer(nn.Module):
  """BN -> ReLU -> 3x3 conv: `(B, H, W, Cin) -> (B, H, W, growth_rate)`."""

  growth_rate: int
  axis_name: str | None = None
  conv_impl: str = "auto"
  precision: str = "auto"

  @nn.compact
  def __call__(self, x, train: bool):
    x = BatchNorm(axis_name=self.axis_name, name="norm")(x, train)
    return Conv(self.growth_rate, 3, self.conv_impl, self.precision, name="conv")(nn.relu(x))


class DenseBlock(nn.Module):
  """`num_layers` DenseLayers on the running concatenation.

  Returns `(B, H, W, Cin + n * g)` (all features) or, with `new_only`, `(B, H, W, n * g)`.
  """

  num_layers: int
  growth_rate: int
  new_only: bool
  axis_name: str | None = None
  conv_impl: str = "auto"
  precision: str = "auto"

  @nn.compact
  def __call__(self, x, train: bool):
    new = []
    for j in range(self.num_layers):
      out = DenseLayer(
        self.growth_rate, self.axis_name, self.conv_impl, self.precision, name=f"layer{j}"
      )(x, train)
      x = jnp.concatenate([x, out], axis=-1)
      new.append(out)
    return jnp.concatenate(new, axis=-1) if self.new_only else x


class TransitionDown(nn.Module):
  """BN -> ReLU -> 1x1 conv -> 2x2 max-pool: `(B, H, W, C) -> (B, H/2, W/2, C)`."""

  axis_name: str | None = None
  conv_impl: str = "auto"
  precision: str = "auto"

  @nn.compact
  def __call__(self, x, train: bool):
    x = BatchNorm(axis_name=self.axis_name, name="norm")(x, train)
    x = Conv(x.shape[-1], 1, self.conv_impl, self.precision, name="conv")(nn.relu(x))
    return ops.max_pool_2x2(x)


class TransitionUp(nn.Module):
  """Nearest x2 -> 3x3 conv -> centre crop to skip -> concat([up, skip])."""

  conv_impl: str = "auto"
  precision: str = "auto"

  @nn.compact
  def __call__(self, x, skip):
    x = ops.upsample_nearest_2x(x)
    x = Conv(x.shape[-1], 3, self.conv_impl, self.precision, name="conv")(x)
    x = ops.center_crop(x, skip.shape[1], skip.shape[2])
    return jnp.concatenate([x, skip], axis=-1)


class FCDenseNet(nn.Module):
  """Lightweight FC-DenseNet producing unit-norm dense descriptors.

  `model.apply(variables, images, train=False)` maps normalised images
  `(B, H, W, in_channels)` float32 (see `preprocess`) to `(B, H, W, feature_length)`
  descriptors with unit L2 norm along the last axis. `H` and `W` must be multiples of
  `stride = 2 ** len(down_blocks)`; use `describe` for any size.

  With `train=True`, BatchNorm uses batch statistics and updates the `batch_stats`
  collection (pass `mutable=["batch_stats"]`); `axis_name` synchronises the
  statistics across devices (inside `shard_map`/`pmap`). `conv_impl` picks the
  convolution implementation (`"auto"`, `"custom"` or `"xla"`; see `ddl_jax.ops`), read
  when the network is traced; it changes speed, not results. `precision` (`"auto"`,
  `"highest"`, `"high"`, `"default"`; `ops.resolve_precision`) is the convolutions'
  product precision: `"auto"` is float32 on the CPU and the accelerator's fast pass
  (TF32/bf16) on GPU/TPU.
  """

  down_blocks: Sequence[int] = (3, 3, 3, 3, 3)
  up_blocks: Sequence[int] = (3, 3, 3, 3, 3)
  bottleneck_layers: int = 4
  growth_rate: int = 10
  first_conv_channels: int = 16
  feature_length: int = 256
  in_channels: int = 3
  axis_name: str | None = None
  conv_impl: str = "auto"
  precision: str = "auto"

  @property
  def stride(self) -> int:
    return 2 ** len(self.down_blocks)

  def config(self) -> dict[str, Any]:
    """The architecture's constructor arguments as a JSON-friendly dict (without `axis_name`,
    `conv_impl` and `precision`, which change how it runs, not what it learns)."""
    return {
      "down_blocks": list(self.down_blocks),
      "up_blocks": list(self.up_blocks),
      "bottleneck_layers": self.bottleneck_layers,
      "growth_rate": self.growth_rate,
      "first_conv_channels": self.first_conv_channels,
      "feature_length": self.feature_length,
      "in_channels": self.in_channels,
    }

  @nn.compact
  def __call__(self, images, train: bool = False):
    check_network_input(images.shape, self.stride, self.in_channels)
    if len(self.up_blocks) != len(self.down_blocks):
      raise ValueError(
        f"FCDenseNet needs as many up blocks as down blocks, got "
        f"down_blocks={tuple(self.down_blocks)} up_blocks={tuple(self.up_blocks)}"
      )
    ops.resolve_conv_impl(self.conv_impl)  # a clear error for an unknown name
    ops.resolve_precision(self.precision)
    kw = dict(axis_name=self.axis_name, conv_impl=self.conv_impl, precision=self.precision)
    ck = dict(conv_impl=self.conv_impl, precision=self.precision)
    g = self.growth_rate
    x = Conv(self.first_conv_channels, 3, **ck, name="firstconv")(images)
    skips = []
    for i, n in enumerate(self.down_blocks):
      x = DenseBlock(n, g, new_only=False, **kw, name=f"down{i}")(x, train)
      skips.append(x)
      x = TransitionDown(**kw, name=f"transdown{i}")(x, train)
    x = DenseBlock(self.bottleneck_layers, g, new_only=True, **kw, name="bottleneck")(x, train)
    last = len(self.up_blocks) - 1
    for i, n in enumerate(self.up_blocks):
      x = TransitionUp(**ck, name=f"transup{i}")(x, skips[-1 - i])
      x = DenseBlock(n, g, new_only=i != last, **kw, name=f"up{i}")(x, train)
    x = Conv(self.feature_length, 1, **ck, name="finalconv")(x)
    return ops.l2_normalize(x, axis=-1)


def check_network_input(shape: Sequence[int], stride: int, in_channels: int) -> None:
  """Raise a clear `ValueError` unless `shape` is `(B, H, W, in_channels)` with H, W % stride == 0."""
  if len(shape) != 4:
    raise ValueError(f"expected images of shape (B, H, W, {in_channels}), got {tuple(shape)}")
  _, h, w, c = shape
  if c != in_channels:
    raise ValueError(
      f"expected {in_channels} input channels (B, H, W, {in_channels}), "
      f"got {c} (shape {tuple(shape)})"
    )
  bad = [(name, v) for name, v in (("height", h), ("width", w)) if v % stride or v == 0]
  if bad:

    def nearest(v):
      return max(stride, int(round(v / stride)) * stride)

    parts = ", ".join(f"{name} {v} (nearest valid: {nearest(v)})" for name, v in bad)
    raise ValueError(
      f"FCDenseNet needs H and W divisible by its stride {stride} (2**len(down_blocks)); "
      f"got {parts}. Use ddl_jax.describe() to pad images of any size."
    )


_LUT = ((np.arange(256, dtype=np.float64) / 255.0 - 0.5) / 0.5).astype(np.float32)


def preprocess(images_uint8) -> jax.Array | np.ndarray:
  """RGB uint8 `(..., H, W, 3)` -> float32 `(x / 255 - 0.5) / 0.5` in [-1, 1].

  Evaluated through a float64-derived lookup table, so it is bit-identical to the
  original normalisation. numpy in -> numpy out; jax in -> jax out.
  """
  if images_uint8.dtype != np.uint8:
    raise ValueError(f"preprocess expects uint8 images, got dtype {images_uint8.dtype}")
  if isinstance(images_uint8, np.ndarray):
    return _LUT[images_uint8]
  return jnp.asarray(_LUT)[images_uint8]


def count_params(variables) -> int:
  """Number of trainable parameters in `variables['params']`."""
  return int(sum(np.prod(p.shape) for p in jax.tree_util.tree_leaves(variables["params"])))


def variable_shapes(model: FCDenseNet):
  """`{'params', 'batch_stats'}` as a tree of `jax.ShapeDtypeStruct` (nothing computed)."""
  s = model.stride
  dummy = jax.ShapeDtypeStruct((1, s, s, model.in_channels), jnp.float32)
  return jax.eval_shape(functools.partial(model.init, train=False), jax.random.PRNGKey(0), dummy)


def init_variables(model: FCDenseNet, seed: int = 0):
  """Initialise `{'params', 'batch_stats'}` for `model`, as the original code does.

  Conv kernels ~ Kaiming normal (fan-in, ReLU gain), biases 0, BatchNorm scale 1 and
  bias 0, running mean 0 and variance 1. Drawn with numpy from `seed` on the host (no
  XLA compilation, so it is instant); `model.init(key, x)` also works and gives the
  same structure with JAX random numbers.
  """
  if not isinstance(seed, (int, np.integer)):
    raise TypeError(f"init_variables takes an integer seed, got {type(seed).__name__}")
  shapes = variable_shapes(model)
  rng = np.random.default_rng(seed)

  def fill(path, leaf):
    name = path[-1].key
    if name == "kernel":
      fan_in = int(np.prod(leaf.shape[:-1]))
      return (rng.standard_normal(leaf.shape) * np.sqrt(2.0 / fan_in)).astype(np.float32)
    if name in ("scale", "var"):
      return np.ones(leaf.shape, np.float32)
    return np.zeros(leaf.shape, np.float32)

  return jax.tree_util.tree_map_with_path(fill, shapes)


@functools.lru_cache(maxsize=32)
def _jitted_apply(model: FCDenseNet):
  return jax.jit(lambda v, x: model.apply(v, x, train=False))


#: 1-px input shifts (dx, dy) averaged by `describe(..., shift_average=True)`.
SHIFTS = ((0, 0), (1, 0), (0, 1), (1, 1))


def describe(
  model: FCDenseNet,
  variables,
  images_uint8,
  batch_size: int = 4,
  pad_mode: str = "reflect",
  shift_average: bool = False,
) -> jax.Array:
  """Dense descriptors for images of any size.

  Pads each image at the bottom/right to a multiple of the network stride
  (`pad_mode` as in `numpy.pad`), runs the jitted eval-mode network in batches of
  `batch_size` (the last batch is padded so every call has the same shape) and crops
  back.

  `shift_average=True` runs the network on the image shifted by each of `SHIFTS`
  (content moved up/left by dx, dy px; the bottom/right edge repeated), moves each map
  back (its first dy rows / dx columns repeat the nearest computed ones), averages the
  four and re-normalises: 4x the compute. The network's stride-2 pooling makes its
  descriptors depend on the pixel parity, which biases dense matches from a 2-px grid
  of source points by a fraction of a pixel; the average has no parity dependence
  (docs/results.md, "Known limitations").

  Args:
    model: an `FCDenseNet`.
    variables: its `{'params', 'batch_stats'}`.
    images_uint8: `(B, H, W, 3)` or `(H, W, 3)` RGB uint8.

  Returns:
    `(B, H, W, feature_length)` float32 unit-norm descriptors (no batch axis if the
    input had none).
  """
  images = np.asarray(images_uint8)
  if images.ndim not in (3, 4) or images.shape[-1] != model.in_channels:
    raise ValueError(
      f"describe expects (B, H, W, {model.in_channels}) or (H, W, {model.in_channels}) "
      f"uint8 images, got shape {images.shape}"
    )
  single = images.ndim == 3
  if single:
    images = images[None]
  if images.dtype != np.uint8:
    raise ValueError(f"describe expects uint8 images, got dtype {images.dtype}")
  if images.shape[0] == 0:
    raise ValueError("describe got an empty batch (0 images)")
  if batch_size < 1:
    raise ValueError(f"batch_size must be >= 1, got {batch_size}")
  run = _shift_averaged if shift_average else _describe_batches
  desc = run(model, variables, images, batch_size, pad_mode)
  return desc[0] if single else desc


def _shift_averaged(model, variables, images, batch_size, pad_mode) -> jax.Array:
  """(B, H, W, 3) uint8 -> (B, H, W, C): `describe` averaged over `SHIFTS` (see there)."""
  _, h, w, _ = images.shape
  padded = np.pad(images, ((0, 0), (0, 1), (0, 1), (0, 0)), mode="edge")
  total = 0.0
  for dx, dy in SHIFTS:
    d = _describe_batches(
      model, variables, padded[:, dy : dy + h, dx : dx + w], batch_size, pad_mode
    )
    # d[y, x] describes pixel (x + dx, y + dy) of the input
    total = total + jnp.pad(d, ((0, 0), (dy, 0), (dx, 0), (0, 0)), mode="edge")[:, :h, :w]
  return total / jnp.maximum(jnp.linalg.norm(total, axis=-1, keepdims=True), 1e-12)


def _describe_batches(model, variables, images, batch_size, pad_mode) -> jax.Array:
  """(B, H, W, 3) uint8 (checked) -> (B, H, W, C): pad to the stride, batched jitted apply, crop."""
  b, h, w, _ = images.shape
  s = model.stride
  ph, pw = (-h) % s, (-w) % s
  if ph or pw:
    mode = pad_mode if (pad_mode != "reflect" or (ph < h and pw < w)) else "edge"
    images = np.pad(images, ((0, 0), (0, ph), (0, pw), (0, 0)), mode=mode)
  apply = _jitted_apply(model)
  bs = min(batch_size, b)
  outs = []
  for start in range(0, b, bs):
    chunk = images[start : start + bs]
    n = chunk.shape[0]
    if n < bs:
      chunk = np.concatenate([chunk, np.repeat(chunk[-1:], bs - n, axis=0)])
    out = apply(variables, preprocess(chunk))
    outs.append(out[:n, :h, :w])
  return outs[0] if len(outs) == 1 else jnp.concatenate(outs, axis=0)


def model_from_config(config: dict[str, Any]) -> FCDenseNet:
  """Build an `FCDenseNet` from `FCDenseNet.config()`-style keyword arguments (and `conv_impl`)."""
  fields = {f.name for f in dataclasses.fields(FCDenseNet)} - {"parent", "name", "axis_name"}
  unknown = set(config) - fields
  if unknown:
    raise ValueError(f"unknown FCDenseNet config keys: {sorted(unknown)}")
  kw = dict(config)
  for k in ("down_blocks", "up_blocks"):
    if k in kw:
      kw[k] = tuple(int(v) for v in kw[k])
  return FCDenseNet(**kw)
