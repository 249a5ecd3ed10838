"""How much does a sequence's rotation error move when a few verified matches are dropped?

  python experiments/match_dropout.py --seqs DEV/heldout_seed6000,... --runs DEV/sfm6000/RUN,... \\
      [--fraction 0.05] [--draws 3]

For each finished `run_sfm` output folder and its sequence, in a temporary copy of the run's
verified database (the run folder is not modified): drop `--fraction` of every verified
pair's inlier matches at random (draw k uses random seed k), re-run only the mapping stage
with the run's seed, threads, constant intrinsics and scaled pixel thresholds, and measure
the rotation error (deg, after the best global rotation). Prints the run's own error, each
draw's, and their range; then the mean range. A range of degrees means that a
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
  args = p.parse_args(argv)
  if not 0.0 < args.fraction < 1.0:
    raise SystemExit(f"--fraction must be in (0, 1), got {args.fraction}")
  from ddl_jax.sfm.common import image_size, list_images, load_ground_truth
  from ddl_jax.sfm.evaluate import reconstruction_stats
  from ddl_jax.sfm.mapping import load_model, pixel_thresholds, run_mapping
  pairs = sequence_runs(args)
  print(f"| sequence | run | own | {' | '.join(f'draw {k}' for k in range(args.draws))} | range |\n"
        f"|---|---|---:|{'---:|' * args.draws}---:|")
  ranges = []
  for seq, run in pairs:
    own = run_stats(run)
    params = own["params"]
    names = list_images(seq)
    _, options = pixel_thresholds(image_size(seq, names), params.get("threshold_scale", "auto"))
    errs = [own.get("rotation_error_deg_rotation_aligned")]
    for k in range(args.draws):
      with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        db = copy_verified_database(run, tmp)
        drop_matches(db, args.fraction, k)
        sparse = run_mapping(db, seq / "images", tmp, seed=params["seed"], num_threads=params["num_threads"],
                             fix_intrinsics=params["intrinsics_fixed"], options=options)
        errs.append(reconstruction_stats(load_model(sparse), len(names), load_ground_truth(seq))
                    .get("rotation_error_deg_rotation_aligned"))
    e = np.asarray([np.nan if v is None else v for v in errs], np.float64)
    ranges.append(np.nanmax(e) - np.nanmin(e))
    print(f"| {seq.name} | {run.name} | {' | '.join(f'{v:.2f}' for v in e)} | {ranges[-1]:.2f} |", flush=True)
  print(f"mean range {np.mean(ranges):.2f} deg, median {np.median(ranges):.2f} over {len(ranges)} runs "
        f"({args.draws} draws of {args.fraction:.0%} dropped matches each)")


if __name__ == "__main__":
  main()
