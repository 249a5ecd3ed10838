"""The acceptance table from demo runs: one column per held-out seed, one row per criterion.

Reads OUT/seed<S>/{pck,flow,sfm}/results.json as written by `python -m ddl_jax.demo --seed S
--out OUT/seed<S>` (or `experiments/acceptance.sh OUT "S1 S2 ..."`) and prints the markdown
table of docs/results.md (then the rotation errors' mean / median; `--sfm-only`: that line alone,
from the sfm results): PCK@5 against DoG+SIFT+MNN, matching score against dense SIFT,
registered views and sparse points against COLMAP's SIFT, rotation error against DoG+SIFT+MNN
(COLMAP's SIFT beside it), and on how many seeds each criterion is met. A seed whose SfM mapper needed a
retry (no model at the first seed) is marked.

  python experiments/acceptance_table.py ACC --seeds 7000,7001,7002,7003,7004
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def load(out: Path, seed: int, tasks=("pck", "flow", "sfm")) -> dict:
  """{task: methods dict} of one demo run; SystemExit naming the missing file."""
  res = {}
  for task in tasks:
    f = out / f"seed{seed}" / task / "results.json"
    if not f.is_file():
      raise SystemExit(
        f"error: {f} is missing (run `python -m ddl_jax.demo --seed {seed} --out {f.parents[1]}`)"
      )
    res[task] = json.loads(f.read_text())["methods"]
  return res


def _rot(m: dict) -> float | None:
  return m.get("rotation_error_deg") if m.get("registered", 0) >= 3 else None


def criteria(r: dict) -> list[tuple[str, str, bool]]:
  """[(criterion, cell text, met)] for one seed."""
  p, f, s = r["pck"], r["flow"], r["sfm"]
  ddl, sift, col = s["ddl"], s["sift"], s["colmap_sift"]
  pr = p["ddl"]["pck@5"] / max(p["sift"]["pck@5"], 1e-12)
  rows = [
    (
      "PCK@5 >= 1.5x DoG+SIFT+MNN on the same pairs",
      f"{100 * p['ddl']['pck@5']:.1f} vs {100 * p['sift']['pck@5']:.1f} % ({pr:.1f}x)",
      pr >= 1.5,
    ),
    (
      "matching score (flow) above dense SIFT",
      f"{100 * f['ddl']['matching_score']:.1f} vs {100 * f['dense_sift']['matching_score']:.1f} %",
      f["ddl"]["matching_score"] > f["dense_sift"]["matching_score"],
    ),
    (
      "registers >= as many views as COLMAP SIFT",
      f"{ddl['registered']} vs {col['registered']}",
      ddl["registered"] >= col["registered"],
    ),
  ]
  pts = ddl["points"] / max(col["points"], 1)
  rows.append(
    (
      ">= 5x COLMAP SIFT's sparse points",
      f"{ddl['points']} vs {col['points']} ({pts:.0f}x)",
      ddl["points"] >= 5 * col["points"],
    )
  )
  rd, rs, rc = _rot(ddl), _rot(sift), _rot(col)
  cell = ("no model" if rd is None else f"{rd:.2f}") + " vs " + ("-" if rs is None else f"{rs:.2f}")
  cell += (
    f" (COLMAP SIFT {rc:.2f} on {col['registered']} views)"
    if rc is not None
    else f" (COLMAP SIFT: {col['registered']} views)"
  )
  rows.append(
    (
      "rotation error no worse than SIFT's (deg)",
      cell,
      rd is not None and rs is not None and rd <= rs,
    )
  )
  return rows


def table(out: Path, seeds: list[int]) -> str:
  runs = {s: load(out, s) for s in seeds}
  per = {s: criteria(r) for s, r in runs.items()}
  head = [
    f"seed {s}"
    + (" (mapper retried)" if runs[s]["sfm"]["ddl"].get("mapping_attempts", 1) > 1 else "")
    for s in seeds
  ]
  lines = [
    "| criterion | " + " | ".join(head) + " | met |",
    "| --- |" + " --- |" * (len(seeds) + 1),
  ]
  for i, (name, _, _) in enumerate(per[seeds[0]]):
    met = sum(per[s][i][2] for s in seeds)
    cells = [per[s][i][1] + ("" if per[s][i][2] else " **x**") for s in seeds]
    lines.append(f"| {name} | " + " | ".join(cells) + f" | {met} of {len(seeds)} |")
  return "\n".join(lines) + "\n"


def rotation_summary(out: Path, seeds: list[int]) -> str:
  """One line: mean / median rotation error of ddl and SIFT over the seeds, and on how many
  ddl's is no worse (SIFT: where the runs have it)."""
  errors = {m: [] for m in ("ddl", "sift")}
  for s in seeds:
    sfm = load(out, s, ("sfm",))["sfm"]
    for m in errors:
      if m in sfm:
        errors[m].append(_rot(sfm[m]))
  parts = []
  for m, v in errors.items():
    if v and None not in v:
      parts.append(f"{m} {np.mean(v):.2f} / {np.median(v):.2f}")
  line = f"rotation error (deg) over {len(seeds)} seeds, mean / median: " + ", ".join(parts)
  if len(errors["sift"]) == len(seeds) and None not in errors["ddl"] + errors["sift"]:
    no_worse = sum(d <= t for d, t in zip(errors["ddl"], errors["sift"]))
    line += f"; ddl no worse than SIFT on {no_worse} of {len(seeds)}"
  return line + "\n"


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("out", type=Path, help="folder holding seed<S>/ demo outputs")
  ap.add_argument("--seeds", required=True, help="comma-separated seeds")
  ap.add_argument("--sfm-only", action="store_true", help="the rotation summary alone (sfm runs)")
  a = ap.parse_args(argv)
  seeds = [int(s) for s in a.seeds.split(",") if s.strip()]
  if not seeds:
    raise SystemExit("error: --seeds is empty")
  if not a.sfm_only:
    print(table(a.out, seeds))
  print(rotation_summary(a.out, seeds), end="")
  return 0


if __name__ == "__main__":
  sys.exit(main())
