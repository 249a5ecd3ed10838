"""Where a reconstruction's rotation error comes from: relative rotation errors between
consecutive registered frames (deg), against the sequence's ground truth.

  python experiments/relative_rotations.py SEQ_DIR SPARSE_DIR [SPARSE_DIR ...]
  e.g. SEQ_DIR=demo_out/heldout_seed5000, SPARSE_DIR=demo_out/sfm/sfm/heldout_seed5000/ddl/sparse
"""
import sys

import numpy as np
import pycolmap

from ddl_jax.sfm import evaluate as ev


def consecutive_errors(seq_dir, sparse_dir):
  gt = np.load(f"{seq_dir}/ground_truth.npz", allow_pickle=True)
  gt_r = {str(n): np.asarray(p)[:, :3] for n, p in zip(gt["names"], gt["cam_from_world"])}
  est = {n: p[:, :3] for n, p in ev.camera_poses(pycolmap.Reconstruction(str(sparse_dir))).items()}
  names = sorted(n for n in est if n in gt_r)
  errs = [float(ev.rotation_angle_deg((est[b] @ est[a].T) @ (gt_r[b] @ gt_r[a].T).T))
          for a, b in zip(names[:-1], names[1:])]
  return names, errs


def main(argv):
  if len(argv) < 2:
    raise SystemExit(__doc__)
  for sparse in argv[1:]:
    names, errs = consecutive_errors(argv[0], sparse)
    worst = int(np.argmax(errs))
    print(f"{sparse}: median {np.median(errs):.2f} deg, worst {errs[worst]:.2f} deg "
          f"({names[worst]} -> {names[worst + 1]}); all: {' '.join(f'{e:.1f}' for e in errs)}")


if __name__ == "__main__":
  main(sys.argv[1:])
