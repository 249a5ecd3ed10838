"""COLMAP calls in a child process: a crash inside COLMAP becomes an error, not the end of the program.

Some of COLMAP's native solvers crash (segmentation fault) on degenerate input: the
two-view geometry of frames that barely move (a static camera, frozen frames) can kill the
process inside PoseLib's shared-focal relative-pose solver. `run_isolated` runs one
function in a fresh Python process, which inherits the descriptors 1 and 2 (so
`ddl_jax.sfm.output.colmap_output` still sends its output to the log), and reports how it
ended. The workers the SfM stages run that way (`verify_worker`, `sift_match_worker`,
`map_worker`, with its initial-pair test `initial_pair_search`) and the option builders
they share with the stages live here too, so a child imports only this module and
pycolmap. A worker can report progress to the parent as lines on a pipe (`run_isolated`'s
`events`): the mapper's progress bar is drawn by the parent, on whatever stream the
parent's bars use.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Callable

_CHILD = """
import importlib, json, sys
module, name = sys.argv[1].split(":")
try:
  getattr(importlib.import_module(module), name)(**json.loads(sys.argv[2]))
except BaseException as e:
  with open(sys.argv[3], "w") as f:
    f.write(f"{type(e).__name__}: {e}")
  sys.exit(3)
"""


class ChildCrash(RuntimeError):
  """The child process was killed by a signal (`signal_name`, e.g. 'SIGSEGV')."""

  def __init__(self, target: str, returncode: int):
    self.returncode = returncode
    try:
      self.signal_name = signal.Signals(-returncode).name
    except ValueError:
      self.signal_name = f"signal {-returncode}"
    super().__init__(f"{target} crashed ({self.signal_name})")


def run_isolated(
  target: str, kwargs: dict | None = None, events: Callable[[str], None] | None = None
) -> None:
  """Call `target` ('package.module:function') with `kwargs` (JSON values) in a child process.

  events: called in this process with each line the child writes to the descriptor it
  gets as keyword `events_fd` (a pipe; e.g. progress). Returns when the child returned.
  Raises `ChildCrash` when a signal ended the child, and RuntimeError with the child's
  exception ('TypeName: message') when it raised.
  """
  fd, err_path = tempfile.mkstemp(prefix="ddl_child_", suffix=".txt")
  os.close(fd)
  kwargs = dict(kwargs or {})
  read_fd = write_fd = None
  try:
    if events is not None:
      read_fd, write_fd = os.pipe()
      kwargs["events_fd"] = write_fd
    proc = subprocess.Popen(
      [sys.executable, "-c", _CHILD, target, json.dumps(kwargs), err_path],
      pass_fds=() if write_fd is None else (write_fd,),
    )
    if write_fd is not None:
      os.close(write_fd)  # the child holds the write end: end of file when it ends
      write_fd = None
      try:
        with os.fdopen(read_fd, "r") as lines:
          read_fd = None
          for line in lines:
            events(line.rstrip("\n"))
      except BaseException:
        proc.kill()
        proc.wait()
        raise
    returncode = proc.wait()
    if returncode < 0:
      raise ChildCrash(target, returncode)
    if returncode != 0:
      message = Path(err_path).read_text().strip() or f"exit status {returncode}"
      raise RuntimeError(f"{target}: {message}")
  finally:
    for f in (read_fd, write_fd):
      if f is not None:
        os.close(f)
    Path(err_path).unlink(missing_ok=True)


def without_stationary(options: dict | None) -> dict:
  """TwoViewGeometryOptions overrides that also drop the matches moving less than the RANSAC
  error (COLMAP's `filter_stationary_matches`; COLMAP's default error 4 px if not given)."""
  options = dict(options or {})
  options.update(
    filter_stationary_matches=True,
    stationary_matches_max_error=float(options.get("ransac.max_error", 4.0)),
  )
  return options


def verify_isolated(target: str, kwargs: dict, options: dict | None, reset) -> str | None:
  """Run a COLMAP verification `target(**kwargs, options=options)` in a child; if COLMAP
  crashes, call `reset()` (clear what it wrote) and run it once more with
  `without_stationary(options)` (the solver's crashes come from matches that do not move).

  Returns None, or the first crash's signal name when the second run was needed. Raises
  `ChildCrash` when that crashed too.
  """
  try:
    run_isolated(target, {**kwargs, "options": dict(options or {})})
    return None
  except ChildCrash as e:
    first = e.signal_name
  reset()
  run_isolated(target, {**kwargs, "options": without_stationary(options)})
  return first


def set_fields(obj, overrides: dict | None, what: str):
  """Apply {'a': v, 'ransac.max_error': v} style overrides to a pycolmap options object."""
  for key, value in (overrides or {}).items():
    target = obj
    parts = key.split(".")
    for p in parts[:-1]:
      target = getattr(target, p)
    if not hasattr(target, parts[-1]):
      raise ValueError(f"{what} has no option {key!r}")
    setattr(target, parts[-1], value)
  return obj


def two_view_options(seed: int = 0, num_threads: int = 2, overrides: dict | None = None):
  """pycolmap.TwoViewGeometryOptions with a seeded RANSAC (+ dotted-name overrides)."""
  import pycolmap

  opts = pycolmap.TwoViewGeometryOptions()
  opts.ransac.random_seed = seed
  opts.ransac.num_threads = 1
  return set_fields(opts, overrides, "TwoViewGeometryOptions")


def verify_worker(db_path: str, seed: int, num_threads: int, options: dict) -> None:
  """Geometric verification of db_path in place (`ddl_jax.sfm.verify_database`'s child)."""
  import pycolmap

  pycolmap.set_random_seed(seed)
  vopts = pycolmap.GeometricVerifierOptions()
  vopts.num_threads = num_threads
  pycolmap.geometric_verification(
    db_path,
    verifier_options=vopts,
    two_view_geometry_options=two_view_options(seed, num_threads, options),
  )


def sift_match_worker(
  db_path: str, matcher: str, window: int, seed: int, num_threads: int, options: dict
) -> None:
  """COLMAP's SIFT matching and verification of db_path (`colmap_sift_database`'s child)."""
  import pycolmap

  pycolmap.set_random_seed(seed)
  match = pycolmap.FeatureMatchingOptions()
  match.num_threads = num_threads
  match.use_gpu = False
  tvg = two_view_options(seed, num_threads, options)
  if matcher == "sequential":
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = window
    pairing.quadratic_overlap = False
    pairing.num_threads = num_threads
    pycolmap.match_sequential(
      db_path,
      matching_options=match,
      pairing_options=pairing,
      verification_options=tvg,
      device=pycolmap.Device.cpu,
    )
  else:
    pycolmap.match_exhaustive(
      db_path, matching_options=match, verification_options=tvg, device=pycolmap.Device.cpu
    )


def mapper_options(
  seed: int = 0, num_threads: int = 2, fix_intrinsics: bool = False, overrides: dict | None = None
):
  """pycolmap.IncrementalPipelineOptions: seeded, threads, optional constant intrinsics.

  overrides: dotted names, e.g. {'mapper.init_min_tri_angle': 8.0, 'min_model_size': 3}.
  """
  import pycolmap

  opts = pycolmap.IncrementalPipelineOptions()
  opts.random_seed = seed
  opts.num_threads = num_threads
  opts.mapper.random_seed = seed
  opts.mapper.num_threads = num_threads
  opts.triangulation.random_seed = seed
  if fix_intrinsics:
    opts.ba_refine_focal_length = False
    opts.ba_refine_principal_point = False
    opts.ba_refine_extra_params = False
    opts.mapper.abs_pose_refine_focal_length = False
    opts.mapper.abs_pose_refine_extra_params = False
  return set_fields(opts, overrides, "IncrementalPipelineOptions")


def global_mapper_options(
  seed: int = 0, num_threads: int = 2, fix_intrinsics: bool = False, overrides: dict | None = None
):
  """pycolmap.GlobalPipelineOptions: seeded, threads, CPU solvers, optional constant intrinsics.

  overrides: dotted names, e.g. {'mapper.ba_num_iterations': 5}.
  """
  import pycolmap

  opts = pycolmap.GlobalPipelineOptions()
  opts.random_seed = seed
  opts.num_threads = num_threads
  m = opts.mapper
  m.random_seed = seed
  m.num_threads = num_threads
  m.rotation_averaging.random_seed = seed
  m.global_positioning.random_seed = seed
  m.retriangulation.random_seed = seed
  m.global_positioning.use_gpu = False  # CPU solvers: no CUDA needed, as for the incremental mapper
  m.bundle_adjustment.ceres.use_gpu = False
  if fix_intrinsics:
    m.bundle_adjustment.refine_focal_length = False
    m.bundle_adjustment.refine_principal_point = False
    m.bundle_adjustment.refine_extra_params = False
  return set_fields(opts, overrides, "GlobalPipelineOptions")


def last_init_thresholds(opts) -> tuple[float, int]:
  """(min triangulation angle deg, min inliers) of the last initial-pair search COLMAP's
  incremental pipeline makes when it finds none: from its `mapper.init_*` values it halves
  the inlier count, then the angle, twice (16 deg, 100 -> 4 deg, 25)."""
  return opts.mapper.init_min_tri_angle / 4, opts.mapper.init_min_num_inliers // 2 // 2


def initial_pair_search(db_path: str, opts, num_threads: int = 2) -> dict:
  """Whether COLMAP's incremental mapper, run with `opts` (`mapper_options`), can find an
  initial image pair in the verified database db_path, even at its most relaxed thresholds
  (`last_init_thresholds`); on `num_threads` threads (<= 0: one per core).

  It makes COLMAP's own test of each candidate pair, in both directions (the mapper's
  threads may try either): the calibrated two-view geometry of the pair's verified matches
  (ordered as COLMAP's correspondence graph gives them; RANSAC seeded and with the mapper's
  error), then its pose, kept when it has enough inliers, little forward motion and a large
  enough median triangulation angle. Pairs are tried by decreasing median match motion and
  the search stops at the first that passes. Returns {possible, tests (pair directions
  tried), max_tri_angle (deg, over those), min_tri_angle, min_inliers}.
  """
  import threading
  from concurrent.futures import ThreadPoolExecutor

  import numpy as np
  import pycolmap

  min_angle, min_inliers = last_init_thresholds(opts)
  db = pycolmap.Database.open(db_path)
  try:
    images = {im.image_id: im for im in db.read_all_images()}
    cameras = {c.camera_id: c for c in db.read_all_cameras()}
    points = {i: db.read_keypoints(i)[:, :2].astype(np.float64) for i in images}
    pair_ids, geometries = db.read_two_view_geometries()
  finally:
    db.close()
  tests = []  # (median motion, image a, image b, matches a -> b)
  for pair_id, geometry in zip(pair_ids, geometries):
    matches = np.asarray(geometry.inlier_matches, dtype=np.uint32).reshape(-1, 2)
    if len(matches) < min_inliers:
      continue
    a, b = pycolmap.pair_id_to_image_pair(pair_id)
    motion = np.median(np.linalg.norm(points[a][matches[:, 0]] - points[b][matches[:, 1]], axis=1))
    tests.append((motion, a, b, matches))
  tests.sort(key=lambda t: -t[0])
  two_view = pycolmap.TwoViewGeometryOptions()
  two_view.ransac.min_num_trials = 30
  two_view.ransac.max_error = opts.mapper.init_max_error
  two_view.ransac.random_seed = opts.mapper.random_seed
  found, angles, tried = threading.Event(), [], []

  def passes(test) -> bool:
    _, a, b, matches = test
    for i, j, m in ((a, b, matches), (b, a, matches[:, ::-1])):
      if found.is_set():
        return False
      tried.append((i, j))
      m = np.ascontiguousarray(m[np.argsort(m[:, 0], kind="stable")])
      cam_i, cam_j = cameras[images[i].camera_id], cameras[images[j].camera_id]
      g = pycolmap.estimate_calibrated_two_view_geometry(
        cam_i, points[i], cam_j, points[j], m, two_view
      )
      if not pycolmap.estimate_two_view_geometry_pose(cam_i, points[i], cam_j, points[j], g):
        continue
      angles.append(float(np.degrees(g.tri_angle)))
      if (
        len(g.inlier_matches) >= min_inliers
        and abs(g.cam2_from_cam1.translation[2]) < opts.mapper.init_max_forward_motion
        and g.tri_angle > np.radians(min_angle)
      ):
        found.set()
        return True
    return False

  with ThreadPoolExecutor(num_threads if num_threads > 0 else os.cpu_count()) as pool:
    list(pool.map(passes, tests))
  return dict(
    possible=found.is_set(),
    tests=len(tried),
    max_tri_angle=max(angles, default=None),
    min_tri_angle=min_angle,
    min_inliers=min_inliers,
  )


def map_worker(
  mapper: str,
  db_path: str,
  image_dir: str,
  models_dir: str,
  seed: int,
  num_threads: int,
  fix_intrinsics: bool,
  options: dict,
  events_fd: int | None = None,
  skip_hopeless: bool = False,
) -> None:
  """One run of COLMAP's mapper ('incremental' or 'global') into models_dir/<k>
  (`ddl_jax.sfm.run_mapping`'s child). With `events_fd`, the incremental mapper's callbacks
  write 'initial' (an initial pair) and 'next' (one more image) lines to it.

  skip_hopeless (incremental): first make COLMAP's initial-pair test on every pair
  (`initial_pair_search`); when no pair can pass it, write no model (and a 'hopeless {...}'
  line with the search's result) instead of running the mapper, whose searches at each of
  its relaxed thresholds would all fail.
  """
  import pycolmap

  events = None if events_fd is None else os.fdopen(events_fd, "w", buffering=1)
  pycolmap.set_random_seed(seed)
  if mapper == "global":
    opts = global_mapper_options(seed, num_threads, fix_intrinsics, options)
    models = pycolmap.global_mapping(db_path, image_dir, models_dir, opts)
  else:
    opts = mapper_options(seed, num_threads, fix_intrinsics, options)
    if skip_hopeless:
      try:
        search = initial_pair_search(db_path, opts, num_threads)
      except Exception as e:  # the mapper's own searches decide, as without the test
        print(f"ddl_jax: initial-pair test failed ({type(e).__name__}: {e}); mapping", flush=True)
        search = {"possible": True}
      if not search["possible"]:
        print(
          f"ddl_jax: no image pair passes COLMAP's initial-pair test at its most relaxed "
          f"thresholds ({search['min_tri_angle']:g} deg, {search['min_inliers']} inliers; "
          f"largest triangulation angle {search['max_tri_angle'] or 0:.2f} deg in "
          f"{search['tests']} tests): mapper not run",
          flush=True,
        )
        if events is not None:
          events.write("hopeless " + json.dumps(search) + "\n")
          events.close()
        return
    hooks = {}
    if events is not None:
      hooks = dict(
        initial_image_pair_callback=lambda: events.write("initial\n"),
        next_image_callback=lambda: events.write("next\n"),
      )
    models = pycolmap.incremental_mapping(db_path, image_dir, models_dir, opts, **hooks)
  for k, rec in models.items():  # the models on disk are the result: write any COLMAP did not
    path = Path(models_dir) / str(k)
    if not (path / "points3D.bin").exists():
      path.mkdir(parents=True, exist_ok=True)
      rec.write(path)
  if events is not None:
    events.close()
