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


def map_and_compare(run: Path, map_one, a: str, b: str) -> dict:
  """Map `run`'s database with setting `a`, with `b`, and with `b` again (`map_one(name,
  work folder) -> {seconds, registered, points, model, ...}`), and compare the models:
  {run, a, b, again, ratio (a's seconds / b's), a_vs_b, again_vs_b}."""
  with tempfile.TemporaryDirectory() as tmp:
    first, second, again = (map_one(k, Path(tmp) / f"{k}{i}") for i, k in enumerate((a, b, b)))
  return {
    "run": str(run),
    a: first,
    b: second,
    "again": again,
    "ratio": first["seconds"] / second["seconds"],
    f"{a}_vs_{b}": compare(first.pop("model"), second["model"]),
    f"again_vs_{b}": compare(again.pop("model"), second.pop("model")),
  }


def remap(run: Path, work: Path, settings=lambda params: {}) -> dict:
  """Map `run`'s database again into `work` as the run did (its mapping stamp's seed,
  threads, intrinsics, options, retries), with `settings(params)` (run_mapping arguments)
  over those; timed: {seconds, registered, points, attempts, seed_used, hopeless_attempts,
  model}."""
  from ddl_jax.sfm.mapping import load_model, mapping_info, run_mapping

  params = json.loads((run / "mapping.done.meta.json").read_text())["params"]
  stats = json.loads((run / "stats.json").read_text())
  db = run / ("database_refined.db" if (run / "database_refined.db").exists() else "database.db")
  args = dict(
    seed=params["seed"],
    num_threads=params["num_threads"],
    fix_intrinsics=params["fix_intrinsics"],
    options=params["options"],
    mapper=params.get("mapper", "incremental"),
    retries=params.get("retries", 0),
    retry_below=params.get("retry_below", 0.0),
    progress=False,
  )
  args.update(settings(params))
  t0 = time.perf_counter()
  sparse = run_mapping(db, Path(stats["sequence"]) / "images", work, **args)
  seconds = time.perf_counter() - t0
  model, info = load_model(sparse), mapping_info(work)
  return {
    "seconds": round(seconds, 2),
    "registered": 0 if model is None else model.num_reg_images(),
    "points": 0 if model is None else model.num_points3D(),
    "attempts": info["attempts"],
    "seed_used": info["seed_used"],
    "hopeless_attempts": info.get("hopeless_attempts", []),
    "model": model,
  }


def _map(run: Path, init: dict, work: Path) -> dict:
  """One attempt at the retry's seed with the initial-pair options `init`."""

  def settings(params):
    options = {**params["options"], **init}
    return dict(seed=params["seed"] + 1, options=options, retries=0, retry_below=0.0)

  return remap(run, work, settings)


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
    starts = {"former": FORMER, "current": current}
    r = map_and_compare(run, lambda k, work: _map(run, starts[k], work), "former", "current")
    results.append(r)
    former, now, again = r["former"], r["current"], r["again"]
    diff, noise = r["former_vs_current"], r["again_vs_current"]
    rows.append(
      [
        run.parent.parent.name,
        former["seconds"],
        now["seconds"],
        round(r["ratio"], 2),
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
