"""Weights shipped inside the package.

`load_pretrained()` returns `(model, variables)` of the default FC-DenseNet trained with
the RR loss on synthetic endoscopy sequences (see README, "The shipped model", for the
exact command, steps, time and machine). Files: `NAME.msgpack` (flax-serialised
`{'params', 'batch_stats'}`) and `NAME.json` (model config and training provenance), read
and written by `ddl_jax.checkpoints` (`load_msgpack`, `save_msgpack`); `ddl_jax.load("pretrained")`
is the same model.
"""

from __future__ import annotations

from pathlib import Path

from ddl_jax import checkpoints

_DIR = checkpoints.PRETRAINED_DIR


def available() -> list[str]:
  """Names of the shipped models."""
  return sorted(p.stem for p in _DIR.glob("*.msgpack") if (_DIR / f"{p.stem}.json").is_file())


def _file(name: str, directory) -> Path:
  """`NAME.msgpack` in `directory` (default: the package); FileNotFoundError without its JSON."""
  d = Path(directory) if directory else _DIR
  if not (d / f"{name}.json").is_file():
    where = f"in {directory}" if directory else f"(available: {available()})"
    raise FileNotFoundError(f"no shipped model {name!r} {where}: {d / f'{name}.json'} not found")
  return d / f"{name}.msgpack"


def info(name: str = "default", directory=None) -> dict:
  """The metadata (model config, training command, steps, time, machine) of a shipped model.

  `directory`: read `NAME.json` from there instead of the package (a model written by
  `save_pretrained(..., directory=...)`, e.g. by `experiments/ship_model.py --out_dir DIR`).
  """
  return checkpoints.msgpack_info(_file(name, directory))


def load_pretrained(name: str = "default", directory=None):
  """`(model, variables)` of a shipped model (or of `NAME.msgpack` + `NAME.json` in `directory`)."""
  return checkpoints.load_msgpack(_file(name, directory))


def save_pretrained(model, variables, name: str, meta: dict, directory=None) -> Path:
  """Write `NAME.msgpack` + `NAME.json` (used once, to ship a trained model)."""
  return checkpoints.save_msgpack(
    Path(directory or _DIR) / f"{name}.msgpack", model, variables, meta
  )
