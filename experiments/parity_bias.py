"""Mean error of dense matches by the source pixel's parity, against synthetic ground truth.

  python experiments/parity_bias.py --seqs DEV/heldout_seed6000,DEV/heldout_seed6016,DEV/heldout_seed6003
  python experiments/parity_bias.py --seqs ... --shift-average

For every other consecutive frame pair (i, i+1) of each synthetic sequence, the source points
of the demo's 2-px grid (inside the field-of-view mask) are matched densely into frame i+1
(`ddl_jax.dense_match`, 3-px cycle check), and again with the grid moved by one pixel in x, y
or both. Prints, per grid offset, the mean (x, y) error of the matches within 3 px of the
ground-truth correspondence (mean over pairs, with its standard error). A descriptor that does
not depend on the pixel parity gives the same mean for every offset. `--shift-average` uses
`ddl_jax.describe(..., shift_average=True)`. Use development sequences, never the evaluation seeds.
"""

import argparse
from pathlib import Path

import numpy as np

OFFSETS = ((0, 0), (1, 0), (0, 1), (1, 1))


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--seqs", required=True, help="comma-separated synthetic sequence folders")
  p.add_argument("--model", default="pretrained")
  p.add_argument("--shift-average", action="store_true")
  args = p.parse_args(argv)
  import ddl_jax
  from ddl_jax.data import synthetic
  from ddl_jax.evaluation import describe_fns
  from ddl_jax.sequences import list_images, load_image, load_mask
  from ddl_jax.sfm.keypoints import grid_keypoints

  describe = describe_fns(["ddl"], args.model, shift_average=args.shift_average)["ddl"]
  means = {off: [] for off in OFFSETS}
  for seq in (Path(s) for s in args.seqs.split(",")):
    names = list_images(seq)
    mask = load_mask(seq, load_image(seq, names[0]).shape[:2], margin=3)
    grid = np.rint(grid_keypoints(mask, 2)).astype(np.int32)
    for i in range(0, len(names) - 1, 2):
      desc = np.asarray(
        describe(np.stack([load_image(seq, names[i]), load_image(seq, names[i + 1])]))
      )
      target, has_truth = synthetic.dense_correspondences(seq, i, i + 1)
      for off in OFFSETS:
        src = grid + np.array(off, np.int32)
        src = src[mask[src[:, 1], src[:, 0]]]
        out = ddl_jax.dense_match(desc[0], desc[1], src, cycle_threshold=3.0)
        valid = np.asarray(out["valid"])
        p0, p1 = src[valid], np.asarray(out["points_b"])[valid].astype(np.float64)
        known = has_truth[p0[:, 1], p0[:, 0]]
        err = p1[known] - target[p0[known, 1], p0[known, 0]]
        err = err[np.linalg.norm(err, axis=1) < 3.0]
        means[off].append(err.mean(0))
  print(
    "| source grid offset (x, y) | mean error x (px) | mean error y (px) | pairs |\n|---|---:|---:|---:|"
  )
  for off, m in means.items():
    m = np.asarray(m)
    se = m.std(0, ddof=1) / np.sqrt(len(m))
    print(
      f"| {off} | {m[:, 0].mean():+.3f} ± {se[0]:.3f} | {m[:, 1].mean():+.3f} ± {se[1]:.3f} | {len(m)} |"
    )


if __name__ == "__main__":
  main()
