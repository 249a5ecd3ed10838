"""PCK (paper Table 1 protocol) of dense descriptors and the SIFT baselines.

All frame pairs within an interval (default 20) of sequences with a reconstruction
(SEQ/sparse/0: a COLMAP model, or the exact one of a synthetic sequence); for each
ground-truth correspondence of the reconstruction, the source point is matched into the
target and PCK@5/10/20 is the fraction of matches within 5/10/20 px of the projected ground
truth. Methods: `ddl` (arg-max of the dense heatmap, as the authors' accuracy metric),
`dense_sift` (the same with dense SIFT descriptor maps), `sift` (upright SIFT descriptors
at the source points matched by mutual nearest neighbour to DoG+SIFT keypoints of the
target; a point without a mutual match counts as wrong).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ddl_jax import metrics as M
from ddl_jax import viz
from ddl_jax.describers import describe_fns
from ddl_jax.errors import EvalError

from .common import check_methods, frame_cache, progress


def _check_reconstruction(seq_dir) -> None:
  """EvalError unless SEQ/sparse/0 is there (a missing SEQ is load_sequence's error)."""
  seq = Path(seq_dir)
  if seq.is_dir() and not (seq / "sparse" / "0").is_dir():
    raise EvalError(
      f"{seq}: PCK needs a reconstruction (sparse/0) or ground truth: its true "
      "correspondences are the 3D points of SEQ/sparse/0 (a COLMAP model, or the exact one of "
      f"a synthetic sequence), and {seq / 'sparse' / '0'} does not exist"
    )


def _pck_pairs(seq, interval: int, max_pairs: int | None, max_points: int | None, seed: int):
  from ddl_jax.data.pairs import build_pair_list, common_points

  pairs = build_pair_list(seq, (1, interval))
  rng = np.random.default_rng(seed)
  if max_pairs and len(pairs) > max_pairs:
    pairs = pairs[np.sort(rng.choice(len(pairs), max_pairs, replace=False))]
  out = []
  for _, i, j, _ in pairs:
    xi, xj, _ = common_points(seq, int(i), int(j))
    if max_points and len(xi) > max_points:
      keep = np.sort(rng.choice(len(xi), max_points, replace=False))
      xi, xj = xi[keep], xj[keep]
    out.append((int(i), int(j), np.rint(xi).astype(np.int32), xj))
  return out


def _sift_predictions(img_src, img_tgt, mask, points_src):
  """Upright SIFT at the source points -> MNN to DoG+SIFT keypoints of the target.

  Returns `(N, 2)` predicted target locations (NaN where no mutual match).
  """
  from ddl_jax.sfm.keypoints import detect_dog
  from ddl_jax.sfm.sift import mutual_nn, sift_descriptors

  tgt = detect_dog(img_tgt, mask)
  src_dog = detect_dog(img_src, mask)
  size = float(np.median(src_dog["size"])) if len(src_dog["size"]) else 4.0
  n = len(points_src)
  pred = np.full((n, 2), np.nan)
  if len(tgt["keypoints"]) == 0 or n == 0:
    return pred
  up = dict(
    keypoints=points_src.astype(np.float32),
    size=np.full(n, size, np.float32),
    angle=np.zeros(n, np.float32),
    response=np.ones(n, np.float32),
    octave=np.zeros(n, np.int32),
  )
  tgt_up = dict(tgt, angle=np.zeros(len(tgt["keypoints"]), np.float32))
  d0 = sift_descriptors(img_src, up)
  d1 = sift_descriptors(img_tgt, tgt_up)
  i0, i1, _ = mutual_nn(d0, d1)
  pred[i0] = tgt["keypoints"][i1]
  return pred


def pck_task(
  seq_dirs,
  methods=None,
  model_spec=None,
  workdir=None,
  interval: int = 20,
  max_pairs: int | None = 100,
  max_points: int | None = 500,
  downsample: int = 1,
  thresholds=M.DEFAULT_PCK_THRESHOLDS,
  seed: int = 0,
  figures: int = 3,
) -> dict:
  """PCK of each method over all pairs within `interval` frames of each sequence."""
  import ddl_jax
  from ddl_jax.data.colmap import ProcessingConfig, load_sequence

  methods = check_methods("pck", methods)
  fns = describe_fns(methods, model_spec)
  counts = {m: [np.zeros(len(thresholds)), 0.0] for m in methods}
  fig_rows = []
  for sd in seq_dirs:
    _check_reconstruction(sd)
    seq = load_sequence(sd, ProcessingConfig(downsample=downsample, stride=None))
    pairs = _pck_pairs(seq, interval, max_pairs, max_points, seed)
    if not pairs:
      raise EvalError(f"{sd}: no frame pair within {interval} frames shares a 3D point")
    caches = {m: frame_cache(fns[m], seq.image, seq.num_frames, interval + 2) for m in fns}
    for i, j, ps, xt in progress(pairs, desc=f"pck {Path(sd).name}", unit="pair"):
      for m in methods:
        if m == "sift":
          pred = _sift_predictions(seq.image(i), seq.image(j), seq.mask.astype(bool), ps)
          ok = np.isfinite(pred[:, 0])
          c, n = M.pck_counts(np.where(ok[:, None], pred, 1e9), xt, None, thresholds)
        else:
          out = ddl_jax.dense_match(caches[m].get(i), caches[m].get(j), ps)
          pred = np.asarray(out["points_b"])
          c, n = M.pck_counts(pred, xt, None, thresholds)
          if m == "ddl" and workdir is not None and not fig_rows and len(ps):
            d = np.linalg.norm(pred - xt, axis=-1)
            colors = np.where((d < 5)[:, None], [[0, 255, 0]], [[255, 0, 0]])
            viz.write_png(
              Path(workdir) / "matches.png",
              viz.match_image(seq.image(i), seq.image(j), ps, pred, colors=colors),
            )
          if m == "ddl" and len(fig_rows) < figures and workdir is not None and len(ps):
            k = len(ps) // 2
            heat = np.einsum("c,hwc->hw", caches[m].get(i)[ps[k, 1], ps[k, 0]], caches[m].get(j))
            fig_rows.append(viz.heatmap_panel(seq.image(i), seq.image(j), ps[k], xt[k], heat))
        counts[m][0] += np.asarray(c)
        counts[m][1] += float(n)
  if workdir is not None and fig_rows:
    viz.write_png(Path(workdir) / "heatmaps.png", np.concatenate(fig_rows, 0))
  return {
    m: {f"pck@{t:g}": float(c[k] / n) if n else float("nan") for k, t in enumerate(thresholds)}
    | {"correspondences": int(n)}
    for m, (c, n) in counts.items()
  }
