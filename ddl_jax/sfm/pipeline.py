"""`run_sfm`: all stages for one method on one sequence folder, writing OUT/stats.json.

Methods:
  'dense'       learned dense descriptors (describe_fn, or model + variables through
                ddl_jax.describe), source keypoints matched densely with cycle consistency
  'dense_sift'  the same dense pipeline with `dense_sift_descriptors`
  'sift'        DoG + OpenCV SIFT + mutual nearest neighbour (paper's local baseline)
  'colmap_sift' COLMAP's own SIFT extraction, sequential matching and verification
All go through the same COLMAP mapper and statistics.

Files in OUT (each with a .meta.json stamp; re-runs skip finished stages):
  keypoints.h5, pairs.txt, dense_matches.h5 | sift_matches.h5, database.db (+ .verified),
  features.h5 + matches.h5 (hloc layout), models/<k>/, sparse/ (largest model),
  points.ply, reprojection.png, stats.json
"""

from __future__ import annotations

import functools
import json
import time
from pathlib import Path
from typing import Callable

from .common import (
  FORMAT_KEY,
  FORMAT_VERSION,
  SfMInputError,
  image_size,
  known_camera,
  list_images,
  load_ground_truth,
  logger,
)
from .database import build_database, database_summary
from .dense import match_dense
from .evaluate import export_ply, reconstruction_stats, save_reprojection_overlay
from .keypoints import extract_keypoints
from .mapping import (
  MAPPERS,
  load_model,
  mapping_info,
  pixel_thresholds,
  run_mapping,
  verify_database,
)
from .pairs import make_pairs
from .sift import colmap_sift_database, dense_sift_describe_fn, match_sift

METHODS = ("dense", "dense_sift", "sift", "colmap_sift")


def model_describe_fn(model, variables, batch_size: int = 4) -> Callable:
  """describe_fn from a ddl_jax model via ddl_jax.describe (imported lazily)."""
  import ddl_jax

  describe = getattr(ddl_jax, "describe", None)
  if describe is None:
    from ddl_jax.model import describe  # noqa: F811
  return functools.partial(describe, model, variables, batch_size=batch_size)


def _resolve_camera(intrinsics, seq: Path, shape):
  """(camera or None, fixed?) from 'auto' | 'ground_truth' | 'sparse' | 'none' | pycolmap.Camera."""
  if intrinsics is None or intrinsics == "none":
    return None
  if isinstance(intrinsics, str):
    cam = known_camera(seq, shape, intrinsics)
  else:
    cam = intrinsics
  if cam is not None:
    cam.has_prior_focal_length = True
  return cam


def run_sfm(
  seq_dir,
  out_dir,
  method: str = "dense",
  describe_fn: Callable | None = None,
  match_fn: Callable | None = None,
  match_batched_fn: Callable | None = None,
  model=None,
  variables=None,
  keypoints: str = "dog",
  grid_step: int = 4,
  window: int = 30,
  adaptive: bool = False,
  adaptive_max_extra: int = 30,
  cycle_threshold: float = 3.0,
  seed: int = 0,
  num_threads: int = 2,
  intrinsics="auto",
  refine_intrinsics: bool = False,
  mask_margin: int = 3,
  target_mask_margin: int = 0,
  max_keypoints: int | None = None,
  pair_batch_size: int = 2,
  describe_batch_size: int = 4,
  storage_dtype="float16",
  point_bucket: int = 512,
  match_kwargs: dict | None = None,
  cache_size: int | None = None,
  descriptor_tag: str | None = None,
  subpixel: bool = False,
  bidirectional: bool = False,
  sift_ratio: float | None = None,
  colmap_matcher: str = "sequential",
  colmap_preset: str = "default",
  colmap_extraction: dict | None = None,
  verification_options: dict | None = None,
  mapper_options: dict | None = None,
  threshold_scale="auto",
  mapper: str = "incremental",
  mapping_retries: int = 2,
  export: bool = True,
  overlay_image: str | None = None,
  allow_gaps: bool = False,
  verbose: bool = False,
  overwrite: bool = False,
) -> dict:
  """Run every stage of `method` on SEQ, write OUT/stats.json and return the stats dict.

  Stats keys: registered, total, points, track_length, distinct_images_per_track,
  mean_reprojection_error, observations, (with ground_truth.npz) rotation_error_deg,
  translation_error (+ medians, relative), plus method, database counts, timings (s) and
  output paths. intrinsics: 'auto' (ground_truth.npz K, else sparse/0), 'ground_truth',
  'sparse', 'none' (estimated), or a pycolmap.Camera; known intrinsics are held constant
  unless refine_intrinsics. mapper: "incremental" (COLMAP's incremental mapper) or "global"
  (COLMAP's global SfM, GLOMAP); mapping_retries: when the mapper returns no model, it runs
  again with seed+1, ... (at most that many times; `run_mapping`), and stats record
  `mapping_seed` and `mapping_attempts`. mapper_options / verification_options: dotted-name overrides
  of IncrementalPipelineOptions (GlobalPipelineOptions with mapper="global") /
  TwoViewGeometryOptions (e.g.
  {'mapper.init_min_tri_angle': 8.0}, {'ransac.max_num_trials': 2000}); they win over
  the pixel thresholds that `threshold_scale` sets for every method ("auto": COLMAP's
  defaults scaled to the image size, see `mapping.pixel_thresholds`; "colmap": unscaled).
  Dense-matching knobs (pair_batch_size, describe_batch_size, storage_dtype, point_bucket, cache_size,
  match_kwargs e.g. {'compute_dtype': 'bfloat16'}) go to `match_dense`; colmap_* to
  `colmap_sift_database`. descriptor_tag names the descriptor in the stage stamps (pass
  the checkpoint name: a new model with the same tag reuses old matches). subpixel=True
  refines the dense targets to sub-pixel precision (`match_dense`); bidirectional=True
  matches every dense pair in both directions (`make_pairs`). mask_margin: source keypoints
  at least that many px inside mask.png; target_mask_margin: dense matches whose target lies
  closer than that to the rim are dropped (0: anywhere inside the mask; docs/acceptance.md,
  "The lag sits at the rim of the field of view").
  """
  if method not in METHODS:
    raise ValueError(f"method must be one of {METHODS}, got {method!r}")
  if mapper not in MAPPERS:
    raise ValueError(f"mapper must be one of {MAPPERS}, got {mapper!r}")
  if target_mask_margin and method in ("sift", "colmap_sift"):
    raise ValueError(
      f"target_mask_margin applies to the dense methods, not {method!r} "
      "(its targets are keypoints: mask_margin already keeps them off the rim)"
    )
  seq, out = Path(seq_dir), Path(out_dir)
  if not seq.is_dir():
    raise SfMInputError(f"sequence folder {seq} does not exist")
  out.mkdir(parents=True, exist_ok=True)
  names = list_images(seq, allow_gaps=allow_gaps)
  shape = image_size(seq, names)
  camera = _resolve_camera(intrinsics, seq, shape)
  fix = camera is not None and not refine_intrinsics
  scaled_v, scaled_m = pixel_thresholds(shape, threshold_scale, mapper)
  verification_options = {**scaled_v, **(verification_options or {})} or None
  mapper_options = {**scaled_m, **(mapper_options or {})} or None
  timings: dict[str, float] = {}

  def timed(stage, fn, *a, **kw):
    t0 = time.perf_counter()
    r = fn(*a, **kw)
    timings[stage] = round(time.perf_counter() - t0, 3)
    return r

  db = out / "database.db"
  if method == "colmap_sift":
    timed(
      "colmap_sift",
      colmap_sift_database,
      seq,
      db,
      window=window,
      camera=camera,
      matcher=colmap_matcher,
      num_threads=num_threads,
      seed=seed,
      preset=colmap_preset,
      extraction=colmap_extraction,
      verification=verification_options,
      allow_gaps=allow_gaps,
      verbose=verbose,
      overwrite=overwrite,
    )
  else:
    kp_method = "dog" if method == "sift" else keypoints
    kp = timed(
      "keypoints",
      extract_keypoints,
      seq,
      out / "keypoints.h5",
      method=kp_method,
      grid_step=grid_step,
      mask_margin=mask_margin,
      max_keypoints=max_keypoints,
      allow_gaps=allow_gaps,
      overwrite=overwrite,
    )
    pairs = timed(
      "pairs",
      make_pairs,
      names,
      out / "pairs.txt",
      window=window,
      bidirectional=bidirectional and method != "sift",
      overwrite=overwrite,
    )
    if method == "sift":
      raw = timed(
        "matching",
        match_sift,
        seq,
        kp,
        pairs,
        out / "sift_matches.h5",
        ratio=sift_ratio,
        allow_gaps=allow_gaps,
        overwrite=overwrite,
      )
    else:
      if method == "dense_sift":
        describe_fn = describe_fn or dense_sift_describe_fn()
      elif describe_fn is None:
        if model is None:
          raise ValueError("method 'dense' needs describe_fn or model + variables")
        describe_fn = model_describe_fn(model, variables, describe_batch_size)
      raw = timed(
        "matching",
        match_dense,
        seq,
        kp,
        pairs,
        out / "dense_matches.h5",
        describe_fn=describe_fn,
        match_fn=match_fn,
        match_batched_fn=match_batched_fn,
        cycle_threshold=cycle_threshold,
        pair_batch_size=pair_batch_size,
        describe_batch_size=describe_batch_size,
        storage_dtype=storage_dtype,
        point_bucket=point_bucket,
        match_kwargs=match_kwargs,
        cache_size=cache_size,
        adaptive=adaptive,
        adaptive_max_extra=adaptive_max_extra,
        descriptor_tag=descriptor_tag,
        subpixel=subpixel,
        target_mask_margin=target_mask_margin,
        allow_gaps=allow_gaps,
        overwrite=overwrite,
      )
    timed(
      "database",
      build_database,
      seq,
      kp,
      raw,
      db,
      out / "features.h5",
      out / "matches.h5",
      camera=camera,
      allow_gaps=allow_gaps,
      overwrite=overwrite,
    )
    timed(
      "verification",
      verify_database,
      db,
      seed=seed,
      num_threads=num_threads,
      options=verification_options,
      verbose=verbose,
      overwrite=overwrite,
    )
  sparse = timed(
    "mapping",
    run_mapping,
    db,
    seq / "images",
    out,
    seed=seed,
    num_threads=num_threads,
    fix_intrinsics=fix,
    options=mapper_options,
    verbose=verbose,
    overwrite=overwrite,
    mapper=mapper,
    retries=mapping_retries,
  )
  rec = load_model(sparse)
  info = mapping_info(out)
  stats = reconstruction_stats(rec, len(names), load_ground_truth(seq))
  stats.update(
    method=method,
    sequence=str(seq),
    database=database_summary(db),
    timings=timings,
    mapping_seed=info.get("seed_used", seed),
    mapping_attempts=info.get("attempts", 1),
  )
  if export and rec is not None:
    stats["ply"] = str(export_ply(rec, out / "points.ply"))
    if overlay_image is None:
      reg = sorted(rec.image(i).name for i in rec.reg_image_ids())
      overlay_image = reg[len(reg) // 2]
    stats["overlay"] = str(
      save_reprojection_overlay(rec, seq, overlay_image, out / "reprojection.png")
    )
  stats[FORMAT_KEY] = FORMAT_VERSION
  stats["params"] = dict(
    keypoints=keypoints if method != "sift" else "dog",
    grid_step=grid_step,
    window=window,
    adaptive=adaptive,
    cycle_threshold=cycle_threshold,
    seed=seed,
    num_threads=num_threads,
    intrinsics_fixed=fix,
    camera=None if camera is None else dict(model=camera.model_name, params=list(camera.params)),
    mask_margin=mask_margin,
    target_mask_margin=target_mask_margin,
    descriptor_tag=descriptor_tag,
    subpixel=subpixel,
    bidirectional=bidirectional,
    threshold_scale=threshold_scale,
    mapper=mapper,
    mapping_retries=mapping_retries,
    mapper_options=mapper_options,
    verification_options=verification_options,
  )
  (out / "stats.json").write_text(json.dumps(stats, indent=1, default=str))
  logger.info(
    "%s on %s: %d/%d registered, %d points, track %.2f",
    method,
    seq,
    stats["registered"],
    stats["total"],
    stats["points"],
    stats["track_length"],
  )
  return stats
