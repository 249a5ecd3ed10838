"""`run_sfm`: all stages for one method on one sequence folder, writing OUT/stats.json.

Methods:
  'dense'       learned dense descriptors (describe_fn), source keypoints matched densely
                with cycle consistency
  'dense_sift'  the same dense pipeline with dense SIFT descriptor maps
  'sift'        DoG + OpenCV SIFT + mutual nearest neighbour (paper's local baseline)
  'colmap_sift' COLMAP's own SIFT extraction, sequential matching and verification
All go through the same COLMAP mapper and statistics. The options are one `SfMConf`
(`ddl_jax.sfm.conf`: per-stage confs and the named confs "paper" and "video").

Files in OUT (each with a .meta.json stamp; re-runs skip finished stages):
  keypoints.h5, motion_probe.json (dense methods), pairs.txt, dense_matches.h5 |
  sift_matches.h5, refined_keypoints.h5 (dense methods with `conf.refine.enabled`:
  featuremetric keypoint adjustment), database.db (+ .verified),
  features.h5 + matches.h5 (hloc layout), models/<k>/, sparse/ (largest model),
  points.ply, reprojection.png, trajectory.png, stats.json, colmap.log (COLMAP's output,
  unless verbose).
  With refinement, when the refined keypoints register fewer than `mapping.retry_below` of
  the frames, the unrefined database is mapped too (unrefined/); sparse/ is then the better
  model, and stats.json's `refine_fallback` says whether it is the unrefined one.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable

from ddl_jax.describers import dense_sift_describe_fn
from ddl_jax.errors import SequenceError
from ddl_jax.sequences import check_frames, list_images, load_ground_truth

from .common import (
  FORMAT_KEY,
  FORMAT_VERSION,
  known_camera,
  logger,
  remove_output,
  stamp_path,
)
from .conf import METHODS, KeypointConf, PairConf, SfMConf
from .database import build_database, database_summary
from .dense import match_dense
from .evaluate import (
  export_ply,
  reconstruction_stats,
  save_reprojection_overlay,
  save_trajectory_view,
)
from .keypoints import extract_keypoints
from .mapping import (
  load_model,
  mapping_info,
  min_registered,
  pixel_thresholds,
  run_mapping,
)
from .motion import check_motion, check_motion_early
from .pairs import make_pairs, pairs_info
from .refine_stage import refine_matches, refined_database
from .sift import colmap_sift_database, match_sift
from .verify import verify_database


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
  conf: SfMConf | None = None,
  describe_fn: Callable | None = None,
  *,
  descriptor_tag: str | None = None,
  match_fn: Callable | None = None,
  match_batched_fn: Callable | None = None,
  camera=None,
  export: bool = True,
  overlay_image: str | None = None,
  verbose: bool = False,
  log_file=None,
  progress: bool = True,
  overwrite: bool = False,
) -> dict:
  """Run every stage of `method` on SEQ with the options `conf` (default `SfMConf()`), write
  OUT/stats.json and return the stats dict.

  describe_fn(images (B,H,W,3) uint8) -> (B,H,W,C): the descriptor of method 'dense' (e.g.
  `ddl_jax.describers.describe_fns(["ddl"], "pretrained")["ddl"]`, which also names the
  weights in its `descriptor_tag`; 'dense_sift' defaults to dense SIFT). descriptor_tag
  names the descriptor in the stage stamps (default: describe_fn's `descriptor_tag`; a new
  model with the same tag would reuse old matches). match_fn / match_batched_fn: the
  matcher (`ddl_jax.dense_match(_batched)` API; default ddl_jax's). camera: a
  pycolmap.Camera of known intrinsics, in place of `conf.database.intrinsics`. export:
  write points.ply, reprojection.png (of `overlay_image`, default the middle registered
  frame) and trajectory.png (a top view of the cameras and points). verbose: COLMAP's
  output on the terminal instead of in `log_file` (default OUT/colmap.log). progress: the
  stages' progress bars. overwrite: recompute every stage.

  Stats keys: registered, total, points, track_length, distinct_images_per_track,
  mean_reprojection_error, observations, (with ground_truth.npz) rotation_error_deg,
  translation_error (+ medians, relative), plus method, database counts, timings (s),
  mapping_seed, mapping_attempts, mapping_crashes (if any), models (registered images of each
  model COLMAP made, largest first: the largest is the one kept, the others are in models/),
  motion and motion_pairs (the camera motion check before mapping, `ddl_jax.sfm.motion`),
  motion_probe (its probe before matching, dense methods), output paths,
  `refine` (with `conf.refine.enabled`: the
  refinement's nodes, tracks, costs, shifts in px, seconds; its time is `timings['refine']`), `params` (the resolved options: pixel
  thresholds, camera) and `conf` (`conf.to_dict()`).
  """
  conf = conf or SfMConf()
  if method not in METHODS:
    raise ValueError(f"method must be one of {METHODS}, got {method!r}")
  kc, pc, mc, mapc = conf.keypoints, conf.pairs, conf.matching, conf.mapping
  if mc.target_mask_margin and method in ("sift", "colmap_sift"):
    raise ValueError(
      f"target_mask_margin applies to the dense methods, not {method!r} "
      "(its targets are keypoints: mask_margin already keeps them off the rim)"
    )
  if conf.refine.enabled and method in ("sift", "colmap_sift"):
    raise ValueError(f"refine applies to the dense methods ('dense', 'dense_sift'), not {method!r}")
  if method == "dense" and describe_fn is None:
    raise ValueError("method 'dense' needs describe_fn(images (B,H,W,3) uint8) -> (B,H,W,C)")
  seq, out = Path(seq_dir), Path(out_dir)
  if not seq.is_dir():
    raise SequenceError(f"sequence folder {seq} does not exist")
  names = list_images(seq, allow_gaps=conf.allow_gaps)
  shape = check_frames(seq, names)  # a bad frame stops the run before anything is written
  out.mkdir(parents=True, exist_ok=True)
  camera = _resolve_camera(camera or conf.database.intrinsics, seq, shape)
  fix = camera is not None and not mapc.refine_intrinsics
  scaled_v, scaled_m = pixel_thresholds(shape, mapc.threshold_scale, mapc.mapper)
  verification_options = {**scaled_v, **(mapc.verification_options or {})} or None
  mapper_options = {**scaled_m, **(mapc.mapper_options or {})} or None
  if method == "sift":  # the paper's baseline: DoG keypoints, each pair one way
    kc, pc = KeypointConf(**{**asdict(kc), "method": "dog"}), PairConf(pc.window)
  if descriptor_tag is None and describe_fn is not None:
    descriptor_tag = getattr(describe_fn, "descriptor_tag", None)
  common = dict(allow_gaps=conf.allow_gaps, overwrite=overwrite, progress=progress)
  colmap = dict(verbose=verbose, log_file=log_file, progress=progress, overwrite=overwrite)
  timings: dict[str, float] = {}

  def timed(stage, fn, *a, **kw):
    t0 = time.perf_counter()
    r = fn(*a, **kw)
    timings[stage] = round(time.perf_counter() - t0, 3)
    return r

  db = out / "database.db"
  probe = {}
  mapping_db = db  # the refined copy when the verification saw the unrefined keypoints
  if method == "colmap_sift":
    timed(
      "colmap_sift",
      colmap_sift_database,
      seq,
      db,
      conf.colmap_sift,
      window=pc.window,
      camera=camera,
      seed=conf.seed,
      num_threads=conf.num_threads,
      verification=verification_options,
      allow_gaps=conf.allow_gaps,
      **colmap,
    )
  else:
    kp = timed("keypoints", extract_keypoints, seq, out / "keypoints.h5", kc, **common)
    if method == "dense_sift" and describe_fn is None:
      describe_fn = dense_sift_describe_fn()
    if method != "sift" and mapc.min_motion and mapc.motion_probe:  # a static video stops here
      span = pc.window + (mc.adaptive_max_extra if mc.adaptive else 0)  # the farthest pair
      probe = timed(
        "motion probe",
        check_motion_early,
        seq,
        out / "motion_probe.json",
        describe_fn,
        max(span, len(names) - 1) if pc.keyframes else span,
        (verification_options or {}).get("ransac.max_error", 4.0),
        mapc.min_motion,
        descriptor_tag=descriptor_tag,
        match_fn=match_fn,
        overwrite=overwrite,
        progress=progress,
      )
    pairs = timed(
      "pairs",
      make_pairs,
      names,
      out / "pairs.txt",
      pc,
      overwrite=overwrite,
      seq_dir=seq,
      describe_fn=describe_fn,
      descriptor_tag=descriptor_tag,
      progress=progress,
    )
    if method == "sift":
      raw = timed("matching", match_sift, seq, kp, pairs, out / "sift_matches.h5", mc, **common)
    else:
      raw = timed(
        "matching",
        match_dense,
        seq,
        kp,
        pairs,
        out / "dense_matches.h5",
        describe_fn,
        mc,
        match_fn=match_fn,
        match_batched_fn=match_batched_fn,
        descriptor_tag=descriptor_tag,
        **common,
      )
    refined = None
    if conf.refine.enabled:
      refined = timed(
        "refine",
        refine_matches,
        seq,
        kp,
        raw,
        out / "refined_keypoints.h5",
        describe_fn,
        conf.refine,
        conf.database,
        descriptor_tag=descriptor_tag,
        describe_batch_size=mc.describe_batch_size,
        **common,
      )
    paths = (seq, kp, raw, db, out / "features.h5", out / "matches.h5")
    timed(
      "database",
      build_database,
      *paths,
      camera=camera,
      conf=conf.database,
      refined_path=refined if conf.refine.verify == "refined" else None,
      **common,
    )
    timed(
      "verification",
      verify_database,
      db,
      seed=conf.seed,
      num_threads=conf.num_threads,
      options=verification_options,
      **colmap,
    )
    if refined is not None and conf.refine.verify == "merged":
      mapping_db = out / "database_refined.db"
      timed("refined database", refined_database, db, refined, mapping_db, overwrite=overwrite)
  motion = check_motion(db, mapc.min_motion)  # a static camera: an error here, not a bad model
  mapping_kw = dict(
    seed=conf.seed,
    num_threads=conf.num_threads,
    fix_intrinsics=fix,
    options=mapper_options,
    mapper=mapc.mapper,
    retries=mapc.retries,
    retry_below=mapc.retry_below,
    **colmap,
  )
  sparse = timed("mapping", run_mapping, mapping_db, seq / "images", out, **mapping_kw)
  info = mapping_info(out)
  fallback = None
  if mapping_db != db and info.get("registered", 0) < min_registered(mapc.retry_below, len(names)):
    # the refined keypoints registered too few frames: map the unrefined ones too, keep the better
    alt = out / "unrefined"
    timed("mapping, unrefined", run_mapping, db, seq / "images", alt, **mapping_kw)
    alt_info = mapping_info(alt)
    fallback = alt_info.get("registered", 0) > info.get("registered", 0)
    if fallback:
      logger.warning(
        "%s: the refined keypoints registered %d/%d frames, the unrefined %d: keeping those",
        seq,
        info.get("registered", 0),
        len(names),
        alt_info["registered"],
      )
      remove_output(sparse)
      shutil.copytree(alt / "sparse", sparse)
      info = alt_info
  rec = load_model(sparse)
  stats = reconstruction_stats(rec, len(names), load_ground_truth(seq))
  stats.update(
    method=method,
    sequence=str(seq),
    database=database_summary(db),
    timings=timings,
    mapping_seed=info.get("seed_used", conf.seed),
    mapping_attempts=info.get("attempts", 1),
    mapping_init=info.get("init_options", {}),
    models=info.get("model_sizes", []),
    **motion,
    **probe,
  )
  if info.get("crashes"):  # attempts COLMAP's mapper crashed in (their signals)
    stats["mapping_crashes"] = info["crashes"]
  verified = stamp_path(db.with_name(db.name + ".verified"))
  if verified.is_file():  # verification retried without stationary matches after a crash
    stats["stationary_filtered"] = json.loads(verified.read_text()).get(
      "stationary_filtered", False
    )
  if method in ("dense", "dense_sift") and conf.refine.enabled:
    stats["refine"] = json.loads(stamp_path(out / "refined_keypoints.h5").read_text())["stats"]
    stats["refine_fallback"] = bool(fallback)  # the model is the unrefined keypoints'
  if method != "colmap_sift":
    keys = pairs_info(out / "pairs.txt").get("keyframes")
    stats["keyframes"] = None if keys is None else len(keys)
    stats["pairs"] = sum(1 for _ in (out / "pairs.txt").open())
  if export and rec is not None:
    stats["ply"] = str(export_ply(rec, out / "points.ply"))
    if overlay_image is None:
      reg = sorted(rec.image(i).name for i in rec.reg_image_ids())
      overlay_image = reg[len(reg) // 2]
    stats["overlay"] = str(
      save_reprojection_overlay(rec, seq, overlay_image, out / "reprojection.png")
    )
    stats["trajectory"] = str(save_trajectory_view(rec, out / "trajectory.png"))
  stats[FORMAT_KEY] = FORMAT_VERSION
  stats["params"] = dict(
    keypoints=kc.method,
    grid_step=kc.grid_step,
    window=pc.window,
    adaptive=mc.adaptive,
    window_falloff=mc.window_falloff,
    cycle_threshold=mc.cycle_threshold,
    matcher=mc.matcher,
    precision=mc.precision,
    seed=conf.seed,
    num_threads=conf.num_threads,
    intrinsics_fixed=fix,
    camera=None if camera is None else dict(model=camera.model_name, params=list(camera.params)),
    mask_margin=kc.mask_margin,
    target_mask_margin=mc.target_mask_margin,
    descriptor_tag=descriptor_tag,
    subpixel=mc.subpixel,
    refine=conf.refine.enabled and method in ("dense", "dense_sift"),
    bidirectional=pc.bidirectional,
    threshold_scale=mapc.threshold_scale,
    mapper=mapc.mapper,
    mapping_retries=mapc.retries,
    mapper_options=mapper_options,
    verification_options=verification_options,
  )
  stats["conf"] = conf.to_dict()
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
