"""Stage 5b: COLMAP mapping (pycolmap 4.x), incremental or global (5a, verification: `verify`).

* Mapping: `pycolmap.incremental_mapping` with a fixed random seed (also
  `pycolmap.set_random_seed`) and thread count; known intrinsics are held constant
  (no focal / principal point / extra-parameter refinement in BA or absolute pose). All
  models go to OUT/models/<k>; the largest (most registered images, then most points) is
  copied to OUT/sparse. `mapper="global"` runs COLMAP's global SfM instead
  (`pycolmap.global_mapping`, GLOMAP: rotation averaging, global positioning, then bundle
  adjustment and retriangulation), seeded and with the same constant intrinsics.
  `retries=N`: when the mapper returns no model, or one that registers fewer than
  `retry_below` of the images, it runs again with seed+1, ..., seed+N and a relaxed initial
  pair; the first attempt that registers enough is kept, else the best one (most registered
  images, then points); `mapping_info(OUT)` reads the seed used and the number of attempts.
  The mapper runs in a child process (`ddl_jax.colmap_child.map_worker`; COLMAP's checks
  abort the process on some degenerate input): a crash counts as an attempt without a
  model, and a crash in every attempt is a `SequenceError`. A model without 3D points (its
  points all filtered out, e.g. after a failed bundle adjustment) counts as no model.
  Before an incremental attempt the child makes COLMAP's own initial-pair test on the
  database's pairs (`ddl_jax.colmap_child.initial_pair_search`); when none passes even at
  the mapper's most relaxed thresholds, the attempt ends without a model without running
  the mapper (its five failing searches), so the retry starts sooner.
* Pixel thresholds: COLMAP's defaults (RANSAC 4 px, absolute pose 12 px, reprojection
  filters 4 px) are meant for photographs of a thousand pixels and more. `pixel_thresholds`
  scales them with the image size: by max(H, W) / 640 below 640 px (so 1 px RANSAC and
  reprojection, 3 px absolute pose at 160 px), unchanged from 640 px up. Chosen on
  development sequences (synthetic seeds 6000-6003), where at 128x160 it lowered the
  rotation error of both dense and SIFT reconstructions and kept every view registered.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from ddl_jax.colmap_child import ChildCrash, global_mapper_options, mapper_options, run_isolated
from ddl_jax.errors import SequenceError
from ddl_jax.sequences import read_sparse_model

from .common import (
  FORMAT_KEY,
  is_done,
  logger,
  remove_output,
  stamp_path,
  write_stamp,
)
from .conf import MAPPERS
from .database import database_summary
from .dense import upstream_params
from .output import LOG_NAME, bar, colmap_output

#: COLMAP's default pixel thresholds: option -> default, per options object
COLMAP_PIXEL_THRESHOLDS = {
  "verification": {"ransac.max_error": 4.0},
  "mapping": {
    "mapper.init_max_error": 4.0,
    "mapper.abs_pose_max_error": 12.0,
    "mapper.filter_max_reproj_error": 4.0,
    "triangulation.merge_max_reproj_error": 4.0,
    "triangulation.complete_max_reproj_error": 4.0,
  },
  # GlobalPipelineOptions: retriangulation filters and the bundle adjustment's Huber scale (px)
  "global_mapping": {
    "mapper.retriangulation.merge_max_reproj_error": 15.0,
    "mapper.retriangulation.complete_max_reproj_error": 15.0,
    "mapper.bundle_adjustment.ceres.loss_function_scale": 1.0,
  },
}
#: image size (longest side, px) from which COLMAP's pixel thresholds are used unchanged
REFERENCE_SIZE = 640

MAP_STAGE = "mapping"
#: the mapper's child process (`_map_once`)
MAP_TARGET = "ddl_jax.colmap_child:map_worker"


def _check_mapper(mapper: str) -> None:
  if mapper not in MAPPERS:
    raise ValueError(f"mapper must be one of {MAPPERS}, got {mapper!r}")


def pixel_thresholds(
  shape: tuple[int, int], scale="auto", mapper: str = "incremental"
) -> tuple[dict, dict]:
  """(verification, mapping) overrides of COLMAP's pixel thresholds for (H, W) images.

  scale: "auto" = min(1, max(H, W) / REFERENCE_SIZE); a number multiplies the defaults;
  None or "colmap" keeps COLMAP's defaults (empty overrides). mapper: "incremental"
  (IncrementalPipelineOptions keys) or "global" (GlobalPipelineOptions keys).
  """
  _check_mapper(mapper)
  if scale is None or scale == "colmap":
    return {}, {}
  if scale == "auto":
    scale = min(1.0, max(shape) / REFERENCE_SIZE)
  scale = float(scale)
  if not scale > 0:
    raise ValueError(f"pixel threshold scale must be > 0, 'auto' or 'colmap', got {scale}")
  groups = ("verification", "mapping" if mapper == "incremental" else "global_mapping")
  return tuple({k: v * scale for k, v in COLMAP_PIXEL_THRESHOLDS[g].items()} for g in groups)


def largest_model(models: dict):
  """(index, Reconstruction) with most registered images, then most points; (None, None) if empty."""
  if not models:
    return None, None
  k = max(models, key=lambda i: (models[i].num_reg_images(), models[i].num_points3D()))
  return k, models[k]


class _ModelProgress:
  """The incremental mapper's bar: images registered in the model it is building (a new
  model, after one is given up or finished, starts again at its initial pair)."""

  def __init__(self, pbar):
    self.bar, self.models = pbar, 0

  def initial_pair(self):
    self.models += 1
    self._show(2)

  def next_image(self):
    self._show(self.bar.n + 1)

  def _show(self, n: int):
    self.bar.n = min(n, self.bar.total)
    if self.models > 1:
      self.bar.set_postfix_str(f"model {self.models}", refresh=False)
    self.bar.refresh()


def _map_once(
  mapper,
  db_path,
  image_dir,
  models_dir,
  seed,
  num_threads,
  fix_intrinsics,
  options,
  num_images,
  verbose,
  progress,
  log_file,
  skip_hopeless=False,
):
  """One run of COLMAP's mapper with `seed` into models_dir, in a child process
  (`ddl_jax.colmap_child.map_worker`): ({index: Reconstruction} of its models with 3D points
  (those without are removed), the initial-pair search's result if it found COLMAP's
  mapper could not start, else None). Raises `ChildCrash` when COLMAP crashed."""
  import pycolmap

  build = global_mapper_options if mapper == "global" else mapper_options
  build(seed, num_threads, fix_intrinsics, options)  # bad options: an error here, not in the child
  job = dict(
    mapper=mapper,
    db_path=str(db_path),
    image_dir=str(image_dir),
    models_dir=str(models_dir),
    seed=seed,
    num_threads=num_threads,
    fix_intrinsics=fix_intrinsics,
    options=dict(options or {}),
  )
  if skip_hopeless and mapper != "global":  # (the worker does not search unless told)
    job["skip_hopeless"] = True
  hopeless = []
  with colmap_output(log_file, verbose, f"{mapper} mapping, seed {seed}") as term:
    if mapper == "global":
      pbar = bar(progress, total=1, desc=f"global mapping (seed {seed})", file=term)
    else:
      desc = f"incremental mapping (seed {seed}): images in model"
      pbar = bar(progress, total=num_images, desc=desc, unit="img", file=term)
    try:
      if mapper == "global":
        run_isolated(MAP_TARGET, job)
        pbar.update(1)
      else:
        shown = _ModelProgress(pbar)
        events = {
          "initial": lambda _: shown.initial_pair(),
          "next": lambda _: shown.next_image(),
          "hopeless": lambda search: hopeless.append(json.loads(search)),
        }

        def on_event(line):
          name, _, arg = line.partition(" ")
          events[name](arg)

        run_isolated(MAP_TARGET, job, events=on_event)
    finally:
      pbar.close()
  models = {}
  for d in sorted(Path(models_dir).iterdir()):
    if d.is_dir() and d.name.isdigit():
      rec = pycolmap.Reconstruction(str(d))
      if rec.num_points3D():
        models[int(d.name)] = rec
      else:  # posed cameras and nothing triangulated (every point filtered): no model
        logger.warning("COLMAP's model %s has no 3D points: left out", d)
        remove_output(d)
  return models, (hopeless[0] if hopeless else None)


#: COLMAP's initial-pair thresholds, relaxed on each retry after a run that made no model (or
#: too small a one): small camera motion (a slow camera, a distant scene) gives no pair with
#: COLMAP's default 16 deg triangulation angle and 100 inliers
_INIT_DEFAULTS = {"mapper.init_min_tri_angle": 16.0, "mapper.init_min_num_inliers": 100}
_INIT_FLOOR = {"mapper.init_min_tri_angle": 2.0, "mapper.init_min_num_inliers": 25}


def relaxed_init(previous: dict | None, no_initial_pair: bool, options: dict | None = None) -> dict:
  """Initial-pair options of the retry after an attempt run with `previous` (its relaxed
  options, {} or None: COLMAP's defaults, with `options` over them).

  An attempt that ended without a model and without a crash (`no_initial_pair`) has already
  relaxed its thresholds itself (COLMAP halves the inlier count, then the angle, twice: down
  to a quarter of each), so the retry resumes there, with the angle halved once more (16 deg,
  100 -> 2 deg, 25). After a model too small to keep, or a crash, both are halved (16 deg,
  100 -> 8 deg, 50). Never below 2 deg and 25 inliers; options the caller set in `options`
  are kept as they are.
  """
  options = options or {}
  start = {**_INIT_DEFAULTS, **{k: v for k, v in options.items() if k in _INIT_DEFAULTS}}
  start.update(previous or {})
  factor = {"mapper.init_min_tri_angle": 2, "mapper.init_min_num_inliers": 2}
  if no_initial_pair:
    factor = {"mapper.init_min_tri_angle": 8, "mapper.init_min_num_inliers": 4}
  out = {
    k: max(_INIT_FLOOR[k], type(_INIT_DEFAULTS[k])(start[k] / factor[k])) for k in _INIT_DEFAULTS
  }
  return {k: v for k, v in out.items() if k not in options}


def min_registered(retry_below: float, num_images: int) -> int:
  """Images a model must register for `run_mapping` to keep it without a retry: the share
  `retry_below` of `num_images`, rounded up, at least 1 (any model, for retry_below 0)."""
  return max(1, math.ceil(retry_below * num_images))


def run_mapping(
  db_path,
  image_dir,
  out_dir,
  seed: int = 0,
  num_threads: int = 2,
  fix_intrinsics: bool = False,
  options: dict | None = None,
  verbose: bool = False,
  overwrite: bool = False,
  mapper: str = "incremental",
  retries: int = 0,
  progress: bool = True,
  log_file=None,
  retry_below: float = 0.0,
  skip_hopeless: bool = True,
) -> Path:
  """Stage 5b: incremental or global mapping; returns OUT/sparse (largest model; may be absent if none).

  The database must be verified (verify_database, or COLMAP's matchers). options:
  dotted-name overrides of IncrementalPipelineOptions (mapper="incremental") or
  GlobalPipelineOptions (mapper="global"). retries: when the mapper returns no model (e.g.
  it finds no initial pair), or its largest model registers fewer than `retry_below` (a
  share, 0: any model will do) of the images, run it again with seed+1, ..., seed+retries and
  a relaxed initial pair (`relaxed_init`: after a run without a model, from where COLMAP's own
  relaxation stopped); the first attempt that registers enough is kept,
  else the attempt with the most registered images (then points), whose models are in
  OUT/models. The stamp's `init_options` are the kept attempt's. skip_hopeless (incremental):
  an attempt first makes COLMAP's own initial-pair test on the database's pairs
  (`ddl_jax.colmap_child.initial_pair_search`) and, when none can pass it at COLMAP's most
  relaxed thresholds (a slow camera: too little parallax), ends without a model at once
  instead of running the mapper's failing searches (the same outcome, sooner); the stamp's
  `hopeless_attempts` lists such attempts.
  OUT/mapping.done's stamp records `seed_used`, `attempts` and, if any, `crashes` (the
  signal of each crashed attempt) (`mapping_info`). The progress
  bar counts the images registered in the model being built (incremental) or the one global
  run. COLMAP's output goes to `log_file` (default OUT/colmap.log) unless `verbose`. Skips when OUT/sparse's stamp
  matches.
  """
  _check_mapper(mapper)
  if int(retries) != retries or retries < 0:
    raise ValueError(f"mapping retries must be an integer >= 0, got {retries!r}")
  retries = int(retries)
  db_path, out_dir = Path(db_path), Path(out_dir)
  best_dir = out_dir / "sparse"
  verified = db_path.with_name(db_path.name + ".verified")
  params = dict(
    seed=seed,
    num_threads=num_threads,
    fix_intrinsics=fix_intrinsics,
    options=options or {},
    database=upstream_params(verified if verified.exists() else db_path),
  )
  if mapper != "incremental":  # only when set, so stamps of earlier versions stay valid
    params["mapper"] = mapper
  if retries:  # likewise
    params["retries"] = retries
  if not 0 <= retry_below <= 1:
    raise ValueError(f"mapping retry_below must be in [0, 1], got {retry_below!r}")
  if retries and retry_below:  # likewise
    params["retry_below"] = float(retry_below)
  summary = database_summary(db_path)  # read-only validation
  num_images = summary["images"]
  if summary["verified_pairs"] == 0:
    logger.warning("database %s has no verified image pairs", db_path)
  marker = out_dir / "mapping.done"
  if is_done(marker, MAP_STAGE, params, overwrite):
    return best_dir
  for p in (best_dir, marker):
    remove_output(p)
  models_dir, trial_dir = out_dir / "models", out_dir / "models.attempt"
  remove_output(models_dir)  # no stale models of an earlier run
  best = None  # (registered, points, attempt, init, models) of the best attempt so far
  enough = min_registered(retry_below, num_images)
  crashes = []  # signal names of the attempts COLMAP crashed in
  init = {}  # the attempt's initial-pair options (relaxed on each retry)
  hopeless = []  # attempts the initial-pair search ended before COLMAP's mapper ran
  for attempt in range(retries + 1):
    remove_output(trial_dir)
    trial_dir.mkdir(parents=True, exist_ok=True)
    crashed, search = False, None
    try:
      models, search = _map_once(
        mapper,
        db_path,
        image_dir,
        trial_dir,
        seed + attempt,
        num_threads,
        fix_intrinsics,
        {**(options or {}), **init} or None,
        num_images,
        verbose,
        progress,
        log_file or out_dir / LOG_NAME,
        skip_hopeless,
      )
    except ChildCrash as e:  # an attempt without a model; what it left is not kept
      crashed = True
      logger.warning(
        "COLMAP's mapper crashed (%s) on %s with seed %d", e.signal_name, db_path, seed + attempt
      )
      crashes.append(e.signal_name)
      remove_output(trial_dir)
      trial_dir.mkdir(parents=True)
      models = {}
    if search is not None:
      hopeless.append(attempt)
    _, rec = largest_model(models)
    score = (0, 0) if rec is None else (rec.num_reg_images(), rec.num_points3D())
    if best is None or score > best[:2] or score == best[:2] == (0, 0):  # (none: the last)
      remove_output(models_dir)
      trial_dir.rename(models_dir)
      best = (*score, attempt, init, models)
    if models and score[0] >= enough:
      break
    if attempt < retries:
      what = "no model" if not models else f"a model of {score[0]}/{num_images} images"
      if search is not None:  # the mapper did not run
        what = (
          f"no initial pair (none passes COLMAP's test at {search['min_tri_angle']:g} deg, "
          f"{search['min_inliers']} inliers; largest triangulation angle "
          f"{search['max_tri_angle'] or 0:.2f} deg)"
        )
      if mapper == "incremental":
        init = relaxed_init(init, not models and not crashed, options)
      logger.warning(
        "mapping %s with seed %d produced %s: retrying with seed %d, %s",
        db_path,
        seed + attempt,
        what,
        seed + attempt + 1,
        init or "the same initialisation",
      )
  remove_output(trial_dir)
  tried = attempt + 1
  if len(crashes) == tried:
    remove_output(models_dir)
    raise SequenceError(
      f"COLMAP's mapper crashed ({crashes[-1]}) on {db_path} in each of {tried} attempt(s): "
      "its matches are degenerate for it; try other frames or a longer pair window"
    )
  _, _, attempt, init, models = best
  k, rec = largest_model(models)
  info = dict(
    num_models=len(models),
    model_sizes=sorted((m.num_reg_images() for m in models.values()), reverse=True),
    best_model=k,
    registered=0 if rec is None else rec.num_reg_images(),
    points=0 if rec is None else rec.num_points3D(),
    seed_used=seed + attempt,
    attempts=tried,
    init_options=init,
  )
  if crashes:  # only then, so the stamps of runs without a crash stay as they were
    info["crashes"] = crashes
  if hopeless:
    info["hopeless_attempts"] = hopeless
  if rec is not None:
    best_dir.mkdir(parents=True, exist_ok=True)
    rec.write(best_dir)
  else:
    logger.warning(
      "mapping produced no model from %s (%d attempt(s), seeds %d-%d)",
      db_path,
      tried,
      seed,
      seed + tried - 1,
    )
  marker.write_text(str(info) + "\n")
  write_stamp(marker, MAP_STAGE, params, **info)
  return best_dir


def mapping_info(out_dir) -> dict:
  """What `run_mapping` recorded in OUT/mapping.done's stamp: num_models, model_sizes
  (registered images per model, largest first), registered, points, seed_used and attempts
  (model_sizes, seed_used and attempts absent in stamps of earlier versions)."""
  sp = stamp_path(Path(out_dir) / "mapping.done")
  try:
    meta = json.loads(sp.read_text())
  except (OSError, ValueError) as e:
    raise SequenceError(f"no readable mapping stamp {sp}: {e}") from e
  return {k: v for k, v in meta.items() if k not in (FORMAT_KEY, "stage", "params")}


def load_model(model_dir):
  """The reconstruction at OUT/sparse, or None when mapping produced no model."""
  model_dir = Path(model_dir)
  if not model_dir.exists():
    return None
  if not any(model_dir.iterdir()):
    raise SequenceError(f"COLMAP model folder {model_dir} is empty")
  return read_sparse_model(model_dir)
