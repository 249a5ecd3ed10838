"""Training: end to end on synthetic data, overfitting, resume, NaN skip, bad input, configs
(several devices and processes: test_train_parallel.py)."""

import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time

import jax
import numpy as np
import pytest
from train_helpers import ROOT, default_config, quick_config

from ddl_jax import checkpoints, parallel
from ddl_jax import train as T
from ddl_jax.errors import ConfigError


def test_quick_config_end_to_end(quick_run):
  wd, out = quick_run
  assert out["step"] == 8 and out["nan_skips"] == 0
  assert set(out["val"]) == {"pck@5", "pck@10", "pck@20"}
  assert sorted(int(p.name) for p in (wd / "checkpoints").iterdir() if p.name.isdigit()) == [4, 8]
  assert any(p.name.isdigit() for p in (wd / "checkpoints_best").iterdir())
  lines = [json.loads(l) for l in (wd / "metrics.jsonl").read_text().splitlines()]
  assert [l["step"] for l in lines if "train/loss" in l] == [2, 4, 6, 8]
  assert any("val/pck@5" in l for l in lines)
  assert list((wd / "tensorboard").glob("events.out.tfevents.*"))
  model, variables = checkpoints.load_checkpoint_variables(wd)
  assert model.feature_length == 16
  np.testing.assert_array_equal(
    np.asarray(variables["params"]["finalconv"]["bias"]),
    np.asarray(out["state"].params["finalconv"]["bias"]),
  )


def _fixed_batches(synth_root, n=2):
  from ddl_jax.inputs import make_inputs

  inp = make_inputs(quick_config(synth_root), synth_root)
  return [next(inp.train_iter) for _ in range(n)]


def test_overfits_a_fixed_small_set_of_pairs(synth_root):
  c = quick_config(synth_root)  # same model/loss/optim config: the compilation cache has it
  batches = _fixed_batches(synth_root)
  mesh = parallel.make_mesh()
  step, _ = T.make_steps(c, mesh)
  state = parallel.replicate(T.create_train_state(c), mesh)
  losses = []
  for k in range(24):
    state, m = step(state, parallel.shard_batch(batches[k % 2], mesh))
    losses.append(float(m["loss"]))
  first, last = np.mean(losses[:2]), np.mean(losses[-2:])
  assert last < 0.7 * first, losses


def test_nan_step_is_skipped_and_counted(synth_root):
  """A step whose loss is not finite changes nothing but the step and NaN counters.

  The NaN comes from one poisoned parameter (the batch's dtypes stay those of the training
  pipeline, so the test reuses the quick run's compiled step)."""
  c = quick_config(synth_root)
  batch = _fixed_batches(synth_root, 1)[0]
  mesh = parallel.make_mesh()
  step, _ = T.make_steps(c, mesh)
  clean = T.create_train_state(c)
  good_params = jax.device_get(clean.params)
  poisoned = jax.tree_util.tree_map(np.array, good_params)
  poisoned["finalconv"]["bias"][0] = np.nan
  state = parallel.replicate(clean.replace(params=poisoned), mesh)
  before = jax.device_get((state.params, state.batch_stats, state.opt_state))
  state, m = step(state, parallel.shard_batch(batch, mesh))
  assert int(m["skipped"]) == 1 and int(state.nan_skips) == 1 and not np.isfinite(float(m["loss"]))
  assert int(state.step) == 1
  after = jax.device_get((state.params, state.batch_stats, state.opt_state))
  for a, b in zip(jax.tree_util.tree_leaves(before), jax.tree_util.tree_leaves(after)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # NaN == NaN here
  # the same state with finite parameters again: the next step updates, the counter stays
  state = state.replace(params=parallel.replicate(good_params, mesh))
  state, m = step(state, parallel.shard_batch(batch, mesh))
  assert int(m["skipped"]) == 0 and int(state.nan_skips) == 1 and int(state.step) == 2
  assert np.isfinite(float(m["loss"]))
  assert any(
    not np.array_equal(a, np.asarray(b))
    for a, b in zip(jax.tree_util.tree_leaves(good_params), jax.tree_util.tree_leaves(state.params))
  )


@pytest.mark.parametrize(
  "damage,match",
  [
    ("corrupt_frame", "cannot read image file"),
    ("no_points", "the reconstruction has no 3D point"),
  ],
)
def test_bad_training_sequence_is_a_clear_error(quick_run, synth_root, tmp_path, damage, match):
  """train.py on a COLMAP sequence with a broken frame or an empty reconstruction: exit 2,
  the message names the file, no traceback, no workdir."""
  import shutil

  import pycolmap

  seq = tmp_path / "seq"
  shutil.copytree(synth_root / "synth_01000", seq)
  frame = sorted((seq / "images").iterdir())[2]
  if damage == "corrupt_frame":
    frame.write_bytes(frame.read_bytes()[:100])
  else:
    rec = pycolmap.Reconstruction(str(seq / "sparse" / "0"))
    for pid in list(rec.points3D):
      rec.delete_point3D(pid)
    rec.write(str(seq / "sparse" / "0"))
  wd = tmp_path / "w"
  r = subprocess.run(
    [
      sys.executable,
      str(ROOT / "train.py"),
      f"--config={ROOT / 'configs' / 'default.py'}:quick",
      f"--workdir={wd}",
      "--config.data.source=sequences",
      f"--config.data.train_dirs={seq}",
      "--config.progress=False",
    ],
    capture_output=True,
    text=True,
    env=dict(os.environ, JAX_PLATFORMS="cpu"),
    timeout=300,
  )
  assert r.returncode == 2, r.stderr[-3000:]
  assert match in r.stderr and "Traceback" not in r.stderr, r.stderr[-3000:]
  assert (str(frame) if damage == "corrupt_frame" else str(seq / "sparse" / "0")) in r.stderr
  assert not wd.exists()


def test_killed_run_resumes_to_identical_parameters(synth_root, quick_run, tmp_path):
  ref_wd, ref = quick_run
  wd = tmp_path / "killed"
  cmd = [
    sys.executable,
    str(ROOT / "train.py"),
    f"--config={ROOT / 'configs' / 'default.py'}:quick",
    f"--workdir={wd}",
    f"--config.data.synthetic.out_dir={synth_root}",
    "--config.progress=False",
  ]
  proc = subprocess.Popen(
    cmd + ["--config.num_steps=400", "--config.eval_every=1000"],
    stdout=subprocess.PIPE,
    stderr=subprocess.STDOUT,
    start_new_session=True,
  )
  deadline = time.time() + 400
  ck = wd / "checkpoints"
  while time.time() < deadline and proc.poll() is None:
    if ck.is_dir() and any(p.name.isdigit() and int(p.name) >= 4 for p in ck.iterdir()):
      break
    time.sleep(0.05)
  assert proc.poll() is None, proc.stdout.read().decode()[-3000:]
  os.killpg(proc.pid, signal.SIGKILL)  # no clean shutdown
  proc.wait()
  # resume with the reference run's schedule (num_steps 8, eval every 4)
  r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
  assert r.returncode == 0, r.stderr[-3000:]
  resumed = [line for line in r.stdout.splitlines() if "resuming" in line]
  pattern = rf"resuming {re.escape(str(wd))} from step (\d+) \({re.escape(str(ck))}/\1\)"
  assert len(resumed) == 1 and re.fullmatch(pattern, resumed[0]), r.stdout[-3000:]
  model, v = checkpoints.load_checkpoint_variables(wd)
  # resumed from a checkpoint at step >= 4: must end at the reference run's final state
  latest = max(int(p.name) for p in ck.iterdir() if p.name.isdigit())
  if latest == 8:
    for a, b in zip(
      jax.tree_util.tree_leaves(jax.device_get(ref["state"].params)),
      jax.tree_util.tree_leaves(v["params"]),
    ):
      np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)
  else:  # killed after step 8 already: nothing left to resume; compare at that step
    pytest.fail(f"the run was killed too late (latest checkpoint {latest}); increase num_steps")
  # the finished run run again: says so, trains nothing, reports the same final metrics
  again = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
  assert again.returncode == 0, again.stderr[-3000:]
  assert f"{wd}: already complete (step 8, num_steps 8); last metrics: loss=" in again.stdout

  def done(out):
    return [line for line in out.splitlines() if line.startswith("done: ")]

  assert done(again.stdout) == done(r.stdout) and len(done(r.stdout)) == 1, again.stdout
  assert "final loss nan" not in done(again.stdout)[0] and "resuming" not in again.stdout
  assert max(int(p.name) for p in ck.iterdir() if p.name.isdigit()) == 8


@pytest.mark.parametrize(
  "key,value,match",
  [
    ("loss.name", "nope", "config.loss.name: unknown loss 'nope'"),
    (
      "data.image_height",
      70,
      "config.data.image_height: 70 is not divisible by the network stride 4",
    ),
    ("data.source", "sequences", "config.data.train_dirs: no training sequence folder"),
    ("data.tfds_data_dir", "/nonexistent/x", None),
    ("data.rim_band", -1.0, "config.data.rim_band: must be >= 0 (px), got -1.0"),
    ("data.rim_weight", 0.0, "config.data.rim_weight: must be > 0, got 0.0"),
    ("data.zoom_max", 0.5, "config.data.zoom_max: must be >= 1, got 0.5"),
  ],
)
def test_bad_config_fails_before_compile(synth_root, tmp_path, monkeypatch, key, value, match):
  c = quick_config(synth_root, **{key: value})
  if key == "data.tfds_data_dir":
    c.data.source = "tfds"
    match = "config.data.tfds_data_dir: '/nonexistent/x': no such directory"
  monkeypatch.setattr(T, "make_steps", lambda *a: pytest.fail("compiled despite bad config"))
  monkeypatch.setattr(
    T, "create_train_state", lambda *a: pytest.fail("built state despite bad config")
  )
  with pytest.raises(ConfigError, match=match.replace("(", r"\(").replace(")", r"\)")):
    T.train_and_evaluate(c, tmp_path)
  assert not list(tmp_path.iterdir())  # nothing written


def test_init_from_copies_a_trained_model_and_rejects_a_mismatched_one(
  synth_root, quick_run, tmp_path, monkeypatch
):
  ref_wd, _ = quick_run
  _, ref = checkpoints.load_checkpoint_variables(ref_wd)
  state = T.create_train_state(quick_config(synth_root, seed=7))
  new = T.init_from_model(state, str(ref_wd))
  for group in ("params", "batch_stats"):
    a = jax.tree_util.tree_leaves(getattr(new, group))
    b = jax.tree_util.tree_leaves(ref[group])
    assert len(a) == len(b) > 0
    for x, y in zip(a, b):
      np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  assert any(
    not np.array_equal(np.asarray(x), np.asarray(y))
    for x, y in zip(jax.tree_util.tree_leaves(state.params), jax.tree_util.tree_leaves(new.params))
  )
  assert int(new.step) == 0
  # a model with another descriptor length: clear error, before anything is compiled
  c = quick_config(synth_root, init_from=str(ref_wd))
  c.model.feature_length = 8
  monkeypatch.setattr(T, "make_steps", lambda *a: pytest.fail("compiled despite bad init_from"))
  with pytest.raises(
    ConfigError, match=r"config.init_from: the params of .* do not fit config.model"
  ):
    T.train_and_evaluate(c, tmp_path / "wd")


def test_synthetic_extra_training_sequences(tmp_path, monkeypatch):
  """extra_train grows the training set from extra_seed0 and leaves validation as it was."""
  from ddl_jax import inputs
  from ddl_jax.data import synthetic

  made = []

  def fake_generate(d, seed, texture_scarcity, **kw):
    d.mkdir(parents=True)
    (d / "meta.json").write_text(json.dumps({"seed": seed}))
    made.append((seed, texture_scarcity))

  monkeypatch.setattr(synthetic, "generate_sequence", fake_generate)
  c = quick_config(tmp_path, **{"data.synthetic.num_train": 2, "data.synthetic.num_val": 1})
  train0, val0 = inputs.synthetic_dirs(c, tmp_path)
  c.data.synthetic.extra_train, c.data.synthetic.extra_seed0 = 3, 2000
  train1, val1 = inputs.synthetic_dirs(c, tmp_path)
  assert val1 == val0 and train1[:2] == train0
  assert [d.name for d in train1[2:]] == ["synth_02000", "synth_02001", "synth_02002"]
  seed0 = c.data.synthetic.seed0
  assert [s for s, _ in made] == [seed0, seed0 + 1, seed0 + 2, 2000, 2001, 2002]
  scarcity = dict(made)
  assert scarcity[2000] == c.data.synthetic.texture_scarcity_min
  assert scarcity[2002] == c.data.synthetic.texture_scarcity_max
  c.data.synthetic.extra_seed0 = seed0 + 1  # overlaps the configured sequences
  with pytest.raises(ConfigError, match="extra_seed0"):
    inputs.synthetic_dirs(c, tmp_path)


def test_summary_writer_loads_without_torch_and_torch_still_imports(tmp_path):
  """tensorboardX is loaded with torch's import blocked (it only wants torch for type hints);
  afterwards torch imports normally, and the writer writes an event file."""
  code = textwrap.dedent(f"""
      import sys
      from ddl_jax.summaries import summary_writer_class
      W = summary_writer_class()
      assert "torch" not in sys.modules, "tensorboardX pulled in torch"
      w = W({str(tmp_path)!r})
      w.add_scalar("train/loss", 1.5, 1)
      w.close()
      import torch
      assert torch.zeros(2).sum().item() == 0.0
  """)
  r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
  assert r.returncode == 0, r.stderr[-3000:]
  assert list(tmp_path.glob("events.out.tfevents.*"))


def test_synthetic_sequences_rendered_in_parallel_equal_serial(tmp_path):
  """data.synthetic.workers=2 renders in separate processes and writes the same files."""
  from ddl_jax import inputs

  over = {
    "data.synthetic.num_train": 2,
    "data.synthetic.num_val": 1,
    "data.synthetic.frames": 3,
    "data.synthetic.height": 32,
    "data.synthetic.width": 40,
    "data.synthetic.num_points": 60,
  }
  trees = []
  for workers in (1, 2):
    root = tmp_path / f"w{workers}"
    c = quick_config(root, **over, **{"data.synthetic.workers": workers})
    train, val = inputs.synthetic_dirs(c, tmp_path)
    assert [d.name for d in train + val] == ["synth_01000", "synth_01001", "synth_01002"]
    files = sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())
    assert len(files) > 3 * 3 and not [p for p in root.iterdir() if ".tmp" in p.name]
    trees.append({f: (root / f).read_bytes() for f in files})
  assert trees[0].keys() == trees[1].keys()
  different = [str(f) for f in trees[0] if trees[0][f] != trees[1][f]]
  assert not different, different


def _train_cli(args, devices: int = 1, variant: str = "quick"):
  """`python train.py --config=configs/default.py:VARIANT ARGS` on `devices` CPU devices."""
  env = dict(
    os.environ,
    JAX_PLATFORMS="cpu",
    XLA_FLAGS=os.environ.get("XLA_FLAGS", "")
    + f" --xla_force_host_platform_device_count={devices}",
  )
  config = f"--config={ROOT / 'configs' / 'default.py'}:{variant}"
  cmd = [sys.executable, str(ROOT / "train.py"), config, *args]
  return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)


def test_bad_config_variant_is_one_line(tmp_path):
  r = _train_cli([f"--workdir={tmp_path / 'w'}"], variant="loss=foo")
  assert r.returncode == 2, r.stderr[-3000:]
  lines = r.stderr.strip().splitlines()
  assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr[-3000:]
  assert "config variant 'loss=foo': unknown loss" in lines[0] and "Traceback" not in r.stderr
  r = subprocess.run(
    [
      sys.executable,
      str(ROOT / "train.py"),
      f"--config={tmp_path / 'nope.py'}",
      f"--workdir={tmp_path / 'w'}",
    ],
    capture_output=True,
    text=True,
    timeout=300,
  )
  assert r.returncode == 2 and r.stderr.strip().count("\n") == 0, r.stderr[-3000:]
  assert "nope.py" in r.stderr and "Traceback" not in r.stderr
  assert not (tmp_path / "w").exists()


def test_batch_size_and_device_count(synth_root, tmp_path):
  """On 2 devices: a training batch of 3 is a one-line error saying which sizes work; a
  validation batch of 3 is padded to 4 (nothing to divide exactly there) and the run ends."""
  common = [
    f"--config.data.synthetic.out_dir={synth_root}",
    "--config.progress=False",
    "--config.image_every=0",
  ]
  r = _train_cli([f"--workdir={tmp_path / 'bad'}", "--config.data.batch_size=3", *common], 2)
  assert r.returncode == 2, r.stderr[-3000:]
  assert r.stderr.strip() == (
    "error: config.data.batch_size: 3 is not a positive multiple of the 2 devices; "
    "use a multiple of 2, e.g. 2 or 4"
  ), r.stderr[-3000:]
  assert not (tmp_path / "bad").exists()
  wd = tmp_path / "ok"
  args = ["--config.data.val_batch_size=3", "--config.num_steps=4", "--config.eval_every=4"]
  r = _train_cli([f"--workdir={wd}", *args, *common], 2)
  assert r.returncode == 0, r.stderr[-3000:]
  assert "done: step 4," in r.stdout and "val pck@5=" in r.stdout, r.stdout[-3000:]
  val = [json.loads(line) for line in (wd / "metrics.jsonl").read_text().splitlines()]
  val = [line for line in val if "val/pck@5" in line]
  assert len(val) == 1 and 0 <= val[0]["val/pck@5"] <= 1


def test_pipeline_options_come_from_config_data():
  """inputs.make_inputs builds the input pipeline's options from config.data itself."""
  from ddl_jax.data.augment import AugmentConfig
  from ddl_jax.data.pipeline import PipelineConfig

  c = default_config.get_config("quick")
  c.data.rim_band, c.data.rim_weight, c.data.zoom_prob, c.data.augment = 3.0, 2.0, 0.25, True
  pc = PipelineConfig.from_config(c.data, batch_size=1)
  assert pc.batch_size == 1 and pc.sampling_size == c.data.sampling_size == 10
  assert pc.adjacent_range == tuple(c.data.adjacent_range) and isinstance(pc.adjacent_range, tuple)
  assert (pc.rim_band, pc.rim_weight, pc.zoom_prob) == (3.0, 2.0, 0.25)
  assert pc.augment == AugmentConfig() and pc.num_workers == 0
  assert pc.min_common == PipelineConfig().min_common  # not in config.data: the default
  c.data.augment = False
  off = PipelineConfig.from_config(c.data)
  assert off.augment is None and off.batch_size == c.data.batch_size == 2


def test_load_workdir_specs_and_a_corrupt_training_checkpoint(quick_run, tmp_path):
  """ddl_jax.load of a workdir: its best checkpoint, else its latest; WORKDIR@STEP; a training
  checkpoint that cannot be read is a CheckpointError naming its folder."""
  import shutil

  import ddl_jax
  from ddl_jax.errors import CheckpointError

  ref_wd, out = quick_run

  def same(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb) > 0
    for x, y in zip(la, lb):
      np.testing.assert_array_equal(np.asarray(x), np.asarray(y))

  best = checkpoints.saved_steps(ref_wd / "checkpoints_best")
  assert len(best) == 1
  _, v = ddl_jax.load(str(ref_wd))
  same(v, checkpoints.load_checkpoint_variables(ref_wd / "checkpoints_best")[1])
  _, v4 = ddl_jax.load(f"{ref_wd}@4")
  same(v4, checkpoints.load_checkpoint_variables(ref_wd, step=4)[1])
  assert not np.array_equal(
    np.asarray(v4["params"]["finalconv"]["bias"]), out["state"].params["finalconv"]["bias"]
  )
  with pytest.raises(CheckpointError, match=r"no checkpoint of step 5 \(steps: \[4, 8\]\)"):
    ddl_jax.load(f"{ref_wd}@5")
  wd = tmp_path / "w"
  shutil.copytree(ref_wd, wd)
  shutil.rmtree(wd / "checkpoints_best")  # no best checkpoint: the latest (step 8)
  _, v8 = ddl_jax.load(str(wd))
  same(v8, {"params": out["state"].params, "batch_stats": out["state"].batch_stats})
  for p in (wd / "checkpoints" / "8" / "state").rglob("*"):
    if p.is_file():
      p.write_bytes(p.read_bytes()[:3])
  where = re.escape(str(wd / "checkpoints" / "8"))
  with pytest.raises(CheckpointError, match=rf"{where}: not a readable training checkpoint"):
    ddl_jax.load(str(wd))
