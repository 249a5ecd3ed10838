"""Systematic error of matches against synthetic ground truth: a lag toward the source, a radial pull.

  python experiments/match_lag.py --seqs DEV/heldout_seed6000,DEV/heldout_seed6003,... [--gaps 1,2,3]

For every third frame pair (i, i + gap) of each synthetic sequence, matches the learned
descriptor densely from the demo's 2-px grid of source points (`ddl_jax.dense_match`, 3-px
cycle check) and, for comparison, DoG+SIFT keypoints by mutual nearest neighbours (the demo's
SIFT baseline). For the matches within 3 px of the ground-truth target t of source p, the error
e = match - t is fitted by least squares as

    e = lag * (t - p) / |t - p|  +  radial * (p - image centre)  +  (cx, cy)

i.e. a constant shift along the motion (negative: the match falls short of the true motion,
toward the source), a pull toward (negative) or away from the image centre that grows with the
distance from it, and a constant offset. Prints one row per method, gap and sequence, then per
method and gap the mean of each coefficient over the sequences. Errors that are independent from
match to match give coefficients near zero. Use development sequences, never the evaluation seeds.

`--rim-bins 0,6,12,20,30,45` adds a table per method over all sequences and gaps, binned by the
distance (px) of the true target to the field-of-view rim (mask.png): the mean error along the true
motion of the matches within 3 px (± its standard error) and the share of matches more than 3 px off.
"""

import argparse
from pathlib import Path

import numpy as np


def fit_bias(err: np.ndarray, flow: np.ndarray, points: np.ndarray, shape) -> dict:
  """Least-squares (lag, radial, cx, cy) of errors (N, 2) against unit flow and centred position."""
  h, w = shape
  unit = flow / np.maximum(np.linalg.norm(flow, axis=1, keepdims=True), 1e-9)
  r = points - np.array([w / 2.0, h / 2.0])
  n = len(err)
  a = np.stack([unit.ravel(), r.ravel(), np.tile([1.0, 0.0], n), np.tile([0.0, 1.0], n)], 1)
  coef, *_ = np.linalg.lstsq(a, err.ravel(), rcond=None)
  res = err.ravel() - a @ coef
  se = np.sqrt(np.diag(np.linalg.inv(a.T @ a)) * res.var())
  return dict(
    n=n,
    lag=coef[0],
    lag_se=se[0],
    radial=coef[1],
    radial_se=se[1],
    cx=coef[2],
    cy=coef[3],
    rms=float(np.sqrt((err**2).sum(1).mean())),
  )


def _ddl_matches(describe, img_a, img_b, src):
  import ddl_jax

  desc = np.asarray(describe(np.stack([img_a, img_b])))
  out = ddl_jax.dense_match(desc[0], desc[1], src, cycle_threshold=3.0)
  valid = np.asarray(out["valid"])
  return src[valid].astype(np.float64), np.asarray(out["points_b"])[valid].astype(np.float64)


def _sift_matches(img_a, img_b, mask):
  from ddl_jax.sfm.keypoints import detect_dog
  from ddl_jax.sfm.sift import mutual_nn, sift_descriptors

  fa, fb = detect_dog(img_a, mask), detect_dog(img_b, mask)
  i0, i1, _ = mutual_nn(sift_descriptors(img_a, fa), sift_descriptors(img_b, fb))
  return fa["keypoints"][i0].astype(np.float64), fb["keypoints"][i1].astype(np.float64)


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--seqs", required=True, help="comma-separated synthetic sequence folders")
  p.add_argument("--model", default="pretrained")
  p.add_argument("--gaps", default="1,2,3")
  p.add_argument("--methods", default="ddl,sift")
  p.add_argument(
    "--rim-bins",
    default="",
    help="comma-separated lower edges (px from the FOV rim), e.g. 0,6,12,20,30,45",
  )
  args = p.parse_args(argv)
  from ddl_jax.data import synthetic
  from ddl_jax.data.pairs import rim_distance
  from ddl_jax.evaluation import describe_fns
  from ddl_jax.sequences import list_images, load_image, load_mask
  from ddl_jax.sfm.keypoints import grid_keypoints

  methods = args.methods.split(",")
  if set(methods) - {"ddl", "sift"}:
    raise SystemExit(f"--methods: ddl and/or sift, got {args.methods}")
  gaps = [int(g) for g in args.gaps.split(",")]
  describe = describe_fns(["ddl"], args.model)["ddl"] if "ddl" in methods else None
  print(
    "| method | gap | sequence | matches | lag (px) | radial (px per 100 px) | offset x, y (px) | rms error (px) |\n"
    "|---|---:|---|---:|---:|---:|---:|---:|"
  )
  fits = {}
  rim_edges = [float(b) for b in args.rim_bins.split(",")] if args.rim_bins else []
  rim = {}  # method -> lower edge -> [n within 3 px, sum along, sum along^2, n all, n > 3 px]
  for seq in (Path(s) for s in args.seqs.split(",")):
    names = list_images(seq)
    shape = load_image(seq, names[0]).shape[:2]
    mask = load_mask(seq, shape, margin=3)
    grid = np.rint(grid_keypoints(mask, 2)).astype(np.int32)
    rim_dist = rim_distance(load_mask(seq, shape))
    for m in methods:
      for gap in gaps:
        errs, flows, pts = [], [], []
        for i in range(0, len(names) - gap, 3):
          img_a, img_b = load_image(seq, names[i]), load_image(seq, names[i + gap])
          p0, p1 = (
            _ddl_matches(describe, img_a, img_b, grid)
            if m == "ddl"
            else _sift_matches(img_a, img_b, mask)
          )
          target, has_truth = synthetic.dense_correspondences(seq, i, i + gap)
          q = np.rint(p0).astype(np.int64)
          known = has_truth[q[:, 1], q[:, 0]]
          p0, p1, q = p0[known], p1[known], q[known]
          t = target[q[:, 1], q[:, 0]] + (
            p0 - q
          )  # sub-pixel SIFT sources: the flow is locally constant
          e = p1 - t
          ok = np.linalg.norm(e, axis=1) < 3.0
          errs.append(e[ok]), flows.append((t - p0)[ok]), pts.append(p0[ok])
          if rim_edges:
            unit = (t - p0) / np.maximum(np.linalg.norm(t - p0, axis=1, keepdims=True), 1e-9)
            tq = np.clip(np.rint(t).astype(np.int64), 0, [shape[1] - 1, shape[0] - 1])
            _rim_accumulate(
              rim.setdefault(m, {}), rim_edges, rim_dist[tq[:, 1], tq[:, 0]], (e * unit).sum(1), ok
            )
        f = fit_bias(np.concatenate(errs), np.concatenate(flows), np.concatenate(pts), shape)
        fits.setdefault((m, gap), []).append(f)
        print(
          f"| {m} | {gap} | {seq.name} | {f['n']} | {f['lag']:+.3f} ± {f['lag_se']:.3f} | "
          f"{100 * f['radial']:+.2f} ± {100 * f['radial_se']:.2f} | {f['cx']:+.3f}, {f['cy']:+.3f} | "
          f"{f['rms']:.3f} |",
          flush=True,
        )
  print(
    "\n| method | gap | sequences | lag, mean (range) | radial per 100 px, mean (range) |\n|---|---:|---:|---:|---:|"
  )
  for (m, gap), fs in fits.items():
    lag = np.array([f["lag"] for f in fs])
    rad = 100 * np.array([f["radial"] for f in fs])
    print(
      f"| {m} | {gap} | {len(fs)} | {lag.mean():+.3f} ({lag.min():+.3f} .. {lag.max():+.3f}) | "
      f"{rad.mean():+.2f} ({rad.min():+.2f} .. {rad.max():+.2f}) |"
    )
  if rim_edges:
    print(
      "\n| method | distance of the true target to the rim (px) | matches within 3 px | error along the motion "
      "(px; negative: short of it) | share > 3 px off |\n|---|---|---:|---:|---:|"
    )
    for m, bins in rim.items():
      for k, (lo, (n, s1, s2, n_all, n_bad)) in enumerate(sorted(bins.items())):
        hi = rim_edges[k + 1] if k + 1 < len(rim_edges) else None
        mean = s1 / max(n, 1)
        se = np.sqrt(max(s2 / max(n, 1) - mean**2, 0.0) / max(n, 1))
        print(
          f"| {m} | {lo:g}-{'' if hi is None else f'{hi:g}'} | {n} | {mean:+.3f} ± {se:.3f} | "
          f"{n_bad / max(n_all, 1):.2f} |"
        )


def _rim_accumulate(
  acc: dict, edges: list, dist: np.ndarray, along: np.ndarray, ok: np.ndarray
) -> None:
  """Add one pair's matches to the per-bin sums (bins: [edge_k, edge_k+1), the last one open)."""
  for k, lo in enumerate(edges):
    hi = edges[k + 1] if k + 1 < len(edges) else np.inf
    inb = (dist >= lo) & (dist < hi)
    r = acc.setdefault(lo, [0, 0.0, 0.0, 0, 0])
    s = inb & ok
    r[0] += int(s.sum())
    r[1] += float(along[s].sum())
    r[2] += float((along[s] ** 2).sum())
    r[3] += int(inb.sum())
    r[4] += int((inb & ~ok).sum())


if __name__ == "__main__":
  main()
