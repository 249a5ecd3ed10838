"""Incremental vs global mapping (COLMAP's GLOMAP) on the same verified databases.

  python experiments/compare_mappers.py --seqs DEV/heldout_seed6000,... --runs DEV/sfm6000/RUN,...

For each finished `run_sfm` output folder (its stats.json holds the incremental result and
its settings) and its sequence, re-runs only the mapping stage with `mapper="global"` in a
temporary folder (the run folder is not modified), with the same seed, threads and constant
intrinsics, and COLMAP's pixel thresholds scaled as the run's (`threshold_scale`;
`ddl_jax.sfm.pixel_thresholds(..., mapper="global")`; `--threshold-scale colmap` keeps
GLOMAP's own). Prints registered views, points and
rotation error (deg, after the best global rotation) of both mappers, then the mean and
median rotation error of each. Use development sequences, never the evaluation seeds.
"""

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from mapping_repeats import add_run_arguments, copy_verified_database, run_stats, sequence_runs  # noqa: E402


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  add_run_arguments(p)
  p.add_argument(
    "--threshold-scale",
    default=None,
    help="pixel-threshold scale for the global mapper: auto, colmap or a number (default: the run's)",
  )
  args = p.parse_args(argv)
  from ddl_jax.sequences import image_size, list_images, load_ground_truth
  from ddl_jax.sfm.evaluate import reconstruction_stats
  from ddl_jax.sfm.mapping import load_model, pixel_thresholds, run_mapping

  pairs = sequence_runs(args)
  print(
    "| sequence | run | incremental: registered, points, rotation error | global: registered, points, "
    "rotation error |\n|---|---|---|---|"
  )
  errs = {"incremental": [], "global": []}
  for seq, run in pairs:
    inc = run_stats(run)
    params = inc["params"]
    names = list_images(seq)
    scale = args.threshold_scale or params.get("threshold_scale", "auto")
    if scale not in ("auto", "colmap"):
      scale = float(scale)
    _, options = pixel_thresholds(image_size(seq, names), scale, "global")
    with tempfile.TemporaryDirectory() as tmp:
      tmp = Path(tmp)
      sparse = run_mapping(
        copy_verified_database(run, tmp),
        seq / "images",
        tmp,
        seed=params["seed"],
        num_threads=params["num_threads"],
        fix_intrinsics=params["intrinsics_fixed"],
        options=options,
        mapper="global",
      )
      glob = reconstruction_stats(load_model(sparse), len(names), load_ground_truth(seq))
    cells = []
    for key, st in (("incremental", inc), ("global", glob)):
      rot = st.get("rotation_error_deg_rotation_aligned")
      rot = float("nan") if rot is None else rot
      errs[key].append(rot)
      cells.append(f"{st['registered']}/{len(names)}, {st['points']}, {rot:.2f}")
    print(f"| {seq.name} | {run.name} | {cells[0]} | {cells[1]} |", flush=True)
  inc_e, glob_e = (np.asarray(errs[k], np.float64) for k in ("incremental", "global"))
  for key, e in (("incremental", inc_e), ("global", glob_e)):
    print(
      f"{key}: rotation error mean {np.mean(e):.2f}, median {np.median(e):.2f} deg over {len(e)} runs"
    )
  print(f"global lower on {int(np.sum(glob_e < inc_e))} of {len(inc_e)}")


if __name__ == "__main__":
  main()
