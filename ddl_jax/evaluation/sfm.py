"""SfM (paper Tables 2/4): dense matches into COLMAP next to SIFT baselines, same mapper.

Methods: `ddl` (the learned descriptor's dense matches, `ddl_jax.sfm.run_sfm` method
'dense'), `sift` (DoG + SIFT + mutual nearest neighbour) and `colmap_sift` (COLMAP's own
SIFT pipeline). The options are the eval config's `sfm` keys (`sfm_options`), turned into
one `ddl_jax.sfm.SfMConf` per method by `method_conf`.
"""

from __future__ import annotations

import collections
from pathlib import Path

import numpy as np

from ddl_jax.describers import describe_fns
from ddl_jax.errors import ConfigError, EvalError
from ddl_jax.sfm.conf import MAPPERS, SfMConf

from .common import check_methods

#: COLMAP's default sequential-matching overlap (SequentialPairingOptions.overlap)
COLMAP_SEQUENTIAL_OVERLAP = 10
#: eval method -> run_sfm method
RUN_SFM_METHOD = {"ddl": "dense", "sift": "sift", "colmap_sift": "colmap_sift"}
#: the eval options every method takes; the learned descriptor's own; the SIFT baselines' own
_COMMON = ("window", "num_threads", "max_keypoints", "threshold_scale", "mapper", "mapping_retries")
_DENSE = (
  "keypoints",
  "grid_step",
  "cycle_threshold",
  "subpixel",
  "bidirectional",
  "keyframes",
  "keyframe_motion",
  "refine",
  "matcher",
  "precision",
  "window_falloff",
  "saturation",
)
_SIFT = ("colmap_preset",)


def sfm_options(name: str = "video") -> dict:
  """The eval config's `sfm` options for the named conf (`ddl_jax.sfm.CONFS`).

  `window` is the SIFT baselines' pair window, `ddl_window` (> 0) the learned descriptor's
  own when it differs; `keypoints`, `grid_step`, `cycle_threshold`, `subpixel`,
  `bidirectional`, `keyframes`, `keyframe_motion`, `refine` (featuremetric keypoint
  adjustment, `ddl_jax.sfm.refine`), `matcher` ('fast' or 'exhaustive'), `precision`
  (of the matching products), `window_falloff` and `saturation` (`MatchConf`) apply to the
  learned descriptor; `max_keypoints` 0 is all
  of them.
  """
  dense, sift = SfMConf.named(name, "dense").flat(), SfMConf.named(name, "sift").flat()
  return dict(
    window=sift["window"],
    cycle_threshold=dense["cycle_threshold"],
    num_threads=dense["num_threads"],
    keypoints=dense["keypoints"],
    grid_step=dense["grid_step"],
    colmap_preset=sift["colmap_preset"],
    max_keypoints=dense["max_keypoints"] or 0,
    subpixel=dense["subpixel"],
    threshold_scale=dense["threshold_scale"],
    ddl_window=0 if dense["window"] == sift["window"] else dense["window"],
    bidirectional=dense["bidirectional"],
    keyframes=dense["keyframes"],
    keyframe_motion=dense["keyframe_motion"],
    refine=dense["refine"],
    matcher=dense["matcher"],
    precision=dense["precision"],
    window_falloff=dense["window_falloff"],
    saturation=dense["saturation"],
    mapper=dense["mapper"],
    mapping_retries=dense["mapping_retries"],
  )


def _number_or_name(v):
  """threshold_scale from a config flag: '0.5' -> 0.5, 'auto' stays."""
  if isinstance(v, str):
    try:
      return float(v)
    except ValueError:
      return v
  return v


def method_conf(options: dict, method: str, seed: int = 0) -> SfMConf:
  """`SfMConf` of eval method `method` ('ddl', 'sift', 'colmap_sift') from the eval options
  (`sfm_options` keys, all given), on the paper conf.

  `ddl` gets `ddl_window` (when > 0) as its window; `colmap_sift` is COLMAP's own pipeline as
  a COLMAP user runs it: COLMAP's pixel thresholds and a sequential overlap of at least
  COLMAP's default (10), retried (`mapping_retries`) only when it makes no model at all.
  """
  keys = _COMMON + (_DENSE if method == "ddl" else _SIFT)
  flat = {k: options[k] for k in keys}
  flat["seed"] = seed
  flat["max_keypoints"] = int(flat["max_keypoints"]) or None
  flat["threshold_scale"] = _number_or_name(flat["threshold_scale"])
  flat["mapping_retries"] = int(flat["mapping_retries"])
  if method == "ddl":
    flat["window"] = int(options["ddl_window"]) or flat["window"]
    flat["bidirectional"] = bool(flat["bidirectional"])
    flat["keyframes"] = bool(flat["keyframes"])
    flat["refine"] = bool(flat["refine"])
    flat["keyframe_motion"] = float(flat["keyframe_motion"])
    flat["window_falloff"] = float(flat["window_falloff"])
    flat["saturation"] = int(flat["saturation"])
  if method == "colmap_sift":  # (retried only when it makes no model, as before)
    flat.update(
      window=max(flat["window"], COLMAP_SEQUENTIAL_OVERLAP), threshold_scale="colmap", retry_below=0
    )
  try:
    return SfMConf.from_flat(flat, base=SfMConf.paper())
  except ConfigError as e:
    raise EvalError(f"config.sfm: {e}") from None


def _check_options(options: dict) -> dict:
  bad = sorted(set(options) - set(sfm_options()))
  if bad:
    raise EvalError(f"unknown sfm option(s) {bad}; known: {sorted(sfm_options())}")
  options = {**sfm_options(), **options}
  ddl_window, mapper, retries = (options[k] for k in ("ddl_window", "mapper", "mapping_retries"))
  if ddl_window < 0:
    raise EvalError(f"sfm.ddl_window must be >= 0 (0: sfm.window), got {ddl_window}")
  if mapper not in MAPPERS:
    raise EvalError(f"sfm.mapper must be one of {MAPPERS}, got {mapper!r}")
  if int(retries) != retries or retries < 0:
    raise EvalError(f"sfm.mapping_retries must be an integer >= 0, got {retries!r}")
  return options


_KEYS = (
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
_SUMS = ("registered", "total", "points", "mapping_attempts")


def sfm_task(
  seq_dirs,
  methods=None,
  model_spec=None,
  workdir=None,
  seed: int = 0,
  verbose: bool = False,
  **options,
) -> dict:
  """Registered views, sparse points, track lengths (and pose error with ground truth).

  `options`: the eval config's `sfm` keys (`sfm_options()`, the video conf, for those
  not given). Each method's run goes to WORKDIR/sfm/SEQ/METHOD (COLMAP's output in its
  colmap.log unless `verbose`). `rotation_error_deg` is the mean camera rotation error after
  aligning the estimated rotations to the ground truth with the best global rotation
  (robust for the nearly straight trajectories of endoscopy, where aligning camera centres
  alone leaves the roll undetermined); `rotation_error_deg_centre_aligned` is the error
  after the similarity (Umeyama) alignment of camera centres, which also gives
  `translation_error`. `mapping_attempts` counts the mapper runs (1 per sequence when the
  first seed made a model; `mapping_retries` more at most, with seed+1, ...).
  """
  from ddl_jax.sfm.pipeline import run_sfm

  methods = check_methods("sfm", methods)
  if workdir is None:
    raise EvalError("the sfm task needs a workdir")
  options = _check_options(options)
  confs = {m: method_conf(options, m, seed) for m in methods}
  fns = describe_fns([m for m in methods if m == "ddl"], model_spec)
  per_seq = collections.defaultdict(list)
  for sd in seq_dirs:
    for m in methods:
      out = Path(workdir) / "sfm" / Path(sd).name / m
      tag = None
      if m == "ddl":
        tag = getattr(fns["ddl"], "descriptor_tag", None) or getattr(
          model_spec, "__qualname__", str(model_spec)
        )
      st = run_sfm(
        sd,
        out,
        method=RUN_SFM_METHOD[m],
        conf=confs[m],
        describe_fn=fns.get(m),
        descriptor_tag=tag,
        verbose=verbose,
      )
      st = dict(
        st,
        rotation_error_deg=st.get("rotation_error_deg_rotation_aligned"),
        rotation_error_deg_centre_aligned=st.get("rotation_error_deg"),
      )
      per_seq[m].append(st)
  res = {}
  for m, stats in per_seq.items():
    if len(stats) == 1:
      res[m] = {k: stats[0][k] for k in _KEYS if k in stats[0] and stats[0][k] is not None}
    else:  # sums of counts, means of averages over sequences
      res[m] = {
        k: float(np.sum([s[k] for s in stats]) if k in _SUMS else np.mean([s[k] for s in stats]))
        for k in _KEYS
        if all(k in s and s[k] is not None for s in stats)
      }
  return res
