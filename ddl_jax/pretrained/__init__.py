"""Weights shipped inside the package.

`load_pretrained()` returns `(model, variables)` of the default FC-DenseNet trained with
the RR loss on synthetic endoscopy sequences (see README, "The shipped model", for the
exact command, steps, time and machine). Files: `NAME.msgpack` (flax-serialised
`{'params', 'batch_stats'}`) and `NAME.json` (model config and training provenance).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

_DIR = Path(__file__).resolve().parent
FORMAT_VERSION = 1


def available() -> list[str]:
  """Names of the shipped models."""
  return sorted(p.stem for p in _DIR.glob("*.msgpack") if (_DIR / f"{p.stem}.json").is_file())


def _where(directory) -> Path:
  """The folder of `NAME.msgpack` + `NAME.json`: `directory`, or the package's own."""
  return Path(directory) if directory else _DIR


def info(name: str = "default", directory=None) -> dict:
  """The metadata (model config, training command, steps, time, machine) of a shipped model.

  `directory`: read `NAME.json` from there instead of the package (a model written by
  `save_pretrained(..., directory=...)`, e.g. by `experiments/device_train.sh`).
  """
  f = _where(directory) / f"{name}.json"
  if not f.is_file():
    where = f"in {directory}" if directory else f"(available: {available()})"
    raise FileNotFoundError(f"no shipped model {name!r} {where}: {f} not found")
  return json.loads(f.read_text())


def load_pretrained(name: str = "default", directory=None):
  """`(model, variables)` of a shipped model (or of `NAME.msgpack` + `NAME.json` in `directory`)."""
  from flax import serialization

  from ddl_jax.model import model_from_config, variable_shapes

  meta = info(name, directory)
  if meta.get("format_version") != FORMAT_VERSION:
    raise ValueError(
      f"shipped model {name!r}: unsupported format_version {meta.get('format_version')}"
    )
  model = model_from_config(meta["model"])
  target = __import__("jax").tree_util.tree_map(
    lambda s: np.zeros(s.shape, s.dtype), variable_shapes(model)
  )
  f = _where(directory) / f"{name}.msgpack"
  variables = serialization.from_bytes(target, f.read_bytes())
  return model, variables


def save_pretrained(model, variables, name: str, meta: dict, directory=None) -> Path:
  """Write `NAME.msgpack` + `NAME.json` (used once, to ship a trained model)."""
  from flax import serialization

  d = _where(directory)
  tree = {"params": variables["params"], "batch_stats": variables["batch_stats"]}
  tree = __import__("jax").tree_util.tree_map(np.asarray, tree)
  (d / f"{name}.msgpack").write_bytes(serialization.to_bytes(tree))
  (d / f"{name}.json").write_text(
    json.dumps({"format_version": FORMAT_VERSION, "model": model.config(), **meta}, indent=2)
  )
  return d / f"{name}.msgpack"
