"""ddl-jax: dense descriptor learning with the Relative Response loss, in JAX/Flax.

Functional API (arrays NHWC; points are (x, y) pixel coordinates, nearest-pixel
sampling): see README.md for shapes.

The names below (and every submodule, e.g. `ddl_jax.sfm`) load on first use, so tools
that need no jax (`python -m ddl_jax.data.synthetic`, its worker processes) start
without importing it.
"""

import importlib
import zlib  # noqa: F401  (load libz before pycolmap can: see ddl_jax/sequences.py)

__version__ = "0.1.0"

# public name -> the submodule that defines it
_EXPORTS = {
  "FCDenseNet": "model",
  "preprocess": "model",
  "describe": "model",
  "init_variables": "model",
  "count_params": "model",
  "model_from_config": "model",
  "poi_heatmaps": "losses",
  "sample_descriptors": "losses",
  "soft_response": "losses",
  "relative_response_loss": "losses",
  "symmetric_loss": "losses",
  "LOSSES": "losses",
  "dense_match": "matching",
  "dense_match_batched": "matching",
  "fast_dense_match": "fast_matching",
  "fast_dense_match_batched": "fast_matching",
  "load": "checkpoints",
  "load_torch_checkpoint": "torch_checkpoint",
  "save_model": "checkpoints",
  "load_model": "checkpoints",
  "load_pretrained": "pretrained",
  "DDLError": "errors",
  "ConfigError": "errors",
  "CheckpointError": "errors",
  "SequenceError": "errors",
  "EvalError": "errors",
}

__all__ = [
  "FCDenseNet",
  "preprocess",
  "describe",
  "init_variables",
  "count_params",
  "model_from_config",
  "poi_heatmaps",
  "sample_descriptors",
  "soft_response",
  "relative_response_loss",
  "symmetric_loss",
  "LOSSES",
  "dense_match",
  "dense_match_batched",
  "fast_dense_match",
  "fast_dense_match_batched",
  "metrics",
  "load",
  "load_torch_checkpoint",
  "save_model",
  "load_model",
  "load_pretrained",
  "DDLError",
  "ConfigError",
  "CheckpointError",
  "SequenceError",
  "EvalError",
]


def __getattr__(name: str):
  if name in _EXPORTS:
    value = getattr(importlib.import_module(f"ddl_jax.{_EXPORTS[name]}"), name)
  elif not name.startswith("__"):
    try:  # a submodule: `import ddl_jax; ddl_jax.metrics.pck(...)`
      value = importlib.import_module(f"ddl_jax.{name}")
    except ModuleNotFoundError as e:
      if e.name != f"ddl_jax.{name}":
        raise
      raise AttributeError(f"module 'ddl_jax' has no attribute {name!r}") from None
  else:
    raise AttributeError(f"module 'ddl_jax' has no attribute {name!r}")
  globals()[name] = value
  return value


def __dir__():
  return sorted(set(globals()) | set(__all__))
