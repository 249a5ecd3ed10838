"""The paper's three kinds of evaluation, for any model and the SIFT baselines.

* `pck_task`: Table 1 protocol. All frame pairs within an interval (default 20) of
  sequences with a COLMAP reconstruction; for each ground-truth correspondence of the
  reconstruction, the source point is matched into the target and PCK@5/10/20 is the
  fraction of matches within 5/10/20 px of the projected ground truth.
  Methods: `ddl` (arg-max of the dense heatmap, as the authors' accuracy metric),
  `dense_sift` (the same with dense SIFT descriptor maps), `sift` (upright SIFT
  descriptors at the source points matched by mutual nearest neighbour to DoG+SIFT
  keypoints of the target; a point without a mutual match counts as wrong).
* `flow_task`: Table 3 protocol on pairs with dense ground truth (synthetic depth-based
  flow): every `flow_step`-th pixel with ground truth is a query ("#Features");
  cycle-consistent matches (threshold 6 px) are putative; inliers are putative
  matches within 10 px. Methods `ddl`, `dense_sift`.
* `sfm_task`: Tables 2/4: dense matches of DoG keypoints into COLMAP
  (`ddl_jax.sfm.run_sfm`), next to DoG+SIFT+MNN (`sift`) and COLMAP's own SIFT
  (`colmap_sift`) through the same mapper.

Every task returns `{method: {metric: value}}` and writes figures into its work dir.
"""

from __future__ import annotations

import collections
import hashlib
import json
from pathlib import Path
from typing import Callable

import numpy as np

from ddl_jax import metrics as M
from ddl_jax import viz

TASK_METHODS = {
  "pck": ("ddl", "sift", "dense_sift"),
  "flow": ("ddl", "dense_sift"),
  "sfm": ("ddl", "sift", "colmap_sift"),
}
RESULTS_VERSION = 1


class EvalError(ValueError):
  """Bad evaluation input (missing sequence, no ground truth, unknown method)."""


# ----------------------------------------------------------------------------- models


def load_any_model(spec: str):
  """`(model, variables)` from `"pretrained"`, an original `.pt`, a `NAME.msgpack` (with its
  `NAME.json`, as `ddl_jax.pretrained.save_pretrained` writes), a model dir or a training workdir.

  A training workdir gives its best checkpoint (by validation PCK@5), or the latest when
  there is none; `WORKDIR@STEP` picks a step.
  """
  from ddl_jax.convert import load_model, load_torch_checkpoint

  step = None
  if isinstance(spec, str) and "@" in spec and spec.rsplit("@", 1)[1].isdigit():
    spec, step = spec.rsplit("@", 1)[0], int(spec.rsplit("@", 1)[1])  # WORKDIR@STEP
  if spec == "pretrained":
    from ddl_jax.pretrained import load_pretrained

    return load_pretrained()
  p = Path(spec).expanduser()
  if not p.exists():
    raise EvalError(
      f"model {spec!r}: no such file or directory (use 'pretrained', a .pt "
      "checkpoint of the original code, a converted model dir or a training workdir)"
    )
  if p.is_file() and p.suffix == ".msgpack":  # NAME.msgpack + NAME.json (save_pretrained)
    from ddl_jax.pretrained import load_pretrained

    try:
      return load_pretrained(p.stem, p.parent)
    except FileNotFoundError as e:
      raise EvalError(f"model {spec!r}: {e}") from None
  if p.is_file():
    return load_torch_checkpoint(p)
  if (p / "model_config.json").is_file():
    return load_model(p)
  from ddl_jax.train import load_checkpoint_variables

  if step is not None:
    return load_checkpoint_variables(p, step=step)
  return load_checkpoint_variables(p, best=(p / "checkpoints_best").is_dir())


def weights_digest(variables) -> str:
  """Short SHA-1 of a model's variables (names, shapes, dtypes and values).

  Names a model's weights in the SfM stage stamps, so that re-running a pipeline after the
  weights behind a name (e.g. `pretrained` or a workdir) changed recomputes the matches
  instead of reusing the old ones.
  """
  import jax

  h = hashlib.sha1()
  leaves = jax.tree_util.tree_flatten_with_path(variables)[0]
  for path, leaf in sorted(leaves, key=lambda kv: jax.tree_util.keystr(kv[0])):
    a = np.ascontiguousarray(np.asarray(leaf))
    h.update(f"{jax.tree_util.keystr(path)}:{a.dtype}:{a.shape};".encode())
    h.update(a.tobytes())
  return h.hexdigest()[:16]


class DescriptorCache:
  """Descriptors of a sequence's frames, computed once each, least recently used first out."""

  def __init__(self, describe_fn: Callable, image_fn: Callable[[int], np.ndarray], size: int = 24):
    self.describe_fn, self.image_fn, self.size = describe_fn, image_fn, size
    self._d: collections.OrderedDict = collections.OrderedDict()

  def __call__(self, k: int) -> np.ndarray:
    if k in self._d:
      self._d.move_to_end(k)
      return self._d[k]
    desc = np.asarray(self.describe_fn(self.image_fn(k)[None]))[0]
    self._d[k] = desc
    if len(self._d) > self.size:
      self._d.popitem(last=False)
    return desc


def describe_fns(methods, model_spec, batch_size: int = 4, shift_average: bool = False) -> dict:
  """Dense `describe_fn` per dense method name (`ddl`, `dense_sift`).

  `model_spec` is anything `load_any_model` takes, or a callable
  `describe_fn(images (B,H,W,3) uint8) -> (B,H,W,C)` used as the `ddl` descriptor.
  A loaded model's function carries `descriptor_tag` = `"SPEC#<weights_digest>"`
  (+ `"+shift_average"` with `shift_average=True`: `ddl_jax.describe`'s 1-px shift
  average, for a loaded model only). `"SPEC_A+SPEC_B+..."` is an ensemble: the models'
  descriptors concatenated, each divided by sqrt(#models), so a match's response is the mean
  of the models' cosine responses (`C` = the sum of the models' descriptor lengths).
  """
  fns = {}
  if "ddl" in methods and callable(model_spec):  # a user's own describe_fn
    if shift_average:
      raise EvalError("shift_average applies to a loaded model, not to a describe_fn callable")
    fns["ddl"] = model_spec
  elif "ddl" in methods and isinstance(model_spec, str) and "+" in model_spec:
    if not all(model_spec.split("+")):
      raise EvalError(f"model {model_spec!r}: an ensemble is 'SPEC_A+SPEC_B', with no empty part")
    fns["ddl"] = _ensemble_describe_fn(
      [describe_fns(["ddl"], s, batch_size, shift_average)["ddl"] for s in model_spec.split("+")]
    )
  elif "ddl" in methods:
    import ddl_jax

    model, variables = load_any_model(model_spec or "pretrained")

    def ddl_describe(imgs):
      return ddl_jax.describe(
        model, variables, imgs, batch_size=batch_size, shift_average=shift_average
      )

    ddl_describe.descriptor_tag = f"{model_spec or 'pretrained'}#{weights_digest(variables)}" + (
      "+shift_average" if shift_average else ""
    )
    fns["ddl"] = ddl_describe
  if "dense_sift" in methods:
    from ddl_jax.sfm.sift import dense_sift_describe_fn

    fns["dense_sift"] = dense_sift_describe_fn()
  return fns


def _ensemble_describe_fn(parts: list):
  """describe_fn concatenating unit descriptors of `parts` / sqrt(len(parts)): (B,H,W,sum C)."""
  scale = 1.0 / np.sqrt(len(parts))

  def ensemble_describe(imgs):
    return np.concatenate([np.asarray(f(imgs), np.float32) for f in parts], axis=-1) * scale

  ensemble_describe.descriptor_tag = "+".join(f.descriptor_tag for f in parts)
  return ensemble_describe


def _check_methods(task: str, methods) -> tuple[str, ...]:
  methods = tuple(methods) if methods else TASK_METHODS[task]
  bad = [m for m in methods if m not in TASK_METHODS[task]]
  if bad:
    raise EvalError(
      f"methods {bad} do not apply to task {task!r}; choose from {TASK_METHODS[task]}"
    )
  return methods


def _progress(it, **kw):
  from tqdm import tqdm

  return tqdm(it, **kw)


# ----------------------------------------------------------------------------- PCK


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

  methods = _check_methods("pck", methods)
  fns = describe_fns(methods, model_spec)
  counts = {m: [np.zeros(len(thresholds)), 0.0] for m in methods}
  fig_rows = []
  for sd in seq_dirs:
    seq = load_sequence(sd, ProcessingConfig(downsample=downsample, stride=None))
    pairs = _pck_pairs(seq, interval, max_pairs, max_points, seed)
    if not pairs:
      raise EvalError(f"{sd}: no frame pair within {interval} frames shares a 3D point")
    caches = {m: DescriptorCache(fns[m], seq.image, size=interval + 2) for m in fns}
    for i, j, ps, xt in _progress(pairs, desc=f"pck {Path(sd).name}", unit="pair"):
      for m in methods:
        if m == "sift":
          pred = _sift_predictions(seq.image(i), seq.image(j), seq.mask.astype(bool), ps)
          ok = np.isfinite(pred[:, 0])
          c, n = M.pck_counts(np.where(ok[:, None], pred, 1e9), xt, None, thresholds)
        else:
          out = ddl_jax.dense_match(caches[m](i), caches[m](j), ps)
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
            heat = np.einsum("c,hwc->hw", caches[m](i)[ps[k, 1], ps[k, 0]], caches[m](j))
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


# ----------------------------------------------------------------------------- flow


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
  from ddl_jax.sfm.common import list_images, load_image

  methods = _check_methods("flow", methods)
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

    def img(k, sd=sd, names=names):
      return load_image(sd, names[k])

    caches = {m: DescriptorCache(fns[m], img, size=len(gaps) + 2) for m in fns}
    for i, j in _progress(
      _flow_pairs(len(names), gaps, num_sources), desc=f"flow {sd.name}", unit="pair"
    ):
      gt, gt_valid = synthetic.dense_correspondences(sd, i, j)
      ys, xs = np.nonzero(gt_valid[::step, ::step])
      q = np.stack([xs * step, ys * step], -1).astype(np.int32)
      gq = gt[q[:, 1], q[:, 0]]
      for m in methods:
        out = ddl_jax.dense_match(caches[m](i), caches[m](j), q, cycle_threshold=cycle_threshold)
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


# ----------------------------------------------------------------------------- SfM

#: COLMAP's default sequential-matching overlap (SequentialPairingOptions.overlap)
COLMAP_SEQUENTIAL_OVERLAP = 10


def sfm_task(
  seq_dirs,
  methods=None,
  model_spec=None,
  workdir=None,
  window: int = 30,
  cycle_threshold: float = 3.0,
  seed: int = 0,
  num_threads: int = 2,
  keypoints: str = "dog",
  grid_step: int = 4,
  colmap_preset: str = "paper_dog",
  max_keypoints: int = 0,
  subpixel: bool = False,
  threshold_scale="auto",
  ddl_window: int = 0,
  mapper: str = "incremental",
  bidirectional: bool = False,
  mapping_retries: int = 2,
) -> dict:
  """Registered views, sparse points, track lengths (and pose error with ground truth).

  `rotation_error_deg` is the mean camera rotation error after aligning the estimated
  rotations to the ground truth with the best global rotation (robust for the nearly
  straight trajectories of endoscopy, where aligning camera centres alone leaves the roll
  undetermined); `rotation_error_deg_centre_aligned` is the error after the similarity
  (Umeyama) alignment of camera centres, which also gives `translation_error`.
  `colmap_preset="paper_dog"` runs COLMAP's SIFT with the paper's DoG settings (its
  defaults find almost no features on texture-scarce frames); `"default"` for COLMAP's.
  `max_keypoints` (> 0) keeps the strongest DoG keypoints per frame (all methods).
  `subpixel` refines the learned descriptor's dense targets to sub-pixel precision;
  `ddl_window` (> 0) is the learned descriptor's own pair window (0: `window`), since
  the best window differs between methods (its wide-baseline matches are the weaker);
  `threshold_scale` sets COLMAP's pixel thresholds for ddl, sift and dense_sift ("auto":
  scaled to the image size, "colmap": COLMAP's defaults; `ddl_jax.sfm.pixel_thresholds`);
  `colmap_sift` is COLMAP's own pipeline as a COLMAP user runs it:
  COLMAP's pixel thresholds and a sequential overlap of at least COLMAP's default (10).
  `mapper`: "incremental" (COLMAP's incremental mapper) or "global" (COLMAP's global SfM,
  GLOMAP), for every method.
  `bidirectional` (ddl only) matches each pair in both directions (sources in either frame),
  so the dense targets' errors do not all point the same way along time.
  `mapping_retries`: when COLMAP's mapper makes no model, it runs again with seed+1, ... (at
  most that many times, every method; `ddl_jax.sfm.run_mapping`); `mapping_attempts` counts
  the mapper runs (1 per sequence when the first seed made a model).
  """
  from ddl_jax.sfm.pipeline import run_sfm

  methods = _check_methods("sfm", methods)
  if workdir is None:
    raise EvalError("the sfm task needs a workdir")
  if ddl_window < 0:
    raise EvalError(f"sfm.ddl_window must be >= 0 (0: sfm.window), got {ddl_window}")
  from ddl_jax.sfm.mapping import MAPPERS

  if mapper not in MAPPERS:
    raise EvalError(f"sfm.mapper must be one of {MAPPERS}, got {mapper!r}")
  if int(mapping_retries) != mapping_retries or mapping_retries < 0:
    raise EvalError(f"sfm.mapping_retries must be an integer >= 0, got {mapping_retries!r}")
  fns = describe_fns([m for m in methods if m == "ddl"], model_spec)
  per_seq = collections.defaultdict(list)
  for sd in seq_dirs:
    for m in methods:
      out = Path(workdir) / "sfm" / Path(sd).name / m
      kw = dict(
        window=window,
        seed=seed,
        num_threads=num_threads,
        max_keypoints=int(max_keypoints) or None,
        threshold_scale=threshold_scale,
        mapper=mapper,
        mapping_retries=int(mapping_retries),
      )
      if m == "ddl":
        kw["window"] = int(ddl_window) or window
        st = run_sfm(
          sd,
          out,
          method="dense",
          describe_fn=fns["ddl"],
          keypoints=keypoints,
          grid_step=grid_step,
          cycle_threshold=cycle_threshold,
          subpixel=subpixel,
          bidirectional=bool(bidirectional),
          descriptor_tag=getattr(fns["ddl"], "descriptor_tag", None)
          or getattr(model_spec, "__qualname__", str(model_spec)),
          **kw,
        )
      else:
        if m == "colmap_sift":  # COLMAP's own pipeline: its pixel thresholds, >= its overlap
          kw.update(window=max(window, COLMAP_SEQUENTIAL_OVERLAP), threshold_scale="colmap")
        st = run_sfm(sd, out, method=m, colmap_preset=colmap_preset, **kw)
      st = dict(
        st,
        rotation_error_deg=st.get("rotation_error_deg_rotation_aligned"),
        rotation_error_deg_centre_aligned=st.get("rotation_error_deg"),
      )
      per_seq[m].append(st)
  keys = (
    "registered",
    "total",
    "points",
    "track_length",
    "distinct_images_per_track",
    "rotation_error_deg",
    "rotation_error_deg_centre_aligned",
    "translation_error",
    "mapping_attempts",
  )
  res = {}
  for m, stats in per_seq.items():
    if len(stats) == 1:
      res[m] = {k: stats[0][k] for k in keys if k in stats[0] and stats[0][k] is not None}
    else:  # sums of counts, means of averages over sequences
      res[m] = {
        k: (
          float(np.sum([s[k] for s in stats]))
          if k in ("registered", "total", "points", "mapping_attempts")
          else float(np.mean([s[k] for s in stats]))
        )
        for k in keys
        if all(k in s and s[k] is not None for s in stats)
      }
  return res


TASKS = {"pck": pck_task, "flow": flow_task, "sfm": sfm_task}


# ----------------------------------------------------------------------------- reports

_LABELS = {
  "pck@5": "PCK@5",
  "pck@10": "PCK@10",
  "pck@20": "PCK@20",
  "putative_match_ratio": "Putative match ratio",
  "precision": "Precision",
  "matching_score": "Matching score",
  "registered": "Registered views",
  "total": "Frames",
  "points": "Sparse points",
  "track_length": "Mean track length",
  "distinct_images_per_track": "Distinct images / track",
  "rotation_error_deg": "Rotation error (deg)",
  "rotation_error_deg_centre_aligned": "Rotation error, centre-aligned (deg)",
  "translation_error": "Translation error",
  "correspondences": "Correspondences",
  "features": "#Features",
  "mapping_attempts": "Mapper runs (> 1: retried, no model)",
}
_PERCENT = {"pck@5", "pck@10", "pck@20", "putative_match_ratio", "precision", "matching_score"}


def markdown_table(task: str, results: dict) -> str:
  """Methods as columns, metrics as rows (percentages for ratios), as in the paper."""
  methods = list(results)
  metrics = [k for k in _LABELS if any(k in results[m] for m in methods)]
  lines = [f"| {task} | " + " | ".join(methods) + " |", "|---|" + "---:|" * len(methods)]
  for k in metrics:
    cells = []
    for m in methods:
      v = results[m].get(k)
      if v is None or (isinstance(v, float) and not np.isfinite(v)):
        cells.append("-")
      elif k in _PERCENT:
        cells.append(f"{100 * v:.1f}")
      elif isinstance(v, float) and not float(v).is_integer():
        cells.append(f"{v:.2f}")
      else:
        cells.append(f"{int(v)}")
    label = _LABELS[k] + (" (%)" if k in _PERCENT else "")
    lines.append(f"| {label} | " + " | ".join(cells) + " |")
  return "\n".join(lines) + "\n"


def write_results(workdir, task: str, results: dict, extra: dict | None = None) -> Path:
  """`WORKDIR/results.json` (`{"task", "methods", "format_version"}`) and `results.md`."""
  workdir = Path(workdir)
  workdir.mkdir(parents=True, exist_ok=True)
  payload = {"task": task, "methods": results, "format_version": RESULTS_VERSION, **(extra or {})}
  tmp = workdir / ".results.json.tmp"
  tmp.write_text(json.dumps(payload, indent=2, default=float))
  tmp.replace(workdir / "results.json")
  (workdir / "results.md").write_text(markdown_table(task, results))
  return workdir / "results.json"
