"""Each benchmark script runs end to end with --tiny and writes the JSON it promises."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = {
  "matching": ("results", "torch"),
  "describe": ("results",),
  "train_step": ("results",),
  "matching_options": ("results",),
  "pair_batching": ("results",),
  "device": ("results",),
}


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_benchmark_tiny_run_writes_json(name, tmp_path):
  out = tmp_path / f"{name}.json"
  scratch = tmp_path / "tmpdir"  # the script's TMPDIR: whatever it puts there it must remove
  scratch.mkdir()
  env = {**os.environ, "TMPDIR": str(scratch)}
  p = subprocess.run(
    [sys.executable, str(ROOT / "benchmarks" / f"{name}.py"), "--tiny", "--out", str(out)],
    capture_output=True,
    text=True,
    timeout=300,
    cwd=ROOT,
    env=env,
  )
  assert p.returncode == 0, p.stderr[-3000:]
  # (torch.compile's own cache, torchinductor_<user>, is shared by design and not the script's)
  # (nor are glog's log files, `.HOST.USER.log.LEVEL.*`, which COLMAP's mapper writes there)
  left = [
    q.name
    for q in scratch.iterdir()
    if not q.name.startswith("torchinductor_") and ".log." not in q.name
  ]
  assert not left, f"{name} left temporary files: {left}"
  data = json.loads(out.read_text())
  assert data["benchmark"] == name and data["tiny"] is True
  assert "cpu_model" in data["machine"] and "|" in data["table_md"]
  for key in SCRIPTS[name]:
    assert data[key], key
  if name == "matching":
    for r in data["results"]:
      assert r["time_s"] > 0 and r["floor_s"] > 0 and r["extra_peak_mb"] >= 0
    assert data["torch"][0]["same_as_ddl_jax"] is True
  if name == "train_step":
    r = data["results"][0]
    assert r["jax_auto"]["finite"] and r["torch"][0]["finite"]
    assert r["jax_auto"]["conv_impl"] in ("custom", "xla")
  if name == "describe":
    assert data["results"][0]["jax"]["images_per_s"] > 0 and data["results"][0]["torch"]
  if name == "matching_options":
    methods = {r["method"] for r in data["results"]}
    assert {"dense float32", "dense bfloat16", "coarse-to-fine float32"} <= methods
  if name == "pair_batching":  # 6 frames, window 2, both ways: 2, 3, 4, 4, 3, 2 targets per frame
    fixed, bucketed = data["results"]
    assert fixed["pairs"] == bucketed["pairs"] == 18
    assert fixed["computed_pairs"] == 6 * 4 and bucketed["computed_pairs"] == 2 + 4 + 4 + 4 + 4 + 2
    assert bucketed["same_as_first"] is True
