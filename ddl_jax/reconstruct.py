r"""Reconstruct a video (or a folder of frames) in one command: dense matches -> COLMAP model.

  python -m ddl_jax.reconstruct INPUT OUT [--model SPEC] [--every K] [--max-frames N]
                                [--size HxW] [--mask auto|none|PATH] [--refine|--no-refine]
                                [--camera CALIBRATION | --fov DEG] [-v]

INPUT: a video file OpenCV reads (mp4, avi, mov, ...) or a folder of frames. OUT gets:

  frames/          the frames taken (images/, mask.png when there is a field of view)
  sparse/0/        the COLMAP model (cameras, images, points3D .bin): the largest, when
                   the frames fall apart into several (summary.json's models; the others
                   are in sfm/models/)
  points.ply       its 3D points, coloured
  reprojection.png one frame with the model's points reprojected into it
  trajectory.png   a top view of the model: the camera path and the points
  summary.json     frames, registered, unregistered (the frames the model does not hold),
                   points, track length, reprojection error, seconds
                   per stage, the model's weights digest, motion (the most moving frame
                   pair's median match displacement over the image diagonal; a camera
                   that does not move stops the run before mapping), motion_probe (the same
                   measured on a few frame pairs before matching; it stops a static camera
                   sooner), camera (the model's intrinsics, their source: --camera,
                   --fov or estimated by COLMAP, whether held fixed, the horizontal
                   field of view), stationary_filtered (COLMAP's
                   verification crashed on matches that do not move, e.g. a static camera,
                   and ran again without them)
  colmap.log       COLMAP's own messages (shown in the terminal with -v)
  sfm/             the pipeline's stage files (keypoints, matches, database; rerun skips them)

Rerunning the same command skips finished stages. Bad input gets one line naming it and
exit status 2.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

from ddl_jax.errors import DDLError, SequenceError

FORMAT_VERSION = 1


def _trained_area(spec: str) -> int | None:
  """Pixels per frame the model was trained at, when its metadata says (shipped models)."""
  if spec != "pretrained":
    return None
  from ddl_jax.pretrained import info

  data = info().get("training_config", {}).get("data", {})
  h, w = data.get("image_height"), data.get("image_width")
  if not (h and w):
    synth = data.get("synthetic", {})
    h, w = synth.get("height"), synth.get("width")
  return int(h) * int(w) if h and w else None


def _frame_conf(args, stride: int):
  from ddl_jax import video

  size = video.parse_size(args.size)
  conf = video.FrameConf(
    every=args.every, max_frames=args.max_frames, size=size, mask=args.mask, stride=stride
  )
  conf.check()
  if size is None:  # the model's training resolution (aspect kept), or the input's own
    shape = video.first_frame_shape(args.input)
    size = video.default_size(shape, stride, _trained_area(args.model))
    conf = video.FrameConf(
      every=args.every, max_frames=args.max_frames, size=size, mask=args.mask, stride=stride
    )
  return conf


def _input_camera(input_path, camera, fov):
  """The `CameraSpec` of the input frames from `--camera` / `--fov`, or None (COLMAP's guess)."""
  if camera is None and fov is None:
    return None
  if camera is not None and fov is not None:
    raise SequenceError("--camera and --fov: give one of them")
  from ddl_jax import intrinsics, video
  from ddl_jax.geometry import CameraSpec

  shape = video.first_frame_shape(input_path)
  if isinstance(camera, CameraSpec):
    return intrinsics.at_size(camera, shape, f"{camera.model} {camera.width}x{camera.height}")
  if fov is not None:
    return intrinsics.fov_camera(fov, shape)
  return intrinsics.read_camera(camera, shape)


def _camera_summary(stats: dict, given: str, rec) -> dict:
  """summary.json's camera: the kept model's (`rec`, a pycolmap.Reconstruction or None)
  intrinsics (else those given), where they came from (`given`), whether they were held
  fixed, the horizontal field of view."""
  import math

  cam = (stats.get("params") or {}).get("camera") or {}
  out = {"source": given, "fixed": bool((stats.get("params") or {}).get("intrinsics_fixed"))}
  if rec is not None:
    c = rec.cameras[sorted(rec.cameras)[0]]
    cam = {"model": c.model_name, "params": [float(v) for v in c.params]}
    out["fov_deg"] = round(math.degrees(2 * math.atan(0.5 * c.width / c.focal_length_x)), 2)
  return {**cam, **out}


def _copy_outputs(stats: dict, sfm_dir: Path, out: Path) -> dict:
  """OUT/sparse/0, points.ply, reprojection.png and trajectory.png from the pipeline's folder."""
  paths = {}
  src_model = sfm_dir / "sparse"
  if src_model.is_dir() and any(src_model.iterdir()):
    dst = out / "sparse" / "0"
    tmp = out / "sparse" / ".0.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src_model, tmp)
    shutil.rmtree(dst, ignore_errors=True)
    tmp.rename(dst)
    paths["sparse"] = str(dst)
  for key, name in (
    ("ply", "points.ply"),
    ("overlay", "reprojection.png"),
    ("trajectory", "trajectory.png"),
  ):
    if stats.get(key) and Path(stats[key]).is_file():
      shutil.copyfile(stats[key], out / name)
      paths[key] = str(out / name)
  return paths


def _unregistered(frames_dir: Path, rec) -> list[str]:
  """The frames (names in frames_dir/images) the kept model `rec` (or None) did not register."""
  from ddl_jax.sequences import list_images

  names = list_images(frames_dir)
  if rec is None:
    return names
  registered = {rec.images[i].name for i in rec.reg_image_ids()}
  return [n for n in names if n not in registered]


def _ranges(names: list[str]) -> str:
  """'3, 7-9' from frame names '00000003.png', ... (their numbers, in order)."""
  nums = sorted(int(Path(n).stem) for n in names)
  parts, start = [], None
  for k, v in enumerate(nums):
    start = v if start is None else start
    if k + 1 == len(nums) or nums[k + 1] != v + 1:
      parts.append(str(v) if v == start else f"{start}-{v}")
      start = None
  return ", ".join(parts)


def reconstruct(
  input_path,
  out_dir,
  model: str = "pretrained",
  frames=None,
  sfm_conf=None,
  verbose: bool = False,
  progress: bool = True,
  camera=None,
  fov: float | None = None,
) -> dict:
  """Frames -> dense SfM -> `OUT/summary.json`; returns the summary dict.

  `frames`: a `ddl_jax.video.FrameConf` (None: every frame at the input's size rounded to
  the network stride). `sfm_conf`: a `ddl_jax.sfm.SfMConf` (None: `SfMConf.named("video")`).
  `camera`: the input's intrinsics, held fixed: a `--camera` value (`ddl_jax.intrinsics`)
  or a `ddl_jax.geometry.CameraSpec` of the input's size; `fov`: the horizontal field of
  view (deg) of a pinhole camera centred on the frames, held fixed. Neither: COLMAP
  estimates the focal length from its guess (about 45 deg across).
  SequenceError / CheckpointError naming the input on bad input; SequenceError when COLMAP
  registers no view (summary.json is written all the same).
  """
  from ddl_jax import checkpoints, describers, intrinsics, video
  from ddl_jax.sfm import SfMConf, run_sfm
  from ddl_jax.sfm.common import remove_output

  out = Path(out_dir).absolute()
  if out.exists() and not out.is_dir():
    raise SequenceError(f"{out_dir}: exists and is not a folder (OUT must be a folder)")
  loaded = checkpoints.load(model)  # a bad model spec fails before any work
  input_camera = _input_camera(input_path, camera, fov)  # so does a bad camera
  stride = 2 ** len(loaded[0].down_blocks)
  frames = frames or video.FrameConf(stride=stride)
  timings = {}
  t0 = time.perf_counter()
  created = not out.exists()
  out.mkdir(parents=True, exist_ok=True)
  frames_dir = out / "frames"
  before = (frames_dir / video.STAMP).read_text() if (frames_dir / video.STAMP).is_file() else None
  try:
    video.extract_frames(input_path, frames_dir, frames, progress=progress)
  except BaseException:
    if created and not any(out.iterdir()):  # bad input: no empty OUT left behind
      out.rmdir()
    raise
  if (frames_dir / video.STAMP).read_text() != before:  # other frames: the stage files are stale
    remove_output(out / "sfm")
  for name in ("summary.json", "sparse", "points.ply", "reprojection.png", "trajectory.png"):
    remove_output(out / name)
  timings["frames"] = round(time.perf_counter() - t0, 3)
  describe_fn = describers.model_describe_fn(*loaded, name=model)
  sfm_conf = sfm_conf or SfMConf.named("video")
  frames_cam = None
  if input_camera is not None:
    size = json.loads((frames_dir / video.STAMP).read_text())["size"]
    t = video.fit_transform((input_camera.height, input_camera.width), tuple(size))
    frames_cam = intrinsics.frames_camera(input_camera, t).to_pycolmap()
  stats = run_sfm(
    frames_dir,
    out / "sfm",
    method="dense",
    conf=sfm_conf,
    describe_fn=describe_fn,
    camera=frames_cam,
    log_file=out / "colmap.log",
    verbose=verbose,
    progress=progress,
  )
  timings.update(stats.get("timings", {}))
  paths = _copy_outputs(stats, out / "sfm", out)
  import pycolmap  # (here, as in the helpers: after ddl_jax.sfm, which orders its loading)

  kept = pycolmap.Reconstruction(paths["sparse"]) if paths.get("sparse") else None
  summary = {
    "format_version": FORMAT_VERSION,
    "input": str(Path(input_path).absolute()),
    "model": model,
    "model_digest": getattr(describe_fn, "descriptor_tag", "").rsplit("#", 1)[-1],
    "frames": int(stats["total"]),
    "size": json.loads((frames_dir / video.STAMP).read_text())["size"],
    "registered": int(stats["registered"]),
    "points": int(stats["points"]),
    "track_length": stats.get("track_length"),
    "mean_reprojection_error": stats.get("mean_reprojection_error"),
    "stationary_filtered": bool(stats.get("stationary_filtered", False)),
    "motion": stats.get("motion"),
    "motion_probe": stats.get("motion_probe"),
    "mapping_crashes": list(stats.get("mapping_crashes", [])),
    "models": list(stats.get("models", [])),
    "camera": _camera_summary(
      stats,
      "--camera" if camera is not None else "--fov" if fov is not None else "estimated",
      kept,
    ),
    "unregistered": _unregistered(frames_dir, kept),
    "seconds": timings,
    "total_seconds": round(time.perf_counter() - t0, 1),
    "paths": {"frames": str(frames_dir), **paths, "colmap_log": str(out / "colmap.log")},
  }
  tmp = out / ".summary.json.tmp"
  tmp.write_text(json.dumps(summary, indent=1))
  tmp.replace(out / "summary.json")
  if not summary["registered"]:
    raise SequenceError(
      f"{input_path}: COLMAP registered no view of the {summary['frames']} frames "
      f"(see {out / 'colmap.log'}); try more frames with more camera motion (--every)"
    )
  return summary


def format_summary(s: dict) -> str:
  """The lines printed at the end of a run."""
  p = s["paths"]
  err = s.get("mean_reprojection_error")
  lines = [
    f"registered {s['registered']}/{s['frames']} frames ({s['size'][0]}x{s['size'][1]}), "
    f"{s['points']} points, mean track length {s['track_length'] or 0:.2f}, "
    f"mean reprojection error {err if err is None else f'{err:.2f}'} px, {s['total_seconds']:.0f} s",
  ]
  for key, label in (
    ("sparse", "COLMAP model"),
    ("ply", "point cloud"),
    ("overlay", "reprojection"),
    ("trajectory", "top view"),
    ("colmap_log", "COLMAP log"),
  ):
    if key in p:
      lines.append(f"  {label + ':':<14} {p[key]}")
  missing = s.get("unregistered", [])
  if missing:  # by number, as in frames/images
    lines.append(
      f"  {'unregistered:':<14} frame(s) {_ranges(missing)} of {Path(p['frames']) / 'images'}"
    )
  cam = s.get("camera") or {}
  if cam.get("fov_deg") is not None:
    how = "estimated by COLMAP" if cam["source"] == "estimated" else f"{cam['source']}, fixed"
    hint = "; known? --camera or --fov" if missing and cam["source"] == "estimated" else ""
    lines.append(f"  {'camera:':<14} {cam['model']}, {cam['fov_deg']:.1f} deg across ({how}){hint}")
  others = s.get("models", [])[1:]
  if others:  # frames that did not connect to the kept model: reconstructed apart, not lost
    sizes = ", ".join(str(n) for n in others)
    lines.append(
      f"  {len(others)} more model(s) of {sizes} frames, not joined to this one: "
      f"{Path(p['frames']).parent / 'sfm' / 'models'}"
    )
  lines.append(f"  {'summary:':<14} {Path(p['frames']).parent / 'summary.json'}")
  return "\n".join(lines)


def _sfm_conf(args):
  from ddl_jax.sfm import SfMConf

  conf = SfMConf.named("video")
  if args.grid_step is not None:
    conf = conf.replace(keypoints=dict(grid_step=args.grid_step))
  if args.window is not None:
    conf = conf.replace(pairs=dict(window=args.window))
  if args.refine is not None:
    conf = conf.replace(refine=dict(enabled=args.refine))
  if args.min_motion is not None:
    conf = conf.replace(mapping=dict(min_motion=args.min_motion))
  if args.saturation is not None:
    conf = conf.replace(matching=dict(saturation=args.saturation))
  return conf


def main(argv=None) -> int:
  p = argparse.ArgumentParser(
    prog="python -m ddl_jax.reconstruct", description=__doc__.split("\n\n")[0]
  )
  p.add_argument("input", help="video file (mp4, avi, ...) or folder of frames")
  p.add_argument("out", help="output folder")
  p.add_argument("--model", default="pretrained", help="model spec (default: the shipped model)")
  p.add_argument("--every", type=int, default=1, help="take every K-th frame")
  p.add_argument("--max-frames", type=int, default=0, help="at most N frames (0: all)")
  p.add_argument(
    "--size",
    default=None,
    help="HxW of the frames, multiples of the network stride; frames are scaled and "
    "centre-cropped to it (default: near the model's training area and the input's aspect "
    "ratio, or the input size)",
  )
  p.add_argument("--mask", default="auto", help="auto (find a dark border), none, or a mask image")
  p.add_argument(
    "--grid-step",
    type=int,
    default=None,
    help="px between source points (default 2; larger is faster and sparser)",
  )
  p.add_argument(
    "--window", type=int, default=None, help="match frames at most this many apart (default 19)"
  )
  p.add_argument(
    "--refine",
    action=argparse.BooleanOptionalAction,
    default=None,
    help="featuremetric keypoint adjustment of the dense matches before mapping "
    "(default: the video conf's)",
  )
  p.add_argument(
    "--min-motion",
    type=float,
    default=None,
    help="share of the image diagonal the matched points must move in some frame pair, else "
    "the run stops with an error before mapping: the camera does not move (default 0.007; 0: "
    "map anyway)",
  )
  p.add_argument(
    "--saturation",
    type=int,
    default=None,
    help="pixels whose every channel reaches this value (over-exposed: highlights, glare) are "
    "not matched (default 250; 0: match them)",
  )
  p.add_argument(
    "--camera",
    default=None,
    help="the input's calibration, held fixed: an OpenCV calibration file (.yml/.xml/.json: "
    "camera_matrix, distortion_coefficients, image_width/height), a COLMAP model folder or "
    "cameras.txt, or 'MODEL WIDTH HEIGHT PARAMS...' (COLMAP's text form; default: COLMAP "
    "estimates the focal length)",
  )
  p.add_argument(
    "--fov",
    type=float,
    default=None,
    help="the horizontal field of view in degrees, when that is all that is known (a pinhole "
    "camera centred on the frames, held fixed)",
  )
  p.add_argument("-v", "--verbose", action="store_true", help="show COLMAP's messages")
  args = p.parse_args(argv)
  try:
    from ddl_jax import checkpoints

    model, _ = checkpoints.load(args.model)
    conf = _frame_conf(args, 2 ** len(model.down_blocks))
    summary = reconstruct(
      args.input,
      args.out,
      args.model,
      conf,
      _sfm_conf(args),
      verbose=args.verbose,
      camera=args.camera,
      fov=args.fov,
    )
  except (DDLError, FileNotFoundError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print(format_summary(summary))
  return 0


if __name__ == "__main__":
  sys.exit(main())
