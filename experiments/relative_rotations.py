"""Where a reconstruction's rotation error comes from: relative rotations between consecutive
registered frames, against the sequence's ground truth.

  python experiments/relative_rotations.py SEQ_DIR SPARSE_DIR [SPARSE_DIR ...]
  e.g. SEQ_DIR=demo_out/heldout_seed5000, SPARSE_DIR=demo_out/sfm/sfm/heldout_seed5000/ddl/sparse

Per model: the error of each consecutive pair's relative rotation (deg; median, worst, all), and
the signed difference of its rotation angle from the true one ("shortfall": estimated minus
true angle, deg; negative = the reconstruction turns less than the camera did), its mean per
pair, its sum over the sequence and the mean of its absolute value. Errors of either sign
partly cancel along a sequence; a consistent shortfall adds up.
"""

import sys

import numpy as np
import pycolmap

from ddl_jax.sfm import evaluate as ev


def _rotations(seq_dir, sparse_dir):
  gt = np.load(f"{seq_dir}/ground_truth.npz", allow_pickle=True)
  gt_r = {str(n): np.asarray(p)[:, :3] for n, p in zip(gt["names"], gt["cam_from_world"])}
  est = {n: p[:, :3] for n, p in ev.camera_poses(pycolmap.Reconstruction(str(sparse_dir))).items()}
  names = sorted(n for n in est if n in gt_r)
  return names, est, gt_r


def relative_rotation_errors(names, est, gt_r):
  """Per consecutive pair (a, b) of names: (error angle (deg), estimated - true angle (deg)).

  est, gt_r: {name: (3, 3) cam_from_world rotation}.
  """
  errs, short = [], []
  for a, b in zip(names[:-1], names[1:]):
    r_est, r_gt = est[b] @ est[a].T, gt_r[b] @ gt_r[a].T
    errs.append(float(ev.rotation_angle_deg(r_est @ r_gt.T)))
    short.append(float(ev.rotation_angle_deg(r_est) - ev.rotation_angle_deg(r_gt)))
  return errs, short


def consecutive_rotations(seq_dir, sparse_dir):
  """(names, error angles, estimated - true angles), deg per consecutive pair, of a model against ground truth."""
  names, est, gt_r = _rotations(seq_dir, sparse_dir)
  return (names, *relative_rotation_errors(names, est, gt_r))


def main(argv):
  if len(argv) < 2:
    raise SystemExit(__doc__)
  for sparse in argv[1:]:
    names, errs, short = consecutive_rotations(argv[0], sparse)
    worst = int(np.argmax(errs))
    print(
      f"{sparse}: median {np.median(errs):.2f} deg, worst {errs[worst]:.2f} deg "
      f"({names[worst]} -> {names[worst + 1]}); all: {' '.join(f'{e:.1f}' for e in errs)}"
    )
    s = np.asarray(short)
    print(
      f"  angle shortfall (estimated - true): mean {s.mean():+.3f} deg per pair, sum {s.sum():+.2f} deg, "
      f"mean |.| {np.abs(s).mean():.3f} deg; all: {' '.join(f'{v:+.2f}' for v in s)}"
    )


if __name__ == "__main__":
  main(sys.argv[1:])
