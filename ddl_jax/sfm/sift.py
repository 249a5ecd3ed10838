"""SIFT baselines: DoG + OpenCV SIFT + mutual nearest neighbour; COLMAP's own SIFT; dense SIFT.

* `match_sift` (method 'sift'): the paper's local-descriptor baseline. The DoG keypoints of
  stage 1 (same paper parameters, one orientation per location) get OpenCV SIFT
  descriptors; every in-window pair is matched by mutual nearest neighbour (optionally a
  ratio test). Output: the raw matches file of `dense.py` with kind 'sift' (float32 points).
* `colmap_sift_database` (method 'colmap_sift'): `pycolmap.extract_features` +
  `pycolmap.match_sequential` (overlap = window, not quadratic) or `match_exhaustive`,
  which also run COLMAP's geometric verification.
(Dense SIFT, a SIFT-like descriptor map for the dense methods, is in `ddl_jax.describers`.)
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from ddl_jax.colmap_child import ChildCrash, set_fields, verify_isolated
from ddl_jax.errors import SequenceError
from ddl_jax.sequences import list_images, load_image

from .common import (
  is_done,
  logger,
  remove_output,
  write_stamp,
)
from .conf import ColmapSiftConf, MatchConf
from .database import open_database
from .dense import _open_partial, _write_pair, upstream_params
from .keypoints import DOG_PARAMS, cv_keypoints, opencv_sift, to_gray
from .output import LOG_NAME, bar, colmap_output
from .pairs import read_pairs

STAGE = "sift_matches"
COLMAP_STAGE = "colmap_sift_database"


# ----------------------------------------------------------------------------- OpenCV SIFT + MNN


def sift_descriptors(image: np.ndarray, feats: dict, dog_params: dict | None = None) -> np.ndarray:
  """OpenCV SIFT descriptors (K, 128) float32 (unit L2) at the keypoints of `feats`.

  image (H, W, 3) uint8; feats: a keypoints-file group (keypoints, size, angle, response,
  octave). Raises if OpenCV drops keypoints (the order must match the file).
  """
  kps = cv_keypoints(feats)
  if not kps:
    return np.zeros((0, 128), np.float32)
  sift = opencv_sift(**{**DOG_PARAMS, **(dog_params or {})})
  kps_out, desc = sift.compute(to_gray(image), kps)
  if desc is None or len(kps_out) != len(kps):
    raise RuntimeError(
      f"OpenCV SIFT returned {0 if desc is None else len(desc)} descriptors "
      f"for {len(kps)} keypoints"
    )
  desc = desc.astype(np.float32)
  return desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)


def _argmax_columns(sim: np.ndarray) -> np.ndarray:
  """np.argmax(sim, axis=0) (first maximum of each column), without numpy's transposed copy.

  numpy's arg-max along the outer axis copies the (K0, K1) matrix transposed, which takes
  seconds for ten thousand keypoints; a column maximum is a fast reduction, and the first
  row attaining it is found among the (few) entries equal to it (row-major order).
  """
  colmax = sim.max(axis=0)
  rows, cols = np.nonzero(sim == colmax)
  _, first = np.unique(cols, return_index=True)
  if len(first) != sim.shape[1]:  # a column without a hit (NaN): numpy's own rule
    return np.argmax(sim, axis=0)
  out = np.empty(sim.shape[1], np.int64)
  out[cols[first]] = rows[first]
  return out


def mutual_nn(desc0: np.ndarray, desc1: np.ndarray, ratio: float | None = None):
  """Mutual nearest neighbours of unit descriptors (K0, D), (K1, D).

  Returns (idx0 (M,), idx1 (M,), score (M,) cosine similarity); optional Lowe ratio test
  on distances.
  """
  if len(desc0) == 0 or len(desc1) == 0:
    z = np.zeros(0, np.int64)
    return z, z, np.zeros(0, np.float32)
  sim = desc0 @ desc1.T
  nn01 = np.argmax(sim, axis=1)
  nn10 = _argmax_columns(sim)
  idx0 = np.nonzero(nn10[nn01] == np.arange(len(desc0)))[0]
  idx1 = nn01[idx0]
  score = sim[idx0, idx1]
  if ratio is not None and sim.shape[1] > 1:
    part = -np.partition(-sim[idx0], 1, axis=1)[:, :2]  # best, second best similarity
    d = np.sqrt(np.maximum(2.0 - 2.0 * part, 0.0))
    ok = d[:, 0] < ratio * d[:, 1]
    idx0, idx1, score = idx0[ok], idx1[ok], score[ok]
  return idx0, idx1, score.astype(np.float32)


def match_sift(
  seq_dir,
  keypoints_path,
  pairs_path,
  out_path,
  conf: MatchConf | None = None,
  allow_gaps: bool = False,
  overwrite: bool = False,
  progress: bool = True,
) -> Path:
  """Baseline 'sift': OpenCV SIFT descriptors at the DoG keypoints + MNN for every pair.

  Writes the raw matches file (kind 'sift'): per pair points0/points1 (M, 2) float32
  (the keypoints themselves), scores (M,) cosine similarity; `conf.sift_ratio` adds Lowe's
  ratio test. Skips when done; returns out_path.
  """
  ratio = (conf or MatchConf()).sift_ratio
  seq, out_path = Path(seq_dir), Path(out_path)
  names = list_images(seq, allow_gaps=allow_gaps)
  pairs = read_pairs(pairs_path, names)
  params = dict(
    ratio=ratio, keypoints=upstream_params(keypoints_path), pairs=[list(p) for p in pairs]
  )
  if is_done(out_path, STAGE, params, overwrite):
    return out_path
  remove_output(out_path)
  with h5py.File(keypoints_path, "r") as kf:
    if kf.attrs.get("method") != "dog":
      raise SequenceError(
        f"SIFT baseline needs DoG keypoints; {keypoints_path} has {kf.attrs.get('method')!r}"
      )
    dog = json.loads(kf.attrs["dog"]) if kf.attrs.get("dog") else None
    feats = {n: {k: v[()] for k, v in kf[n].items()} for n in names}
  desc = {}
  for n in bar(progress, names, desc="SIFT descriptors", unit="frame"):
    desc[n] = sift_descriptors(load_image(seq, n), feats[n], dog)
  partial = out_path.with_name(out_path.name + ".partial")
  f = _open_partial(partial, params)
  f.attrs["kind"] = "sift"
  try:
    for i, j in bar(progress, pairs, desc="SIFT MNN matching", unit="pair"):
      a, b = names[i], names[j]
      i0, i1, sc = mutual_nn(desc[a], desc[b], ratio)
      k0, k1 = feats[a]["keypoints"], feats[b]["keypoints"]
      _write_pair(
        f,
        a,
        b,
        dict(points0=k0[i0].astype(np.float32), points1=k1[i1].astype(np.float32), scores=sc),
        dict(n_query=len(k0), n_valid=len(i0), inlier_ratio=len(i0) / max(len(k0), 1)),
      )
  finally:
    f.close()
  partial.rename(out_path)
  write_stamp(out_path, STAGE, params)
  return out_path


# ----------------------------------------------------------------------------- COLMAP SIFT


def _camera_reader_options(camera, mask_path: Path | None):
  import pycolmap

  opts = pycolmap.ImageReaderOptions()
  if camera is not None:
    opts.camera_model = camera.model_name
    opts.camera_params = ",".join(f"{p:.10g}" for p in camera.params)
  if mask_path is not None and mask_path.exists():
    opts.camera_mask_path = mask_path
  return opts


def colmap_sift_database(
  seq_dir,
  db_path,
  conf: ColmapSiftConf | None = None,
  window: int = 30,
  camera=None,
  seed: int = 0,
  num_threads: int = 2,
  verification: dict | None = None,
  allow_gaps: bool = False,
  verbose: bool = False,
  overwrite: bool = False,
  progress: bool = True,
  log_file=None,
) -> Path:
  """Baseline 'colmap_sift': COLMAP SIFT extraction + matching + verification into db_path.

  One shared camera (known intrinsics `camera` fixed as given, else COLMAP's default
  guess); SEQ/mask.png as camera mask. conf (`ColmapSiftConf`): matcher 'sequential'
  (overlap = window, not quadratic) or 'exhaustive'; preset 'default' (COLMAP's SIFT
  settings, as the paper's SIFT-COLMAP) or 'paper_dog' (8 levels per octave, DoG peak
  threshold 5e-5, edge threshold 100: COLMAP has no sigma option); `extraction`: dotted-name
  overrides of FeatureExtractionOptions. `verification`: of TwoViewGeometryOptions. CPU
  only. COLMAP's output goes to `log_file` (default: colmap.log next to the database) unless
  `verbose`. Skips when done; returns db_path.
  """
  import pycolmap

  conf = conf or ColmapSiftConf()
  matcher, preset, extraction = conf.matcher, conf.preset, conf.extraction
  max_num_features = conf.max_num_features
  seq, db_path = Path(seq_dir), Path(db_path)
  names = list_images(seq, allow_gaps=allow_gaps)
  cam_desc = None if camera is None else dict(model=camera.model_name, params=list(camera.params))
  params = dict(
    window=window,
    camera=cam_desc,
    matcher=matcher,
    seed=seed,
    max_num_features=max_num_features,
    preset=preset,
    extraction=dict(extraction or {}),
    verification=verification or {},
    names=names,
  )
  if is_done(db_path, COLMAP_STAGE, params, overwrite):
    return db_path
  remove_output(db_path)
  db_path.parent.mkdir(parents=True, exist_ok=True)
  tmp = db_path.with_name(db_path.name + ".tmp")
  if tmp.exists():
    tmp.unlink()
  pycolmap.set_random_seed(seed)
  extract = pycolmap.FeatureExtractionOptions()
  extract.num_threads = num_threads
  extract.use_gpu = False
  extract.sift.max_num_features = max_num_features
  if preset == "paper_dog":
    extract.sift.octave_resolution = DOG_PARAMS["n_octave_layers"]
    extract.sift.peak_threshold = DOG_PARAMS["contrast_threshold"]
    extract.sift.edge_threshold = DOG_PARAMS["edge_threshold"]
  set_fields(extract, extraction, "FeatureExtractionOptions")
  log_file = log_file or db_path.parent / LOG_NAME

  def clear():
    db = open_database(tmp)
    try:
      db.clear_two_view_geometries()
      db.clear_matches()
    finally:
      db.close()

  try:
    with colmap_output(log_file, verbose, "COLMAP SIFT") as term:
      pbar = bar(progress, total=2, desc="COLMAP SIFT (extract, match+verify)", file=term)
      try:
        pycolmap.extract_features(
          tmp,
          seq / "images",
          image_names=names,
          camera_mode=pycolmap.CameraMode.SINGLE,
          reader_options=_camera_reader_options(camera, seq / "mask.png"),
          extraction_options=extract,
          device=pycolmap.Device.cpu,
        )
        pbar.update(1)
        job = dict(
          db_path=str(tmp), matcher=matcher, window=window, seed=seed, num_threads=num_threads
        )
        crashed = verify_isolated(
          "ddl_jax.colmap_child:sift_match_worker", job, verification, clear
        )
        pbar.update(1)
      finally:
        pbar.close()
  except ChildCrash as e:
    tmp.unlink(missing_ok=True)
    raise SequenceError(
      f"{seq}: COLMAP's SIFT matching crashed ({e.signal_name}), also without the stationary"
      " matches; the frames may barely move"
    ) from None
  if crashed:
    logger.warning(
      "%s: COLMAP SIFT crashed (%s); verified without stationary matches", seq, crashed
    )
  tmp.rename(db_path)
  write_stamp(db_path, COLMAP_STAGE, params, stationary_filtered=bool(crashed))
  logger.info("COLMAP SIFT database %s", db_path)
  return db_path
