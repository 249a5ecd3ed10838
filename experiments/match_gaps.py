"""How match quality falls with the frame gap: dense (shipped model) vs DoG+SIFT+MNN.

  python experiments/match_gaps.py --seeds 6000,...,6011 [--dir DEV] [--model pretrained]

For each development sequence (rendered as the demo does, into DIR/heldout_seed<S>; never
the evaluation seeds 5000-5002) and each frame gap g = 1..4, matches frames (i, i+g) for
i = 0, 3, 6, ... and prints, per method and gap: matches with ground truth, the share off by
more than 3 px (outliers) and by more than 1.5 px, and the median error of the rest. Dense:
the SfM pipeline's source points (2-px grid inside the mask eroded by 3 px), cycle-consistent
(3 px). SIFT: the pipeline's DoG settings, mutual nearest neighbours. Then the rotation error
(deg) of the essential matrix each method's matches give for each pair (OpenCV RANSAC, 1 px,
known intrinsics), median and worst over the pairs: the two-view geometry that COLMAP's
verification starts from. This is why the demo gives ddl a 3-frame window and SIFT a 4-frame
one (docs/acceptance.md, "ddl's pair window").
"""

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np


def pair_rotation_error(p0, p1, K, R_gt) -> float:
  """Rotation error (deg) of the relative pose from an essential matrix fitted to p0 -> p1."""
  from ddl_jax.sfm import evaluate as ev

  if len(p0) < 8:
    return float("nan")
  cv2.setRNGSeed(0)
  E, inl = cv2.findEssentialMat(p0, p1, K, cv2.RANSAC, 0.999, 1.0)
  if E is None or E.shape != (3, 3):
    return float("nan")
  _, R, _, _ = cv2.recoverPose(E, p0, p1, K, mask=inl.copy())
  return float(ev.rotation_angle_deg(R @ R_gt.T))


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--seeds", default="6000,6001,6002,6003")
  p.add_argument("--dir", type=Path, default=Path("dev_sfm"))
  p.add_argument("--model", default="pretrained")
  p.add_argument("--gaps", default="1,2,3,4")
  args = p.parse_args(argv)
  import ddl_jax
  from ddl_jax import demo
  from ddl_jax.data import synthetic
  from ddl_jax.evaluation import describe_fns
  from ddl_jax.sfm.common import list_images, load_image, load_mask
  from ddl_jax.sfm.keypoints import DOG_PARAMS, grid_keypoints, opencv_sift

  seeds = [int(s) for s in args.seeds.split(",")]
  if any(5000 <= s <= 5002 for s in seeds):
    raise SystemExit("seeds 5000-5002 are the evaluation sequences: choose others")
  gaps = [int(g) for g in args.gaps.split(",")]
  describe = describe_fns(["ddl"], args.model)["ddl"]
  sift = opencv_sift(**DOG_PARAMS)
  stats = {}  # (method, gap) -> [n, n > 3 px, n > 1.5 px, inlier errors, pair rotation errors]
  for seed in seeds:
    seq = demo._sequence(args.dir, seed, 20, 128, 160)
    names = list_images(seq)
    gt = np.load(seq / "ground_truth.npz", allow_pickle=True)
    K = gt["K"].astype(np.float64)
    R = [np.asarray(c)[:, :3] for c in gt["cam_from_world"]]
    images = [load_image(seq, n) for n in names]
    desc = [np.asarray(describe(im[None]))[0] for im in images]
    feats = [sift.detectAndCompute(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), None) for im in images]
    mask = load_mask(seq, images[0].shape[:2], margin=3)
    src = np.rint(grid_keypoints(mask, 2)).astype(np.int32)
    for g in gaps:
      for i in range(0, len(names) - g, 3):
        j = i + g
        target, ok = synthetic.dense_correspondences(seq, i, j)
        out = ddl_jax.dense_match(desc[i], desc[j], src, cycle_threshold=3.0)
        v = np.asarray(out["valid"])
        p0, p1 = src[v].astype(np.float64), np.asarray(out["points_b"])[v].astype(np.float64)
        (k0, d0), (k1, d1) = feats[i], feats[j]
        mm = (
          cv2.BFMatcher(cv2.NORM_L2, crossCheck=True).match(d0, d1) if len(k0) and len(k1) else []
        )
        s0 = np.array([k0[m.queryIdx].pt for m in mm]).reshape(-1, 2)
        s1 = np.array([k1[m.trainIdx].pt for m in mm]).reshape(-1, 2)
        R_gt = R[j] @ R[i].T
        for method, a, b in (("ddl", p0, p1), ("sift", s0, s1)):
          r = np.rint(a).astype(int)
          has = ok[r[:, 1], r[:, 0]]
          err = np.linalg.norm(b - (target[r[:, 1], r[:, 0]] + (a - r)), axis=1)[has]
          s = stats.setdefault((method, g), [0, 0, 0, [], []])
          s[0] += len(err)
          s[1] += int((err > 3).sum())
          s[2] += int((err > 1.5).sum())
          s[3] += list(err[err <= 3])
          s[4].append(pair_rotation_error(a, b, K, R_gt))
    print(f"seed {seed} done", file=sys.stderr, flush=True)
  print(
    "| method | gap | matches (with ground truth) | > 3 px | > 1.5 px | median error of the rest (px) "
    "| two-view rotation error, median / worst (deg) |"
  )
  print("|---|---:|---:|---:|---:|---:|---:|")
  for (method, g), (n, o3, o15, e, rot) in sorted(stats.items()):
    rot = np.asarray(rot)
    print(
      f"| {method} | {g} | {n} | {100 * o3 / max(n, 1):.0f} % | {100 * o15 / max(n, 1):.0f} % | "
      f"{np.median(e):.2f} | {np.nanmedian(rot):.1f} / {np.nanmax(rot):.1f} |"
    )


if __name__ == "__main__":
  main()
