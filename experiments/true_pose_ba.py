"""Do a run's matches support accurate cameras? Bundle adjustment started from the true poses.

  python experiments/true_pose_ba.py --seqs DEV/heldout_seed6000,... --runs DEV/sfm6000/RUN,...

For each finished `run_sfm` output folder and its synthetic sequence (ground truth needed),
in a temporary copy of the run's verified database (the run folder is not modified):

* "mapper": the run's own reconstruction (stats.json's rotation error);
* "mapper, re-triangulated": its poses kept, every verified match triangulated again
  (`pycolmap.triangulate_points`, the run's scaled thresholds) and bundle-adjusted;
* "true poses": the same, starting from the ground-truth poses instead.

Each line gives the rotation error (deg, after the best global rotation), points,
observations and mean reprojection error (px) of the three. If the true-pose start stays
near the truth with the same reprojection error as the mapper's result, the matches admit
an accurate reconstruction and the mapper settled in a different local minimum of the same
cost. Intrinsics are held constant, as in the runs. Use development sequences, never the
evaluation seeds.
"""

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from mapping_repeats import add_run_arguments, copy_verified_database, run_stats, sequence_runs  # noqa: E402


def rotation_error(rec, gt) -> float:
  from ddl_jax.sfm import evaluate as ev

  return ev.pose_errors(ev.camera_poses(rec), gt["names"], gt["cam_from_world"])[
    "rotation_error_deg_rotation_aligned"
  ]


def triangulate_and_adjust(run: Path, seq: Path, poses: dict, options, rounds: int = 3):
  """The run's reconstruction with `poses` ({name: (3, 4) cam_from_world}), its verified matches
  triangulated again and bundle-adjusted `rounds` times (constant intrinsics)."""
  import pycolmap

  rec = pycolmap.Reconstruction(str(run / "sparse"))
  for image_id in rec.reg_image_ids():
    image = rec.image(image_id)
    p = np.asarray(poses[image.name], np.float64)
    rec.frame(image.frame_id).rig_from_world = pycolmap.Rigid3d(
      pycolmap.Rotation3d(p[:, :3]), p[:, 3]
    )
  with tempfile.TemporaryDirectory() as tmp:
    tmp = Path(tmp)
    out = tmp / "triangulated"
    out.mkdir()
    rec = pycolmap.triangulate_points(
      rec, copy_verified_database(run, tmp), seq / "images", out, True, options, False
    )
  ba = pycolmap.BundleAdjustmentOptions()
  ba.print_summary = False
  ba.refine_focal_length = ba.refine_principal_point = ba.refine_extra_params = False
  for _ in range(rounds):
    pycolmap.bundle_adjustment(rec, ba)
  return rec


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  add_run_arguments(p)
  args = p.parse_args(argv)
  import pycolmap

  from ddl_jax.sequences import image_size, list_images, load_ground_truth
  from ddl_jax.sfm import evaluate as ev
  from ddl_jax.sfm.mapping import mapper_options, pixel_thresholds

  pairs = sequence_runs(args)
  print("| sequence | run | mapper | mapper, re-triangulated | true poses |\n|---|---|---|---|---|")
  errs = {"mapper": [], "true": []}
  for seq, run in pairs:
    params = run_stats(run)["params"]
    if not (run / "sparse").is_dir():
      raise SystemExit(f"{run}: no sparse model (its mapping produced none)")
    gt = load_ground_truth(seq)
    if gt is None:
      raise SystemExit(f"{seq}: no ground_truth.npz (a synthetic sequence is needed)")
    scale = params.get("threshold_scale", "auto")
    _, thresholds = pixel_thresholds(image_size(seq, list_images(seq)), scale)
    options = mapper_options(params["seed"], params["num_threads"], True, thresholds)
    own = pycolmap.Reconstruction(str(run / "sparse"))
    true = {str(n): pose for n, pose in zip(gt["names"], gt["cam_from_world"])}
    cells = []
    for key, rec in (
      ("mapper", own),
      ("retriangulated", triangulate_and_adjust(run, seq, ev.camera_poses(own), options)),
      ("true", triangulate_and_adjust(run, seq, true, options)),
    ):
      rot = rotation_error(rec, gt)
      if key in errs:
        errs[key].append(rot)
      cells.append(
        f"{rot:.2f} deg, {rec.num_points3D()} pts, {rec.compute_num_observations()} obs, "
        f"{rec.compute_mean_reprojection_error():.3f} px"
      )
    print(f"| {seq.name} | {run.name} | {' | '.join(cells)} |", flush=True)
  m, t = (np.asarray(errs[k], np.float64) for k in ("mapper", "true"))
  print(
    f"mapper: rotation error mean {np.mean(m):.2f}, median {np.median(m):.2f} deg; "
    f"from the true poses: mean {np.mean(t):.2f}, median {np.median(t):.2f}, worst {np.max(t):.2f} "
    f"over {len(m)} runs"
  )


if __name__ == "__main__":
  main()
