"""Training configuration: the checks `train_and_evaluate` runs first, and the tiny test network.

The configurations themselves are `ml_collections` files (`configs/default.py`,
`configs/synthetic.py`); `validate_config(config)` checks one before anything is compiled
or loaded, with a `ConfigError` naming the bad key. Importing this module does not import
jax.
"""

from __future__ import annotations

import types
from pathlib import Path

from ddl_jax.errors import ConfigError

#: The smallest FC-DenseNet that still has the skip connections (stride 4, 16-d descriptors):
#: the `quick` config variant, the tests and the benchmarks' `--tiny` runs.
TINY_MODEL = types.MappingProxyType(
  dict(
    down_blocks=(1, 1),
    up_blocks=(1, 1),
    bottleneck_layers=1,
    growth_rate=4,
    first_conv_channels=8,
    feature_length=16,
  )
)


def batch_size_message(key: str, value, n_devices: int) -> str:
  """Why `config.KEY = value` does not fit `n_devices`, and the sizes that would."""
  lower = max(n_devices, int(value) // n_devices * n_devices)
  ok = sorted({lower, lower + n_devices})
  return (
    f"config.{key}: {value} is not a positive multiple of the {n_devices} devices; "
    f"use a multiple of {n_devices}, e.g. {' or '.join(str(v) for v in ok)}"
  )


def _dirs(text) -> list[str]:
  return [t.strip() for t in str(text or "").split(",") if t.strip()]


def _check_model(config, need) -> int:
  from ddl_jax import ops

  m = config.model
  need(
    len(m.down_blocks) == len(m.up_blocks) and len(m.down_blocks) > 0,
    "model.up_blocks",
    f"needs as many up blocks as down blocks, got {tuple(m.down_blocks)} / {tuple(m.up_blocks)}",
  )
  impl = str(m.get("conv_impl", "auto")).lower()
  need(impl in ops.CONV_IMPLS, "model.conv_impl", f"{impl!r}; choose one of {ops.CONV_IMPLS}")
  prec = str(m.get("precision", "auto")).lower()
  need(prec in ops.PRECISIONS, "model.precision", f"{prec!r}; choose one of {ops.PRECISIONS}")
  return 2 ** len(m.down_blocks)


def _check_data(d, stride: int, need) -> None:
  for key in ("image_height", "image_width"):
    v = d.get(key)
    if v:
      need(
        int(v) % stride == 0,
        f"data.{key}",
        f"{v} is not divisible by the network stride {stride} (2**len(model.down_blocks)); "
        f"nearest valid: {max(stride, round(int(v) / stride) * stride)}",
      )
  if d.source == "synthetic":
    for key in ("height", "width"):
      v = int(d.synthetic[key])
      need(
        v % stride == 0,
        f"data.synthetic.{key}",
        f"{v} is not divisible by the network stride {stride}",
      )
  need(
    d.source in ("synthetic", "sequences", "tfds"),
    "data.source",
    f"unknown source {d.source!r}; choose synthetic, sequences or tfds",
  )
  if d.source == "sequences":
    dirs = _dirs(d.get("train_dirs", ""))
    need(dirs, "data.train_dirs", "no training sequence folder given")
    for t in dirs + _dirs(d.get("val_dirs", "")):
      need(Path(t).expanduser().is_dir(), "data.train_dirs/val_dirs", f"{t}: no such directory")
  if d.source == "tfds":
    need(
      d.get("tfds_data_dir") and Path(d.tfds_data_dir).is_dir(),
      "data.tfds_data_dir",
      f"{d.get('tfds_data_dir')!r}: no such directory",
    )
  if d.get("homography_prob"):
    need(
      Path(str(d.get("homography_photos", ""))).is_dir(),
      "data.homography_photos",
      f"{d.get('homography_photos')!r}: no such directory",
    )
  need(int(d.sampling_size) >= 1, "data.sampling_size", "must be >= 1")
  need(int(d.val_batch_size) >= 1, "data.val_batch_size", "must be >= 1")
  need(
    float(d.get("rim_band", 0.0)) >= 0,
    "data.rim_band",
    f"must be >= 0 (px), got {d.get('rim_band')}",
  )
  need(
    float(d.get("rim_weight", 1.0)) > 0,
    "data.rim_weight",
    f"must be > 0, got {d.get('rim_weight')}",
  )
  need(
    0 <= float(d.get("zoom_prob", 0.0)) <= 1,
    "data.zoom_prob",
    f"must be in [0, 1], got {d.get('zoom_prob')}",
  )
  need(
    float(d.get("zoom_max", 1.0)) >= 1, "data.zoom_max", f"must be >= 1, got {d.get('zoom_max')}"
  )


def validate_config(config, n_devices: int | None = None) -> None:
  """Fail fast (before any compile or data loading) with a `ConfigError` naming the bad key.

  `n_devices`: the devices the global batch is split over (default `jax.device_count()`);
  `data.batch_size` must be a multiple of it (the validation batch is padded instead).
  """
  from ddl_jax import losses

  def need(cond, key, msg):
    if not cond:
      raise ConfigError(f"config.{key}: {msg}")

  need(
    config.loss.name in losses.LOSSES,
    "loss.name",
    f"unknown loss {config.loss.name!r}; choose one of {sorted(losses.LOSSES)}",
  )
  stride = _check_model(config, need)
  _check_data(config.data, stride, need)
  if n_devices is None:
    import jax

    n_devices = jax.device_count()
  b = int(config.data.batch_size)
  if b < 1 or b % n_devices:
    raise ConfigError(batch_size_message("data.batch_size", config.data.batch_size, n_devices))
  o = config.optim
  need(
    0 < o.lr_min <= o.lr_max,
    "optim.lr_min",
    f"need 0 < lr_min <= lr_max, got {o.lr_min}, {o.lr_max}",
  )
  need(int(o.half_cycle_steps) >= 1, "optim.half_cycle_steps", "must be >= 1")
  need(int(config.num_steps) >= 1, "num_steps", "must be >= 1")
