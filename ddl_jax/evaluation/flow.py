"""Dense-flow matching (paper Table 3 protocol) on pairs with dense ground truth.

Synthetic depth-based flow: every `step`-th pixel with ground truth is a query
("#Features"); cycle-consistent matches (threshold 6 px) are putative; inliers are putative
matches within 10 px. Methods `ddl`, `dense_sift`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ddl_jax import metrics as M
from ddl_jax import viz
from ddl_jax.describers import describe_fns
from ddl_jax.errors import EvalError

from .common import check_methods, frame_cache, progress


def _flow_pairs(num_frames: int, gaps, num_sources: int):
  srcs = np.unique(np.linspace(0, num_frames - 1 - min(gaps), num_sources).astype(int))
  return [(int(i), int(i + g)) for i in srcs for g in gaps if i + g < num_frames]


def flow_task(
  seq_dirs,
  methods=None,
  model_spec=None,
  workdir=None,
  gaps=(1, 5, 10),
  num_sources: int = 3,
  step: int = 2,
  cycle_threshold: float = 6.0,
  inlier_threshold: float = 10.0,
  figures: int = 1,
) -> dict:
  """KITTI-style putative match ratio, precision and matching score on dense ground truth."""
  import ddl_jax
  from ddl_jax.data import synthetic
  from ddl_jax.sequences import check_frames, list_images, load_image

  methods = check_methods("flow", methods)
  fns = describe_fns(methods, model_spec)
  totals = {m: {"features": 0.0, "putative": 0.0, "inliers": 0.0} for m in methods}
  figs = []
  for sd in seq_dirs:
    sd = Path(sd)
    if not (sd / "depth").is_dir() or not (sd / "ground_truth.npz").is_file():
      raise EvalError(
        f"{sd}: the flow task needs dense ground truth (depth/ and "
        "ground_truth.npz, as written by ddl_jax.data.synthetic)"
      )
    names = list_images(sd)
    shape = check_frames(sd, names)

    def img(k, sd=sd, names=names):
      return load_image(sd, names[k], shape)

    caches = {m: frame_cache(fns[m], img, len(names), len(gaps) + 2) for m in fns}
    for i, j in progress(
      _flow_pairs(len(names), gaps, num_sources), desc=f"flow {sd.name}", unit="pair"
    ):
      gt, gt_valid = synthetic.dense_correspondences(sd, i, j)
      ys, xs = np.nonzero(gt_valid[::step, ::step])
      q = np.stack([xs * step, ys * step], -1).astype(np.int32)
      gq = gt[q[:, 1], q[:, 0]]
      for m in methods:
        out = ddl_jax.dense_match(
          caches[m].get(i), caches[m].get(j), q, cycle_threshold=cycle_threshold
        )
        pred, put = np.asarray(out["points_b"]), np.asarray(out["valid"])
        c = M.flow_match_counts(pred, put, gq, np.ones(len(q), bool), inlier_threshold)
        for k in totals[m]:
          totals[m][k] += c[k]
        if workdir is not None and len(figs) < figures * len(methods):
          h, w = gt_valid.shape
          est = np.zeros((h, w, 2), np.float32)
          ok = np.zeros((h, w), bool)
          est[q[:, 1], q[:, 0]] = pred - q
          ok[q[:, 1], q[:, 0]] = put
          if not figs:
            gflow = np.where(
              gt_valid[..., None], gt - np.stack(np.meshgrid(np.arange(w), np.arange(h)), -1), 0
            )
            mx = (
              float(np.percentile(np.linalg.norm(gflow[gt_valid], axis=-1), 99))
              if gt_valid.any()
              else 1
            )
            figs += [img(i), img(j), viz.flow_image(gflow, gt_valid, mx)]
          figs.append(viz.flow_image(est, ok, mx))
  if workdir is not None and figs:
    viz.write_png(Path(workdir) / "flow.png", np.concatenate(figs, 1))
  return {
    m: M.flow_metrics_from_counts(t) | {"features": int(t["features"])} for m, t in totals.items()
  }
