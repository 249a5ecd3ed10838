"""The one-command demo (`make demo`): held-out synthetic endoscopy -> descriptor vs SIFT.

1. Renders a synthetic endoscopy sequence with a seed never used in training
   (`--seed`, default 5000; the shipped model trained on 1000-1013 and 2000-2035, development
   used 6000-6023) at the shipped model's 128x160.
2. Runs `eval.py` for the three tasks (PCK, flow, SfM) with the shipped model
   (`--model`, default `pretrained`) and the SIFT baselines.
3. Prints the tables and writes `OUT/summary.md`, `OUT/{pck,flow,sfm}/results.{json,md}`
   and the figures (`pck/heatmaps.png`, `pck/matches.png`, `flow/flow.png`,
   `sfm/sfm/<seq>/<method>/points.ply`, `.../reprojection.png`).

    python -m ddl_jax.demo --out demo_out
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

TASK_FLAGS = {
  "pck": ["--config.pck.interval=10", "--config.pck.max_pairs=60", "--config.pck.max_points=300"],
  "flow": ["--config.flow.gaps=(1,3,6)", "--config.flow.num_sources=3", "--config.flow.step=2"],
  "sfm": [
    "--config.sfm.window=4",
    "--config.sfm.ddl_window=3",
    "--config.sfm.keypoints=grid",
    "--config.sfm.grid_step=2",
    "--config.sfm.bidirectional=True",
  ],
}


def _sequence(out: Path, seed: int, frames: int, height: int, width: int) -> Path:
  from ddl_jax.data import synthetic

  seq = out / f"heldout_seed{seed}"
  if (seq / "meta.json").is_file():
    return seq
  print(
    f"[demo] rendering held-out synthetic sequence (seed {seed}, {frames} frames, "
    f"{height}x{width}) -> {seq}",
    flush=True,
  )
  return synthetic.generate_sequence(
    seq,
    seed=seed,
    frames=frames,
    height=height,
    width=width,
    texture_scarcity=0.7,
    num_points=2000,
    overwrite=True,
    progress=True,
  )


def _run_task(task: str, seq: Path, out: Path, model: str) -> dict:
  wd = out / task
  cmd = [
    sys.executable,
    str(ROOT / "eval.py"),
    f"--config={ROOT / 'configs' / 'eval.py'}",
    f"--config.task={task}",
    f"--config.sequences={seq}",
    f"--config.model={model}",
    f"--workdir={wd}",
    *TASK_FLAGS[task],
  ]
  print(f"[demo] {task}: {' '.join(cmd[1:])}", flush=True)
  t0 = time.perf_counter()
  r = subprocess.run(cmd, cwd=ROOT)
  if r.returncode != 0:
    raise SystemExit(f"[demo] eval.py failed for task {task} (exit {r.returncode})")
  res = json.loads((wd / "results.json").read_text())
  res["seconds"] = round(time.perf_counter() - t0, 1)
  return res


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m ddl_jax.demo", description=__doc__.split("\n\n")[0])
  p.add_argument("--out", type=Path, default=Path("demo_out"))
  p.add_argument("--model", default="pretrained")
  p.add_argument("--seed", type=int, default=5000)
  p.add_argument("--frames", type=int, default=20)
  p.add_argument("--size", default="128x160", help="HxW of the held-out sequence")
  p.add_argument("--tasks", default="pck,flow,sfm")
  args = p.parse_args(argv)
  if not (ROOT / "eval.py").is_file():
    raise SystemExit("the demo runs eval.py from a source checkout; clone the repository")
  from ddl_jax.evaluation import markdown_table

  h, w = (int(v) for v in args.size.lower().split("x"))
  out = args.out.absolute()
  out.mkdir(parents=True, exist_ok=True)
  t0 = time.perf_counter()
  seq = _sequence(out, args.seed, args.frames, h, w)
  parts = [
    f"# ddl-jax demo\n\nHeld-out synthetic sequence `{seq.name}` ({args.frames} frames, "
    f"{h}x{w}), model `{args.model}`.\n"
  ]
  for task in [t.strip() for t in args.tasks.split(",") if t.strip()]:
    res = _run_task(task, seq, out, args.model)
    parts.append(f"\n## {task} ({res['seconds']} s)\n\n" + markdown_table(task, res["methods"]))
  total = time.perf_counter() - t0
  parts.append(
    f"\nTotal time: {total:.0f} s. Figures: pck/heatmaps.png, pck/matches.png, "
    "flow/flow.png, sfm/sfm/*/*/reprojection.png, sfm/sfm/*/*/points.ply\n"
  )
  summary = "".join(parts)
  (out / "summary.md").write_text(summary)
  print("\n" + summary)
  return 0


if __name__ == "__main__":
  sys.exit(main())
