"""Original PyTorch checkpoint import, Orbax round trip, CLI and bad checkpoints."""

import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import nchw_to_nhwc

import ddl_jax
from ddl_jax.errors import CheckpointError
from ddl_jax.torch_checkpoint import _torch_name_map

# `python -m ddl_jax.convert IN OUT` in an interpreter where torch cannot be imported
NO_TORCH_CLI = (
  "import runpy, sys; sys.modules['torch'] = None; sys.argv[0] = 'convert'; "
  "runpy.run_module('ddl_jax.convert', run_name='__main__')"
)


def test_cli_convert_then_describe_reproduces_reference(parity_dir, tmp_path):
  out = tmp_path / "model"
  r = subprocess.run(
    [sys.executable, "-c", NO_TORCH_CLI, str(parity_dir / "fcdensenet_checkpoint.pt"), str(out)],
    capture_output=True,
    text=True,
    timeout=300,
  )
  assert r.returncode == 0, r.stderr  # torch is not needed
  assert "531,438 parameters" in r.stdout
  model, variables = ddl_jax.load_model(out)
  io = np.load(parity_dir / "fcdensenet_io.npz")
  desc = ddl_jax.describe(model, variables, io["input_uint8_nhwc"], batch_size=2)
  np.testing.assert_allclose(np.asarray(desc), nchw_to_nhwc(io["output_eval"]), atol=1e-5)
  # refuses to overwrite
  r2 = subprocess.run(
    [
      sys.executable,
      "-m",
      "ddl_jax.convert",
      str(parity_dir / "fcdensenet_checkpoint.pt"),
      str(out),
    ],
    capture_output=True,
    text=True,
    timeout=300,
  )
  assert r2.returncode == 2 and "not an empty directory" in r2.stderr


def _to_torch_state(model, variables, prefix="module."):
  """Inverse mapping (flax -> torch names/layouts), to build checkpoints of any architecture."""
  state = {}
  for fpath, tkey in _torch_name_map(model.config()).items():
    node = variables
    for p in fpath:
      node = node[p]
    a = np.asarray(node)
    if fpath[-1] == "kernel":
      a = a.transpose(3, 2, 0, 1)
    state[prefix + tkey] = torch.from_numpy(np.ascontiguousarray(a))
  return state


@pytest.mark.parametrize("prefix", ["module.", ""])
def test_infers_any_architecture(tmp_path, prefix):
  cfg = dict(
    down_blocks=(2, 1, 3),
    up_blocks=(1, 2, 2),
    bottleneck_layers=2,
    growth_rate=5,
    first_conv_channels=6,
    feature_length=12,
  )
  model = ddl_jax.FCDenseNet(**cfg)
  variables = ddl_jax.init_variables(model, seed=3)
  rng = np.random.default_rng(0)
  variables = {
    "params": variables["params"],
    "batch_stats": {k: {kk: v for kk, v in d.items()} for k, d in variables["batch_stats"].items()},
  }
  import jax

  variables = jax.tree_util.tree_map(
    lambda a: a + rng.normal(0, 0.1, a.shape).astype(np.float32), variables
  )
  path = tmp_path / "ck.pt"
  torch.save({"model": _to_torch_state(model, variables, prefix), "epoch": 1}, path)
  model2, v2 = ddl_jax.load_torch_checkpoint(path)
  assert model2.config() == model.config()
  for a, b in zip(jax.tree_util.tree_leaves(variables), jax.tree_util.tree_leaves(v2)):
    np.testing.assert_array_equal(np.asarray(a), b)


def test_bad_checkpoints(tmp_path, parity_dir):
  corrupt = tmp_path / "corrupt.pt"
  corrupt.write_bytes(b"\x80\x04not really a checkpoint" * 10)
  with pytest.raises(CheckpointError, match="corrupt.pt: not a readable PyTorch checkpoint"):
    ddl_jax.load_torch_checkpoint(corrupt)
  with pytest.raises(CheckpointError, match="no such checkpoint"):
    ddl_jax.load_torch_checkpoint(tmp_path / "missing.pt")
  foreign = tmp_path / "foreign.pt"
  torch.save({"model": {"fc.weight": torch.zeros(3, 3)}}, foreign)
  with pytest.raises(CheckpointError, match="missing key 'firstconv.weight'"):
    ddl_jax.load_torch_checkpoint(foreign)
  # an object that is not plain tensors: weights_only loading refuses to unpickle it
  unsafe = tmp_path / "unsafe.pt"
  torch.save({"model": torch.nn.Linear(2, 2)}, unsafe)
  with pytest.raises(CheckpointError, match="unsafe.pt"):
    ddl_jax.load_torch_checkpoint(unsafe)
  state = torch.load(parity_dir / "fcdensenet_checkpoint.pt", weights_only=True)["model"]
  missing = dict(state)
  del missing["module.denseBlocksUp.2.layers.1.norm.running_var"]
  p = tmp_path / "missing_key.pt"
  torch.save({"model": missing}, p)
  with pytest.raises(
    CheckpointError, match=r"missing keys \['denseBlocksUp.2.layers.1.norm.running_var'\]"
  ):
    ddl_jax.load_torch_checkpoint(p)
  extra = dict(state, **{"module.extra.weight": torch.zeros(1)})
  torch.save({"model": extra}, p)
  with pytest.raises(CheckpointError, match=r"unexpected keys \['extra.weight'\]"):
    ddl_jax.load_torch_checkpoint(p)
  shapes = dict(state)
  shapes["module.transUpBlocks.1.convTrans.1.weight"] = torch.zeros(30, 31, 3, 3)
  torch.save({"model": shapes}, p)
  with pytest.raises(CheckpointError, match="transUpBlocks.1.convTrans.1.weight has shape"):
    ddl_jax.load_torch_checkpoint(p)


def test_load_model_rejects_non_model_dir(tmp_path):
  with pytest.raises(CheckpointError, match="not a ddl_jax model directory"):
    ddl_jax.load_model(tmp_path)


def test_save_load_round_trip(tmp_path, tiny_model):
  model, variables = tiny_model
  out = ddl_jax.save_model(tmp_path / "m", model, variables)
  model2, v2 = ddl_jax.load_model(out)
  assert model2.config() == model.config()
  import jax

  for a, b in zip(jax.tree_util.tree_leaves(variables), jax.tree_util.tree_leaves(v2)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_shipped_model_loads_and_describes():
  from ddl_jax import pretrained

  assert "default" in pretrained.available()
  model, variables = ddl_jax.load_pretrained()
  assert model.config()["feature_length"] == 256 and ddl_jax.count_params(variables) == 531_438
  assert pretrained.info()["validation"]  # provenance is recorded
  # padded to (2, 32, 64): the program the CLI test above compiled for the same architecture
  img = np.random.default_rng(0).integers(0, 256, (2, 30, 60, 3), dtype=np.uint8)
  desc = np.asarray(ddl_jax.describe(model, variables, img, batch_size=2))
  assert desc.shape == (2, 30, 60, 256) and np.all(np.isfinite(desc))
  np.testing.assert_allclose(np.linalg.norm(desc, axis=-1), 1.0, atol=1e-5)
  with pytest.raises(FileNotFoundError, match="no shipped model 'nope'"):
    ddl_jax.load_pretrained("nope")
