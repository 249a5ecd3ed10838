"""The one-command demo (`make demo`): held-out synthetic endoscopy -> descriptor vs SIFT.

1. Renders a synthetic endoscopy sequence with a seed never used in training
   (`--seed`, default 5000; the shipped model trained on 1000-1013 and 2000-2035, development
   used 6000-6023) at the shipped model's 128x160.
2. Evaluates the three tasks (PCK, flow, SfM; `ddl_jax.evaluation.evaluate`, what `eval.py`
   runs) with the shipped model (`--model`, default `pretrained`) and the SIFT baselines; SfM
   with the video settings (`ddl_jax.sfm.SfMConf.named("video")`). COLMAP's output goes to
   each SfM run's colmap.log (`--verbose`: on the terminal).
3. Prints the tables and writes `OUT/summary.md`, `OUT/{pck,flow,sfm}/results.{json,md}`
   and the figures (`pck/heatmaps.png`, `pck/matches.png`, `flow/flow.png`,
   `sfm/sfm/<seq>/<method>/points.ply`, `.../reprojection.png`, `.../trajectory.png`).

    python -m ddl_jax.demo --out demo_out
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

#: the demo's config per task: `ddl_jax.evaluation.get_config` variant, then changed values
TASK_CONFIGS = {
  "pck": ("pck", {"interval": 10, "max_pairs": 60, "max_points": 300}),
  "flow": ("flow", {"gaps": (1, 3, 6), "num_sources": 3, "step": 2}),
  "sfm": ("sfm,video", {}),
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


def task_config(task: str, seq: Path, model: str, verbose: bool = False, extra=None):
  """The evaluation config the demo runs for `task` on `seq` (`extra`: more changed values)."""
  from ddl_jax.errors import ConfigError
  from ddl_jax.evaluation import get_config

  if task not in TASK_CONFIGS:
    raise ConfigError(f"--tasks: unknown task {task!r}; choose from {sorted(TASK_CONFIGS)}")
  variant, changes = TASK_CONFIGS[task]
  c = get_config(variant)
  c.sequences, c.model, c.verbose = str(seq), model, verbose
  for k, v in {**changes, **(extra or {})}.items():
    c[task][k] = v
  return c


def _run_task(task: str, seq: Path, out: Path, model: str, verbose: bool, extra=None) -> dict:
  from ddl_jax.evaluation import evaluate

  wd = out / task
  c = task_config(task, seq, model, verbose, extra)
  changes = {**TASK_CONFIGS[task][1], **(extra or {})}
  changed = ", ".join(f"{task}.{k}={v}" for k, v in changes.items())
  print(
    f"[demo] {task}: evaluate(get_config({TASK_CONFIGS[task][0]!r})"
    + (f" with {changed}" if changed else "")
    + f") -> {wd}",
    flush=True,
  )
  t0 = time.perf_counter()
  res = evaluate(c, wd)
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
  p.add_argument("--refine", action="store_true", help="SfM with keypoint adjustment (ddl)")
  p.add_argument(
    "--window", type=int, default=None, help="ddl's SfM pairs at most this many frames apart"
  )
  p.add_argument(
    "-v", "--verbose", action="store_true", help="COLMAP's output on the terminal (else colmap.log)"
  )
  args = p.parse_args(argv)
  from ddl_jax.errors import DDLError
  from ddl_jax.evaluation import markdown_table

  tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
  bad = [t for t in tasks if t not in TASK_CONFIGS]
  if bad:
    p.error(f"--tasks: unknown task(s) {bad}; choose from {sorted(TASK_CONFIGS)}")

  if args.window is not None and args.window < 1:
    p.error(f"--window must be >= 1, got {args.window}")
  sfm_changes = {"refine": True} if args.refine else {}
  if args.window is not None:
    sfm_changes["ddl_window"] = args.window
  h, w = (int(v) for v in args.size.lower().split("x"))
  out = args.out.absolute()
  out.mkdir(parents=True, exist_ok=True)
  t0 = time.perf_counter()
  seq = _sequence(out, args.seed, args.frames, h, w)
  parts = [
    f"# ddl-jax demo\n\nHeld-out synthetic sequence `{seq.name}` ({args.frames} frames, "
    f"{h}x{w}), model `{args.model}`.\n"
  ]
  for task in tasks:
    try:
      extra = sfm_changes if task == "sfm" else None
      res = _run_task(task, seq, out, args.model, args.verbose, extra)
    except (DDLError, FileNotFoundError) as e:
      print(f"error: {e}", file=sys.stderr)
      return 2
    parts.append(f"\n## {task} ({res['seconds']} s)\n\n" + markdown_table(task, res["methods"]))
  total = time.perf_counter() - t0
  parts.append(
    f"\nTotal time: {total:.0f} s. Figures: pck/heatmaps.png, pck/matches.png, "
    "flow/flow.png, sfm/sfm/*/*/{reprojection,trajectory}.png, sfm/sfm/*/*/points.ply\n"
  )
  summary = "".join(parts)
  (out / "summary.md").write_text(summary)
  print("\n" + summary)
  return 0


if __name__ == "__main__":
  sys.exit(main())
