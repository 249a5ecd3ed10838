"""How much does a sequence's rotation error move when a few verified matches are dropped?

  python experiments/match_dropout.py --seqs DEV/heldout_seed6000,... --runs DEV/sfm6000/RUN,... \\
      [--fraction 0.05] [--draws 3] [--against DEV/sfm6000/OTHER_RUN,...]

For each finished `run_sfm` output folder and its sequence, in a temporary copy of the run's
verified database (the run folder is not modified): drop `--fraction` of every verified
pair's inlier matches at random (draw k uses random seed k), re-run only the mapping stage
with the run's seed, threads, constant intrinsics and scaled pixel thresholds, and measure
the rotation error (deg, after the best global rotation). Prints the run's own error, each
draw's, and their range; then the mean range and the mean error over the run and its draws.
`--against` does the same for a second set of run folders (another method on the same
sequences) and counts how often the first is at or below it. A range of degrees means that a
per-sequence comparison of rotation errors is decided largely by which matches happen to be
there. Use development sequences, never the evaluation seeds.
"""

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from mapping_repeats import add_run_arguments, copy_verified_database, run_stats, sequence_runs  # noqa: E402


def drop_matches(db_path: Path, fraction: float, seed: int) -> None:
  """Remove `fraction` of each verified pair's inlier matches (at random) from a database, in place."""
  import pycolmap

  rng = np.random.default_rng(seed)
  db = pycolmap.Database.open(str(db_path))
  try:
    pair_ids, geometries = db.read_two_view_geometries()
    for pair_id, tvg in zip(pair_ids, geometries):
      inliers = np.asarray(tvg.inlier_matches)
      keep = rng.random(len(inliers)) >= fraction
      tvg.inlier_matches = np.ascontiguousarray(inliers[keep], dtype=inliers.dtype)
      db.update_two_view_geometry(*pycolmap.pair_id_to_image_pair(pair_id), tvg)
  finally:
    db.close()


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  add_run_arguments(p)
  p.add_argument("--fraction", type=float, default=0.05)
  p.add_argument("--draws", type=int, default=3)
  p.add_argument(
    "--against",
    default="",
    help="comma-separated run folders of another method on the same sequences, to compare with",
  )
  args = p.parse_args(argv)
  if not 0.0 < args.fraction < 1.0:
    raise SystemExit(f"--fraction must be in (0, 1), got {args.fraction}")
  pairs = sequence_runs(args)
  against = None
  if args.against:
    against = [Path(r) for r in args.against.split(",")]
    if len(against) != len(pairs):
      raise SystemExit(f"{len(pairs)} sequences but {len(against)} --against run folders")
  print(
    f"| sequence | run | own | {' | '.join(f'draw {k}' for k in range(args.draws))} | range |\n"
    f"|---|---|---:|{'---:|' * args.draws}---:|"
  )
  table = {}  # run set -> (sequences, 1 + draws) rotation errors
  for key, folders in (("runs", [r for _, r in pairs]), ("against", against)):
    if folders is None:
      continue
    rows = []
    for (seq, _), run in zip(pairs, folders):
      rows.append(_draw_errors(seq, run, args.fraction, args.draws))
      e = rows[-1]
      print(
        f"| {seq.name} | {run.name} | {' | '.join(f'{v:.2f}' for v in e)} | "
        f"{np.nanmax(e) - np.nanmin(e):.2f} |",
        flush=True,
      )
    table[key] = np.asarray(rows)
  for key, e in table.items():
    r = np.nanmax(e, axis=1) - np.nanmin(e, axis=1)
    print(
      f"--{key}: mean range {np.mean(r):.2f} deg, median {np.median(r):.2f} over {len(r)} runs "
      f"({args.draws} draws of {args.fraction:.0%} dropped matches each); own + draws: mean "
      f"{np.nanmean(e):.2f} deg, median over the sequences {np.median(np.nanmean(e, axis=1)):.2f}"
    )
  if against is not None:
    a, b = table["runs"], table["against"]
    lower = int(np.sum(np.nanmean(a, axis=1) <= np.nanmean(b, axis=1)))
    pairings = np.mean(a[:, :, None] <= b[:, None, :])
    print(
      f"--runs at or below --against: on {lower} of {len(a)} sequences (mean of own + draws); "
      f"in {pairings:.0%} of the pairings of a --runs run with an --against run of the same sequence"
    )


def _draw_errors(seq: Path, run: Path, fraction: float, draws: int) -> np.ndarray:
  """(1 + draws,) rotation errors (deg; NaN: no model): the run's own, then one per dropout draw."""
  from ddl_jax.sequences import image_size, list_images, load_ground_truth
  from ddl_jax.sfm.evaluate import reconstruction_stats
  from ddl_jax.sfm.mapping import load_model, pixel_thresholds, run_mapping

  own = run_stats(run)
  params = own["params"]
  names = list_images(seq)
  _, options = pixel_thresholds(image_size(seq, names), params.get("threshold_scale", "auto"))
  errs = [own.get("rotation_error_deg_rotation_aligned")]
  for k in range(draws):
    with tempfile.TemporaryDirectory() as tmp:
      tmp = Path(tmp)
      db = copy_verified_database(run, tmp)
      drop_matches(db, fraction, k)
      sparse = run_mapping(
        db,
        seq / "images",
        tmp,
        seed=params["seed"],
        num_threads=params["num_threads"],
        fix_intrinsics=params["intrinsics_fixed"],
        options=options,
      )
      errs.append(
        reconstruction_stats(load_model(sparse), len(names), load_ground_truth(seq)).get(
          "rotation_error_deg_rotation_aligned"
        )
      )
  return np.asarray([np.nan if v is None else v for v in errs], np.float64)


if __name__ == "__main__":
  main()
