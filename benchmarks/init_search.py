"""Mapping with and without the initial-pair search that ends hopeless attempts early.

Before each incremental mapping attempt, `run_mapping` (skip_hopeless, the default) makes
COLMAP's own initial-pair test on every pair of the database, both directions
(`ddl_jax.colmap_child.initial_pair_search`). When no pair passes it at COLMAP's most
relaxed thresholds (4 deg, 25 inliers from the defaults: a slow camera), the attempt ends
without a model at once; COLMAP's mapper would search five times, relaxing its thresholds,
and fail. For each given `run_sfm` OUT folder this maps its database again as the run did
(seed, threads, intrinsics, options, retries), without the search, with it, and with it
once more (COLMAP's multithreaded mapper does not repeat itself exactly: the repeat is the
noise floor), timing each, and compares the models (registered images, points, the largest
difference of a relative rotation between two cameras).

  python benchmarks/sfm_geometry.py --data D --slow 0-2 --planar 0-2 --pause 0 \\
      --endoscopy 6000-6002 --candidates w19g2f6bi
  python benchmarks/init_search.py D/*/runs/w19g2f6bi --out benchmarks/results/init_search.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402
from mapping_retry import map_and_compare, remap  # noqa: E402


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument("runs", nargs="+", help="run_sfm OUT folders")
  p.add_argument("--out", default=None)
  args = p.parse_args(argv)
  rows, results = [], []
  for run in map(Path, args.runs):
    if not (run / "mapping.done.meta.json").exists():
      raise SystemExit(f"{run}: no mapping stamp (not a run_sfm output folder)")
    r = map_and_compare(
      run,
      lambda k, work: remap(run, work, lambda _: dict(skip_hopeless=k == "with")),
      "without",
      "with",
    )
    results.append(r)
    without, with_, again = r["without"], r["with"], r["again"]
    diff, noise = r["without_vs_with"], r["again_vs_with"]
    rows.append(
      [
        run.parent.parent.name,
        without["seconds"],
        with_["seconds"],
        round(r["ratio"], 2),
        len(with_["hopeless_attempts"]),
        f"{without['registered']} / {with_['registered']}",
        f"{without['points']} / {with_['points']} / {again['points']}",
        f"{diff.get('max_rotation_deg', float('nan')):.1e}",
        f"{noise.get('max_rotation_deg', float('nan')):.1e}",
      ]
    )
    print(rows[-1], flush=True)
  headers = ["run", "without s", "with s", "ratio", "skipped attempts", "views"]
  headers += ["points (without / with / again)", "max rot. diff without (deg)", "again (deg)"]
  table = C.print_table(headers, rows)
  C.write_json(
    args.out,
    {
      "benchmark": "init_search",
      "machine": C.machine_info(),
      "results": results,
      "table_md": table,
    },
  )
  return 0


if __name__ == "__main__":
  sys.exit(main())
