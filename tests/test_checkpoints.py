"""ddl_jax.checkpoints: `ddl_jax.load(spec)` for every spec, the model formats' round trips,
and unreadable (missing, truncated, corrupt) model files as one-line CheckpointErrors."""

import json

import jax
import numpy as np
import pytest

import ddl_jax
from ddl_jax import checkpoints
from ddl_jax.errors import CheckpointError, DDLError


def _same(a, b):
  la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
  assert len(la) == len(lb) > 0
  for x, y in zip(la, lb):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_load_pretrained_equals_the_shipped_model():
  model, variables = ddl_jax.load("pretrained")
  m2, v2 = ddl_jax.load_pretrained()
  assert model.config() == m2.config() and model.feature_length == 256
  _same(variables, v2)


def test_load_original_pt(parity_dir):
  model, variables = ddl_jax.load(str(parity_dir / "fcdensenet_checkpoint.pt"))
  m2, v2 = ddl_jax.load_torch_checkpoint(parity_dir / "fcdensenet_checkpoint.pt")
  assert model.config() == m2.config()
  _same(variables, v2)


def test_msgpack_and_model_dir_round_trips(tmp_path, tiny_model):
  model, variables = tiny_model
  f = checkpoints.save_msgpack(tmp_path / "m.msgpack", model, variables, {"note": "x"})
  assert json.loads((tmp_path / "m.json").read_text())["format_version"] == 1
  assert checkpoints.msgpack_info(f)["note"] == "x"
  m2, v2 = ddl_jax.load(str(f))
  assert m2.config() == model.config()
  _same(variables, v2)
  d = ddl_jax.save_model(tmp_path / "dir", model, variables)
  assert json.loads((d / "model_config.json").read_text())["format_version"] == 1
  m3, v3 = ddl_jax.load(d)
  assert m3.config() == model.config()
  _same(variables, v3)
  assert not [p for p in tmp_path.iterdir() if ".tmp" in p.name]  # no temporary left


def test_unknown_spec_and_missing_json(tmp_path, tiny_model):
  with pytest.raises(CheckpointError, match="'.*nope.pt': no such file or directory"):
    ddl_jax.load(str(tmp_path / "nope.pt"))
  with pytest.raises(CheckpointError, match="not a model: no model_config.json"):
    ddl_jax.load(str(tmp_path))  # an empty folder
  model, variables = tiny_model
  f = checkpoints.save_msgpack(tmp_path / "run7.msgpack", model, variables)
  (tmp_path / "run7.json").unlink()
  with pytest.raises(CheckpointError, match="run7.json not found"):
    ddl_jax.load(str(f))
  assert issubclass(CheckpointError, DDLError)


def test_truncated_msgpack_is_a_checkpoint_error(tmp_path, tiny_model):
  model, variables = tiny_model
  f = checkpoints.save_msgpack(tmp_path / "m.msgpack", model, variables)
  f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
  with pytest.raises(CheckpointError, match=r"m\.msgpack: not a readable model file"):
    ddl_jax.load(str(f))
  f.write_bytes(b"\x00\x01garbage" * 7)
  with pytest.raises(CheckpointError, match=r"m\.msgpack: not a readable model"):
    ddl_jax.load(str(f))


def test_msgpack_of_another_architecture_is_a_checkpoint_error(tmp_path, tiny_model):
  model, variables = tiny_model
  f = checkpoints.save_msgpack(tmp_path / "m.msgpack", model, variables)
  meta = json.loads((tmp_path / "m.json").read_text())
  meta["model"]["feature_length"] = 8
  (tmp_path / "m.json").write_text(json.dumps(meta))
  with pytest.raises(CheckpointError, match="do not fit its model config"):
    ddl_jax.load(str(f))


def test_corrupt_model_directory_is_a_checkpoint_error(tmp_path, tiny_model):
  model, variables = tiny_model
  d = ddl_jax.save_model(tmp_path / "dir", model, variables)
  files = sorted(p for p in (d / "variables").rglob("*") if p.is_file() and p.stat().st_size > 0)
  assert files
  for p in files:  # every file of the Orbax checkpoint cut to a few bytes
    p.write_bytes(p.read_bytes()[:3])
  with pytest.raises(CheckpointError, match=r"dir/variables: not a readable model"):
    ddl_jax.load(str(d))


def test_truncated_pt_is_a_checkpoint_error(tmp_path, parity_dir):
  raw = (parity_dir / "fcdensenet_checkpoint.pt").read_bytes()
  f = tmp_path / "cut.pt"
  f.write_bytes(raw[: len(raw) // 3])
  with pytest.raises(CheckpointError, match=r"cut\.pt: not a readable PyTorch checkpoint"):
    ddl_jax.load(str(f))
