"""Self-supervised adaptation (`ddl_jax.adapt`, configs/adapt.py): two rounds on frames-only
synthetic videos with the tiny network, a kill and a resume, and the command's errors."""

import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import ddl_jax
from ddl_jax import adapt as adapt_mod
from ddl_jax.data import synthetic
from ddl_jax.errors import SequenceError

ROOT = Path(__file__).resolve().parents[1]


def adapt_config(arg="quick"):
  spec = importlib.util.spec_from_file_location("adapt_config", ROOT / "configs" / "adapt.py")
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  return mod.get_config(arg)


@pytest.fixture(scope="module")
def videos(tmp_path_factory):
  """Two frames-only videos (images/ and mask.png; the generator's ground truth removed)."""
  root = tmp_path_factory.mktemp("videos")
  dirs = []
  for seed in (6002, 6003):
    d = synthetic.generate_sequence(
      root / f"v{seed}",
      seed=seed,
      frames=8,
      height=64,
      width=80,
      texture_scarcity=0.0,
      num_points=20,
      speed=0.03,
      overwrite=True,
    )
    for p in d.iterdir():
      if p.name not in ("images", "mask.png"):
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    dirs.append(d)
  return dirs


def _config(videos, rounds):
  c = adapt_config()
  c.adapt.sequences = ",".join(str(d) for d in videos)
  c.adapt.rounds = rounds
  return c


def _weights(spec):
  """All parameters of the model `ddl_jax.load(spec)` gives, flattened."""
  import jax

  _, variables = ddl_jax.load(spec)
  return np.concatenate([np.ravel(a) for a in jax.tree_util.tree_leaves(variables["params"])])


def _counting(monkeypatch, module, name, calls):
  real = getattr(module, name)

  def wrapper(*a, **kw):
    calls.append(name)
    return real(*a, **kw)

  monkeypatch.setattr(module, name, wrapper)


def _command(workdir, sequences, rounds=2):
  cmd = [sys.executable, "train.py", "--config=configs/adapt.py:quick", f"--workdir={workdir}"]
  cmd += [f"--config.adapt.sequences={sequences}", f"--config.adapt.rounds={rounds}"]
  return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=dict(os.environ))


def test_two_rounds_killed_and_resumed(videos, tmp_path, monkeypatch):
  import ddl_jax.sfm
  import ddl_jax.train

  work = tmp_path / "W"
  real_finetune = adapt_mod.finetune

  def killed_in_round_1(config, round_dir, *a, **kw):
    if round_dir.name == "round_1":
      raise KeyboardInterrupt("killed")
    return real_finetune(config, round_dir, *a, **kw)

  monkeypatch.setattr(adapt_mod, "finetune", killed_in_round_1)
  with pytest.raises(KeyboardInterrupt):
    adapt_mod.adapt(_config(videos, 2), work)
  assert (work / "round_0" / "round.json").is_file()
  assert len((work / "rounds.jsonl").read_text().splitlines()) == 1
  assert json.loads((work / "adapt.json").read_text())["model"] == "round_0/model"
  for v in videos:  # round 1's reconstructions were finished before the kill
    assert (work / "round_1" / "sfm" / v.name / "stats.json").is_file()
    assert sorted(p.name for p in (work / "frames" / v.name).iterdir()) == ["images", "mask.png"]
  assert not (work / "round_1" / "model" / "result.json").exists()
  w0 = _weights(work)
  np.testing.assert_array_equal(w0, _weights(work / "round_0" / "model"))

  monkeypatch.setattr(adapt_mod, "finetune", real_finetune)
  calls = []
  _counting(monkeypatch, ddl_jax.sfm, "run_sfm", calls)
  _counting(monkeypatch, ddl_jax.train, "train_and_evaluate", calls)
  out = adapt_mod.adapt(_config(videos, 2), work)
  assert calls == ["train_and_evaluate"]  # only round 1's fine-tuning was left
  records = [json.loads(line) for line in (work / "rounds.jsonl").read_text().splitlines()]
  assert [r["round"] for r in records] == [0, 1] == [r["round"] for r in out["rounds"]]
  for r in records:
    assert r["format_version"] == adapt_mod.FORMAT_VERSION
    assert 0 < r["registered"] <= r["total"] == 16
    assert 0 < r["kept_points"] <= r["points"]
    assert r["track_length"] >= 2 and 0 < r["mean_reprojection_error"] < 4
    assert 0 < r["cycle_consistent"] <= 1
    assert 0 <= r["val_pck"]["pck@5"] <= 1 and 0 <= r["val_pck_start"]["pck@5"] <= 1
    assert r["steps"] == 8
  assert records[1]["start_model"] == str(work / "round_0" / "model")
  # the reliable points: tracks of >= 3 images, as a COLMAP sequence the training path reads
  from ddl_jax.data.colmap import load_sequence

  train_seq = work / "round_1" / "data" / "train" / videos[0].name
  assert load_sequence(train_seq).num_observations() > 0
  import pycolmap

  written = pycolmap.Reconstruction(str(train_seq / "sparse" / "0"))
  assert written.num_points3D() > 0  # each written point seen by >= 2 of the split's images
  assert min(len({e.image_id for e in p.track.elements}) for p in written.points3D.values()) >= 2
  w1 = _weights(work)
  np.testing.assert_array_equal(w1, _weights(work / "round_1" / "model"))
  assert not np.array_equal(w1, w0)

  # the command itself on the finished workdir: every stage skipped
  res = _command(work, ",".join(str(v) for v in videos))
  assert res.returncode == 0, res.stderr[-2000:]
  assert res.stdout.count("finished earlier") == 2
  assert f"done: 2 rounds, model {work / 'round_1' / 'model'}" in res.stdout


def test_bad_input_is_one_line_error(videos, tmp_path, monkeypatch):
  res = _command(tmp_path / "W", f"{videos[0]},{tmp_path / 'nope'}")
  assert res.returncode == 2
  assert res.stderr.strip().splitlines()[-1] == (
    f"error: config.adapt.sequences: {tmp_path / 'nope'}: no such directory"
  )
  (tmp_path / "empty" / "images").mkdir(parents=True)
  with pytest.raises(SequenceError, match="contains no images"):
    adapt_mod.adapt(_config([videos[0], tmp_path / "empty"], 1), tmp_path / "W")

  import ddl_jax.sfm

  def no_model(seq, out, *a, **kw):  # mapping that registers nothing
    Path(out).mkdir(parents=True, exist_ok=True)
    (Path(out) / "stats.json").write_text(json.dumps({"registered": 0, "total": 8}))

  monkeypatch.setattr(ddl_jax.sfm, "run_sfm", no_model)
  with pytest.raises(SequenceError, match="no sequence gave a usable reconstruction"):
    adapt_mod.adapt(_config(videos, 1), tmp_path / "W2")
