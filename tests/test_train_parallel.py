"""Training on several devices (simulated CPU devices) and several processes (jax.distributed)."""

import json
import os
import signal
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest
from train_helpers import ROOT, default_config, quick_config

from ddl_jax import checkpoints, parallel
from ddl_jax import train as T
from ddl_jax.errors import ConfigError

MULTI = textwrap.dedent("""
    import os, sys, pickle
    os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
    import jax, numpy as np
    sys.path.insert(0, sys.argv[1])
    import default
    from ddl_jax import parallel, train as T
    assert jax.device_count() == 4, jax.devices()
    batches = pickle.load(open(sys.argv[2], "rb"))
    c = default.get_config("quick")
    c.data.batch_size = 4
    c.optim.lr_min, c.optim.lr_max = 1e-4, 1e-3  # the paper's range (quick uses 10x that)
    out = {}
    for n in (1, 4):
      mesh = parallel.make_mesh(jax.devices()[:n])
      step, _ = T.make_steps(c, mesh)
      state = parallel.replicate(T.create_train_state(c), mesh)
      for b in batches:
        state, m = step(state, parallel.shard_batch(b, mesh))
      out[n] = jax.device_get((state.params, state.batch_stats, float(m["loss"])))
    pickle.dump(out, open(sys.argv[3], "wb"))
""")


def test_four_devices_equal_one_device(synth_root, tmp_path):
  import pickle

  from ddl_jax.inputs import make_inputs

  c = quick_config(synth_root)
  c.data.batch_size = 4
  inp = make_inputs(c, synth_root)
  batches = [next(inp.train_iter) for _ in range(3)]
  pickle.dump(batches, open(tmp_path / "b.pkl", "wb"))
  script = tmp_path / "multi.py"
  script.write_text(MULTI)
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  r = subprocess.run(
    [
      sys.executable,
      str(script),
      str(ROOT / "configs"),
      str(tmp_path / "b.pkl"),
      str(tmp_path / "out.pkl"),
    ],
    capture_output=True,
    text=True,
    env=env,
    timeout=600,
  )
  assert r.returncode == 0, r.stderr[-3000:]
  out = pickle.load(open(tmp_path / "out.pkl", "rb"))
  (p1, s1, l1), (p4, s4, l4) = out[1], out[4]
  assert abs(l1 - l4) < 1e-5 * max(1, abs(l1))
  for a, b in zip(jax.tree_util.tree_leaves((p1, s1)), jax.tree_util.tree_leaves((p4, s4))):
    np.testing.assert_allclose(a, b, atol=1e-5, rtol=1e-5)
  # the update is not trivially zero: parameters moved from their initial values
  init = T.create_train_state(c)
  assert not np.allclose(np.asarray(init.params["finalconv"]["kernel"]), p4["finalconv"]["kernel"])


def _free_port() -> int:
  import socket

  with socket.socket() as s:
    s.bind(("localhost", 0))
    return s.getsockname()[1]


def _run_two_hosts(cmd: list[str]) -> list[str]:
  """Run `cmd` as processes 0 and 1 of a two-process jax.distributed job; their logs."""
  cmd = cmd + [f"--config.coordinator_address=localhost:{_free_port()}", "--config.num_processes=2"]
  env = dict(
    os.environ,
    JAX_PLATFORMS="cpu",
    XLA_FLAGS=os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=1",
  )
  procs = [
    subprocess.Popen(
      cmd + [f"--config.process_id={i}"],
      stdout=subprocess.PIPE,
      stderr=subprocess.STDOUT,
      text=True,
      env=env,
      start_new_session=True,
    )
    for i in range(2)
  ]
  try:
    logs = [p.communicate(timeout=300)[0] for p in procs]
  except subprocess.TimeoutExpired:
    pytest.fail(
      "the two processes did not finish within 300 s (a hang in a collective or at a "
      "checkpoint barrier)"
    )
  finally:
    for p in procs:
      if p.poll() is None:
        os.killpg(p.pid, signal.SIGKILL)
  for i, (p, log) in enumerate(zip(procs, logs)):
    assert p.returncode == 0, f"process {i}:\n{log[-3000:]}"
  return logs


def test_two_processes_equal_one_process(quick_run, tmp_path):
  """train.py on two "hosts" (two CPU processes, jax.distributed + gloo collectives, one device
  each) resumes the one-process run's step-4 checkpoint and ends at that run's step 8: each host
  restores the state and the data position, feeds its half of every global batch, the
  gradients are reduced over both, both hosts take part in the saves (the latest and the best
  checkpoint at the same step), process 0 alone writes the logs. The synthetic data is rendered
  afresh, through the several-hosts path (process 0 renders, then a barrier)."""
  import shutil

  ref_wd, ref = quick_run
  wd = tmp_path / "two_hosts"
  shutil.copytree(ref_wd, wd)
  for d in ("checkpoints", "checkpoints_best"):  # as if stopped after step 4
    for step in (wd / d).iterdir():
      if step.name.isdigit() and int(step.name) > 4:
        shutil.rmtree(step)
  cmd = [
    sys.executable,
    str(ROOT / "train.py"),
    f"--config={ROOT / 'configs' / 'default.py'}:quick",
    f"--workdir={wd}",
    f"--config.data.synthetic.out_dir={tmp_path / 'data'}",
    "--config.progress=False",
    "--config.distributed=true",
    "--config.image_every=0",
  ]  # (the heatmap figure is process 0's alone: one compile less)
  logs = _run_two_hosts(cmd)
  assert all("done: step 8," in log for log in logs)
  assert "validation" in logs[0] and "validation" not in logs[1]
  assert (tmp_path / "data" / "synth_01000" / "meta.json").is_file()
  _, v = checkpoints.load_checkpoint_variables(wd)
  for a, b in zip(
    jax.tree_util.tree_leaves((ref["state"].params, ref["state"].batch_stats)),
    jax.tree_util.tree_leaves((v["params"], v["batch_stats"])),
  ):
    np.testing.assert_allclose(np.asarray(b), np.asarray(a), atol=1e-5, rtol=1e-5)

  # one metrics stream (no host writes twice), the same numbers as the one-process run's
  def read(d):
    return [json.loads(l) for l in (d / "metrics.jsonl").read_text().splitlines()]

  two, one = read(wd), read(ref_wd)
  assert [sorted(l) for l in two] == [sorted(l) for l in one]
  for a, b in zip(two, one):
    for k in a:
      if k != "train/steps_per_s":
        assert a[k] == pytest.approx(b[k], rel=1e-4, abs=1e-6), k
  assert sorted(int(p.name) for p in (wd / "checkpoints").iterdir() if p.name.isdigit()) == [4, 8]
  assert [p.name for p in (wd / "checkpoints_best").iterdir() if p.name.isdigit()] == ["8"]


def test_distributed_without_a_cluster_is_a_clear_error(tmp_path, monkeypatch):
  for k in parallel._CLUSTER_ENV:
    monkeypatch.delenv(k, raising=False)
  r = subprocess.run(
    [
      sys.executable,
      str(ROOT / "train.py"),
      f"--config={ROOT / 'configs' / 'default.py'}:quick",
      f"--workdir={tmp_path / 'w'}",
      "--config.distributed=true",
    ],
    capture_output=True,
    text=True,
    env=dict(os.environ, JAX_PLATFORMS="cpu"),
    timeout=300,
  )
  assert r.returncode == 2, r.stderr[-2000:]
  assert "config.coordinator_address=HOST:PORT, config.num_processes" in r.stderr, r.stderr[-2000:]
  assert not (tmp_path / "w").exists()  # nothing written
  c = default_config.get_config("quick")
  c.distributed = "maybe"
  with pytest.raises(ConfigError, match="config.distributed: 'maybe'; use auto, true or false"):
    parallel.maybe_initialize_distributed(c)
  c.distributed = "auto"  # no cluster in the environment, no coordinator given: one process
  assert parallel.maybe_initialize_distributed(c) is False
