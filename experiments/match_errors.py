"""How precise, and how independent, are the matches? Dense (shipped model) vs DoG+SIFT+MNN.

  python experiments/match_errors.py SEQ_DIR [--model pretrained] [--pairs 5:6,10:11,2:5]

SEQ_DIR: a synthetic sequence (dense ground truth), e.g. one rendered by
`experiments/sfm_options.py` (development seeds 6000+). For each frame pair, both methods
match from the frame's DoG keypoints (the SfM pipeline's source points); matches within
3 px of the ground truth are compared: median end-point error, and the correlation of each
match's error vector with that of its nearest neighbouring match (0: independent errors,
which bundle adjustment averages away; near 1: neighbours share their error, which biases
the camera poses). The "same points" column compares both on the same points (the sources
of the SIFT matches, so neighbour distances are equal); the last one refines the dense
matches to sub-pixel precision (`ddl_jax.matching.refine_subpixel`), which shows whether the
integer-pixel targets are what neighbours share.
"""

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np


def neighbour_correlation(points: np.ndarray, errors: np.ndarray, radius: float = 6.0) -> float:
  """Mean over x, y of corr(error_i, error_nn(i)) for matches with a neighbour within radius px."""
  d = np.linalg.norm(points[:, None] - points[None], axis=-1)
  np.fill_diagonal(d, np.inf)
  nn = d.argmin(1)
  ok = d[np.arange(len(points)), nn] < radius
  if ok.sum() < 3:
    return float("nan")
  return float(np.mean([np.corrcoef(errors[ok, c], errors[nn[ok], c])[0, 1] for c in range(2)]))


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("seq", type=Path)
  p.add_argument("--model", default="pretrained")
  p.add_argument("--pairs", default="5:6,10:11,2:5")
  args = p.parse_args(argv)
  import ddl_jax
  from ddl_jax.data import synthetic
  from ddl_jax.evaluation import describe_fns
  from ddl_jax.matching import refine_subpixel
  from ddl_jax.sequences import list_images, load_image
  from ddl_jax.sfm.keypoints import DOG_PARAMS, opencv_sift

  names = list_images(args.seq)
  describe = describe_fns(["ddl"], args.model)["ddl"]
  sift = opencv_sift(**DOG_PARAMS)

  def gray(k):
    return cv2.cvtColor(load_image(args.seq, names[k]), cv2.COLOR_RGB2GRAY)

  print(
    "| pair | dense matches | dense median error (px) | dense neighbour corr. | "
    "SIFT matches | SIFT median error (px) | SIFT neighbour corr. | same points: dense / SIFT corr. | dense sub-pixel: median error / corr. |"
  )
  print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
  for pair in args.pairs.split(","):
    i, j = (int(v) for v in pair.split(":"))
    gt, ok = synthetic.dense_correspondences(args.seq, i, j)
    kps, d1 = sift.detectAndCompute(gray(i), None)
    src = np.unique(np.rint([k.pt for k in kps]).astype(np.int32), axis=0)
    src = src[ok[src[:, 1], src[:, 0]]]
    da = np.asarray(describe(load_image(args.seq, names[i])[None]))[0]
    db = np.asarray(describe(load_image(args.seq, names[j])[None]))[0]
    out = ddl_jax.dense_match(da, db, src, cycle_threshold=3.0)
    e = np.asarray(out["points_b"], np.float64) - gt[src[:, 1], src[:, 0]]
    s = np.asarray(out["valid"]) & (np.linalg.norm(e, axis=1) < 3)
    ef = (
      refine_subpixel(da, db, src, out["points_b"]).astype(np.float64) - gt[src[:, 1], src[:, 0]]
    )[s]
    k2, d2 = sift.detectAndCompute(gray(j), None)
    mm = cv2.BFMatcher(cv2.NORM_L2, crossCheck=True).match(d1, d2)
    p1 = np.array([kps[m.queryIdx].pt for m in mm])
    p2 = np.array([k2[m.trainIdx].pt for m in mm])
    r = np.rint(p1).astype(int)
    es = p2 - (gt[r[:, 1], r[:, 0]] + (p1 - r))  # ground truth at the sub-pixel keypoint
    ss = ok[r[:, 1], r[:, 0]] & (np.linalg.norm(es, axis=1) < 3)
    # the dense matcher from the SIFT matches' sources (their pixels)
    o2 = ddl_jax.dense_match(da, db, r)
    e2 = np.asarray(o2["points_b"], np.float64) - gt[r[:, 1], r[:, 0]]
    both = ss & np.asarray(o2["valid"]) & (np.linalg.norm(e2, axis=1) < 3)
    same = f"{neighbour_correlation(p1[both], e2[both]):.2f} / {neighbour_correlation(p1[both], es[both]):.2f}"
    print(
      f"| {i}->{j} | {s.sum()} | {np.median(np.linalg.norm(e[s], axis=1)):.2f} | "
      f"{neighbour_correlation(src[s].astype(float), e[s]):.2f} | {ss.sum()} | "
      f"{np.median(np.linalg.norm(es[ss], axis=1)):.2f} | {neighbour_correlation(p1[ss], es[ss]):.2f} | {same} | "
      f"{np.median(np.linalg.norm(ef, axis=1)):.2f} / {neighbour_correlation(src[s].astype(float), ef):.2f} |"
    )


if __name__ == "__main__":
  sys.exit(main())
