"""How much does COLMAP's mapping alone vary? Re-run only the mapping stage of a finished
`run_sfm` output on the same verified database, N times, and print each run's statistics.

  python experiments/mapping_repeats.py SEQ_DIR SFM_OUT [--runs 3] [--threads N]

SFM_OUT: a `run_sfm` output folder (its stats.json gives the mapper settings). Each run maps
into a temporary folder (SFM_OUT is not modified); the differences between runs are COLMAP's
multi-threaded run-to-run variation, not that of the matches (`--threads 1`: none).
"""

import argparse
import json
import shutil
import tempfile
from pathlib import Path

DATABASE_FILES = (
  "database.db",
  "database.db-wal",
  "database.db-shm",
  "database.db.verified",
  "database.db.verified.meta.json",
)


def copy_verified_database(src: Path, dst: Path) -> Path:
  """Copy a run folder's verified COLMAP database (and its stamps) into dst; returns dst/database.db."""
  for name in DATABASE_FILES:
    if (src / name).exists():
      shutil.copy(src / name, dst / name)
  return dst / "database.db"


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
  """--seqs / --runs: comma-separated sequence folders and their run_sfm output folders."""
  parser.add_argument("--seqs", required=True, help="comma-separated sequence folders")
  parser.add_argument(
    "--runs", required=True, help="comma-separated run_sfm output folders, one per sequence"
  )


def sequence_runs(args) -> list[tuple[Path, Path]]:
  """(sequence, run folder) pairs from --seqs / --runs; exits if their counts differ."""
  seqs = [Path(s) for s in args.seqs.split(",")]
  runs = [Path(r) for r in args.runs.split(",")]
  if len(seqs) != len(runs):
    raise SystemExit(f"{len(seqs)} sequences but {len(runs)} run folders")
  return list(zip(seqs, runs))


def run_stats(run: Path) -> dict:
  """A finished run_sfm folder's stats.json (its result and, under "params", its settings); exits if absent."""
  stats_file = run / "stats.json"
  if not stats_file.is_file():
    raise SystemExit(
      f"{stats_file}: no stats.json; run run_sfm (or experiments/sfm_options.py) first"
    )
  return json.loads(stats_file.read_text())


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("seq", type=Path)
  p.add_argument("sfm_out", type=Path)
  p.add_argument("--runs", type=int, default=3)
  p.add_argument("--threads", type=int, help="COLMAP's threads (default: the run's)")
  args = p.parse_args(argv)
  from ddl_jax.sequences import list_images, load_ground_truth
  from ddl_jax.sfm.evaluate import reconstruction_stats
  from ddl_jax.sfm.mapping import load_model, run_mapping

  params = run_stats(args.sfm_out)["params"]
  n = len(list_images(args.seq))
  gt = load_ground_truth(args.seq)
  print("| run | registered | points | rotation error (deg) |\n|---:|---:|---:|---:|")
  for k in range(args.runs):
    with tempfile.TemporaryDirectory() as tmp:
      tmp = Path(tmp)
      sparse = run_mapping(
        copy_verified_database(args.sfm_out, tmp),
        args.seq / "images",
        tmp,
        seed=params["seed"],
        num_threads=args.threads or params["num_threads"],
        fix_intrinsics=params["intrinsics_fixed"],
        options=params.get("mapper_options") or {},
      )
      st = reconstruction_stats(load_model(sparse), n, gt)
      print(
        f"| {k + 1} | {st['registered']}/{n} | {st['points']} | "
        f"{st.get('rotation_error_deg_rotation_aligned', float('nan')):.2f} |",
        flush=True,
      )


if __name__ == "__main__":
  main()
