"""The mapper's retry after a run without a model: where its initial-pair search starts.

When COLMAP's incremental mapper finds no initial pair, it relaxes its thresholds itself
(16 deg, 100 inliers down to 4 deg, 25) and gives up; `run_mapping` then retries with the
next seed. The former retry started again at 8 deg / 50, repeating searches the failed
run had already made; the current one (`relaxed_init`) resumes at 2 deg / 25. For each
given run of `run_sfm` (its OUT folder: database and stamps) whose first attempt made no
model (others are listed as skipped), this maps the database
again with the retry's seed and each of the two starts (one attempt each, the run's own
mapper options, `num_threads`, intrinsics), timing both, and compares the two models:
registered images, points, and the largest difference of a relative rotation between two
cameras. COLMAP's multithreaded mapper does not repeat itself exactly, so the
current start is mapped twice: the second model's difference from the first is the noise
floor the former one's is measured against.

  python benchmarks/sfm_geometry.py --data D --slow 0-2 --planar 0-2 --pause "" \\
      --endoscopy "" --candidates w19g2f6bi,colmap
  python benchmarks/mapping_retry.py D/*/runs/w19g2f6bi D/*/runs/colmap \\
      --out benchmarks/results/mapping_retry.json
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

FORMER = {"mapper.init_min_tri_angle": 8.0, "mapper.init_min_num_inliers": 50}


def compare(a, b) -> dict:
  """Two models (pycolmap Reconstructions, None: no model): whether they register the same
  images and the largest difference of a relative rotation between two of them (deg; free
  of each model's own frame)."""
  from ddl_jax.sfm.evaluate import rotation_angle_deg

  if a is None or b is None:
    return {"same_images": a is None and b is None}
  ra, rb = (
    {im.name: im.cam_from_world().rotation.matrix() for im in m.images.values() if im.has_pose}
    for m in (a, b)
  )
  if set(ra) != set(rb):
    return {"same_images": False}
  names, worst = sorted(ra), 0.0
  for i, x in enumerate(names):
    for y in names[i + 1 :]:
      r = (ra[y] @ ra[x].T) @ (rb[y] @ rb[x].T).T
      worst = max(worst, float(rotation_angle_deg(r)))
  return {"same_images": True, "max_rotation_deg": worst}


def _map(run: Path, init: dict, work: Path) -> dict:
  from ddl_jax.sfm.mapping import load_model, run_mapping

  meta = json.loads((run / "mapping.done.meta.json").read_text())["params"]
  stats = json.loads((run / "stats.json").read_text())
  db = run / ("database_refined.db" if (run / "database_refined.db").exists() else "database.db")
  t0 = time.perf_counter()
  sparse = run_mapping(
    db,
    Path(stats["sequence"]) / "images",
    work,
    seed=meta["seed"] + 1,
    num_threads=meta["num_threads"],
    fix_intrinsics=meta["fix_intrinsics"],
    options={**meta["options"], **init},
    progress=False,
  )
  seconds = time.perf_counter() - t0
  model = load_model(sparse)
  reg = 0 if model is None else model.num_reg_images()
  pts = 0 if model is None else model.num_points3D()
  return {"seconds": round(seconds, 2), "registered": reg, "points": pts, "model": model}


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument("runs", nargs="+", help="run_sfm OUT folders")
  p.add_argument("--out", default=None)
  args = p.parse_args(argv)
  from ddl_jax.sfm.mapping import mapping_info, relaxed_init

  current = relaxed_init({}, no_initial_pair=True)
  rows, results = [], []
  skipped = []
  for run in map(Path, args.runs):
    if not (run / "mapping.done.meta.json").exists():
      raise SystemExit(f"{run}: no mapping stamp (not a run_sfm output folder)")
    info = mapping_info(run)
    if info.get("attempts", 1) < 2 or info.get("init_options") != current:
      skipped.append(str(run))  # its first attempt made a model (or an older code mapped it)
      print(f"{run}: not retried after a first attempt without a model, skipped", flush=True)
      continue
    with tempfile.TemporaryDirectory() as tmp:
      former = _map(run, FORMER, Path(tmp) / "former")
      now = _map(run, current, Path(tmp) / "current")
      again = _map(run, current, Path(tmp) / "again")
    diff = compare(former.pop("model"), now["model"])
    noise = compare(again.pop("model"), now.pop("model"))
    ratio = former["seconds"] / now["seconds"]
    results.append(
      {"run": str(run), "former": former, "current": now, "again": again, "ratio": ratio}
      | {"former_vs_current": diff, "again_vs_current": noise}
    )
    rows.append(
      [
        run.parent.parent.name,
        former["seconds"],
        now["seconds"],
        round(ratio, 2),
        f"{former['registered']} / {now['registered']}",
        f"{former['points']} / {now['points']} / {again['points']}",
        f"{diff.get('max_rotation_deg', float('nan')):.1e}",
        f"{noise.get('max_rotation_deg', float('nan')):.1e}",
      ]
    )
    print(rows[-1], flush=True)
  headers = ["run", "former s", "current s", "ratio", "views", "points (former / current / again)"]
  headers += ["max rot. diff former (deg)", "again (deg)"]
  table = C.print_table(headers, rows)
  C.write_json(
    args.out,
    {
      "benchmark": "mapping_retry",
      "machine": C.machine_info(),
      "former": FORMER,
      "current": current,
      "results": results,
      "skipped": skipped,
      "table_md": table,
    },
  )
  return 0


if __name__ == "__main__":
  sys.exit(main())
