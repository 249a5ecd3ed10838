"""The original PyTorch implementation's checkpoints: a `.pt` file -> `(model, variables)`.

The file is read by `ddl_jax.torch_pickle` (no torch needed, no code from the file run); the
state dict's tensor names and shapes give the FC-DenseNet hyper-parameters
(`infer_config`), and `_torch_name_map` maps each flax variable to its PyTorch tensor
(OIHW kernels become HWIO). `ddl_jax.load` reads `.pt` files through
`load_torch_checkpoint`; `python -m ddl_jax.convert` turns one into a model directory.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import jax
import numpy as np

from ddl_jax import torch_pickle
from ddl_jax.errors import CheckpointError
from ddl_jax.model import FCDenseNet, model_from_config, variable_shapes


def _read_state_dict(path: Path) -> dict[str, np.ndarray]:
  """The checkpoint's (prefix-stripped) state dict as numpy arrays; torch is not needed."""
  if not path.is_file():
    raise CheckpointError(f"{path}: no such checkpoint file")
  try:
    obj = torch_pickle.load(path)
  except torch_pickle.TorchFileError as e:  # corrupt file, foreign pickle, or a global refused
    reason = str(e).removeprefix(f"{path}: ")
    raise CheckpointError(f"{path}: not a readable PyTorch checkpoint ({reason})") from e
  if isinstance(obj, dict) and "model" in obj and isinstance(obj["model"], dict):
    obj = obj["model"]
  if (
    not isinstance(obj, dict)
    or not obj
    or not all(isinstance(k, str) and isinstance(v, np.ndarray) for k, v in obj.items())
  ):
    raise CheckpointError(
      f"{path}: expected a state dict (or a dict with a 'model' state dict) "
      f"of tensors, got {type(obj).__name__}"
    )
  return {(k[len("module.") :] if k.startswith("module.") else k): v for k, v in obj.items()}


def _count(keys, pattern: str) -> list[int]:
  """Sorted distinct integers captured by `pattern` among `keys`."""
  rx = re.compile(pattern)
  return sorted({int(m.group(1)) for k in keys if (m := rx.match(k))})


def infer_config(state: dict[str, np.ndarray], source: str = "checkpoint") -> dict[str, Any]:
  """Infer FCDenseNet hyper-parameters from the tensor names and shapes of a state dict."""
  keys = list(state)
  for req in ("firstconv.weight", "finalConv.weight"):
    if req not in state:
      raise CheckpointError(f"{source}: missing key {req!r}: not an FC-DenseNet state dict")
  downs = _count(keys, r"denseBlocksDown\.(\d+)\.")
  ups = _count(keys, r"denseBlocksUp\.(\d+)\.")
  if not downs or downs != list(range(len(downs))) or ups != list(range(len(ups))):
    raise CheckpointError(
      f"{source}: dense blocks are not numbered 0..n-1 (down {downs}, up {ups})"
    )
  down_blocks = [len(_count(keys, rf"denseBlocksDown\.{i}\.layers\.(\d+)\.")) for i in downs]
  up_blocks = [len(_count(keys, rf"denseBlocksUp\.{i}\.layers\.(\d+)\.")) for i in ups]
  bottleneck = len(_count(keys, r"bottleneck\.bottleneck\.layers\.(\d+)\."))
  first = state["firstconv.weight"]
  final = state["finalConv.weight"]
  g_key = "denseBlocksDown.0.layers.0.conv.weight"
  if g_key not in state or first.ndim != 4 or final.ndim != 4:
    raise CheckpointError(f"{source}: missing or malformed {g_key!r}/firstconv/finalConv")
  return {
    "down_blocks": down_blocks,
    "up_blocks": up_blocks,
    "bottleneck_layers": bottleneck,
    "growth_rate": int(state[g_key].shape[0]),
    "first_conv_channels": int(first.shape[0]),
    "feature_length": int(final.shape[0]),
    "in_channels": int(first.shape[1]),
  }


def _torch_name_map(config: dict[str, Any]) -> dict[tuple[str, ...], str]:
  """Map flax variable paths (collection, module..., leaf) to torch key prefixes + leaf."""
  m: dict[tuple[str, ...], str] = {}

  def conv(flax_path, torch_prefix):
    m[("params", *flax_path, "kernel")] = f"{torch_prefix}.weight"
    m[("params", *flax_path, "bias")] = f"{torch_prefix}.bias"

  def bn(flax_path, torch_prefix):
    m[("params", *flax_path, "scale")] = f"{torch_prefix}.weight"
    m[("params", *flax_path, "bias")] = f"{torch_prefix}.bias"
    m[("batch_stats", *flax_path, "mean")] = f"{torch_prefix}.running_mean"
    m[("batch_stats", *flax_path, "var")] = f"{torch_prefix}.running_var"

  def block(flax_name, torch_prefix, n):
    for j in range(n):
      bn((flax_name, f"layer{j}", "norm"), f"{torch_prefix}.layers.{j}.norm")
      conv((flax_name, f"layer{j}", "conv"), f"{torch_prefix}.layers.{j}.conv")

  conv(("firstconv",), "firstconv")
  for i, n in enumerate(config["down_blocks"]):
    block(f"down{i}", f"denseBlocksDown.{i}", n)
    bn((f"transdown{i}", "norm"), f"transDownBlocks.{i}.norm")
    conv((f"transdown{i}", "conv"), f"transDownBlocks.{i}.conv")
  block("bottleneck", "bottleneck.bottleneck", config["bottleneck_layers"])
  for i, n in enumerate(config["up_blocks"]):
    conv((f"transup{i}", "conv"), f"transUpBlocks.{i}.convTrans.1")
    block(f"up{i}", f"denseBlocksUp.{i}", n)
  conv(("finalconv",), "finalConv")
  return m


def variables_from_state_dict(state: dict[str, np.ndarray], source: str = "checkpoint"):
  """Convert a (prefix-stripped) original state dict into `(model, variables)`."""
  config = infer_config(state, source)
  model = model_from_config(config)
  shapes = variable_shapes(model)
  name_map = _torch_name_map(config)
  flat = {
    tuple(p.key for p in path): leaf
    for path, leaf in jax.tree_util.tree_flatten_with_path(shapes)[0]
  }
  if set(flat) != set(name_map):  # internal consistency of the mapping
    raise AssertionError("internal error: torch name map does not cover the model")
  expected = set(name_map.values())
  ignored = {k for k in state if k.endswith("num_batches_tracked")}
  missing = sorted(expected - set(state))
  unexpected = sorted(set(state) - expected - ignored)
  if missing or unexpected:
    raise CheckpointError(
      f"{source}: state dict does not match the inferred architecture "
      f"{config}: missing keys {missing[:8]}{'...' if len(missing) > 8 else ''}, "
      f"unexpected keys {unexpected[:8]}{'...' if len(unexpected) > 8 else ''}"
    )
  out: dict[str, Any] = {}
  for fpath, tkey in name_map.items():
    arr = np.asarray(state[tkey], dtype=np.float32)
    if fpath[-1] == "kernel":
      if arr.ndim != 4:
        raise CheckpointError(f"{source}: {tkey} should be a 4-D conv weight, got {arr.shape}")
      arr = arr.transpose(2, 3, 1, 0)  # OIHW -> HWIO
    want = flat[fpath].shape
    if arr.shape != tuple(want):
      raise CheckpointError(
        f"{source}: {tkey} has shape {state[tkey].shape}, "
        f"inconsistent with the inferred architecture (expects {tuple(want)} "
        f"after layout conversion)"
      )
    node = out
    for p in fpath[:-1]:
      node = node.setdefault(p, {})
    node[fpath[-1]] = arr
  return model, jax.tree_util.tree_map(np.asarray, out)


def load_torch_checkpoint(path) -> tuple[FCDenseNet, dict]:
  """Read an original PyTorch checkpoint, without torch and never running code from it.

  Either of PyTorch's file formats (zip, or the legacy one of PyTorch < 1.6) is read by
  `ddl_jax.torch_pickle`, which unpickles only tensors, containers and numbers, as
  `torch.load(weights_only=True)` does.

  Accepts a dict with a `'model'` state dict or a bare state dict, keys with or without
  the `module.` prefix; infers every architecture hyper-parameter from tensor shapes.

  Returns:
    `(model, variables)` with `variables = {'params': ..., 'batch_stats': ...}`.
  """
  path = Path(path)
  return variables_from_state_dict(_read_state_dict(path), source=str(path))
