"""SIFT baselines: DoG + OpenCV SIFT + mutual nearest neighbour; COLMAP's own SIFT; dense SIFT.

* `match_sift` (method 'sift'): the paper's local-descriptor baseline. The DoG keypoints of
  stage 1 (same paper parameters, one orientation per location) get OpenCV SIFT
  descriptors; every in-window pair is matched by mutual nearest neighbour (optionally a
  ratio test). Output: the raw matches file of `dense.py` with kind 'sift' (float32 points).
* `colmap_sift_database` (method 'colmap_sift'): `pycolmap.extract_features` +
  `pycolmap.match_sequential` (overlap = window, not quadratic) or `match_exhaustive`,
  which also run COLMAP's geometric verification.
* `dense_sift_descriptors`: a SIFT-like descriptor at every pixel (H, W, 128), unit norm,
  usable as a dense descriptor map (e.g. method 'dense_sift' or optical flow).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import h5py
import numpy as np

from .common import (
  SfMInputError,
  colmap_log_level,
  is_done,
  list_images,
  load_image,
  logger,
  progress,
  remove_output,
  write_stamp,
)
from .dense import _open_partial, _write_pair, upstream_params
from .keypoints import DOG_PARAMS, cv_keypoints, opencv_sift, to_gray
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
  ratio: float | None = None,
  allow_gaps: bool = False,
  overwrite: bool = False,
) -> Path:
  """Baseline 'sift': OpenCV SIFT descriptors at the DoG keypoints + MNN for every pair.

  Writes the raw matches file (kind 'sift'): per pair points0/points1 (M, 2) float32
  (the keypoints themselves), scores (M,) cosine similarity. Skips when done.
  """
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
      raise SfMInputError(
        f"SIFT baseline needs DoG keypoints; {keypoints_path} has {kf.attrs.get('method')!r}"
      )
    dog = json.loads(kf.attrs["dog"]) if kf.attrs.get("dog") else None
    feats = {n: {k: v[()] for k, v in kf[n].items()} for n in names}
  desc = {}
  for n in progress(names, desc="SIFT descriptors"):
    desc[n] = sift_descriptors(load_image(seq, n), feats[n], dog)
  partial = out_path.with_name(out_path.name + ".partial")
  f = _open_partial(partial, params)
  f.attrs["kind"] = "sift"
  try:
    for i, j in progress(pairs, desc="SIFT MNN matching", unit="pair"):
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
  window: int = 30,
  camera=None,
  matcher: str = "sequential",
  num_threads: int = 2,
  seed: int = 0,
  max_num_features: int = 8192,
  preset: str = "default",
  extraction: dict | None = None,
  verification: dict | None = None,
  allow_gaps: bool = False,
  verbose: bool = False,
  overwrite: bool = False,
) -> Path:
  """Baseline 'colmap_sift': COLMAP SIFT extraction + matching + verification into db_path.

  One shared camera (known intrinsics `camera` fixed as given, else COLMAP's default
  guess); SEQ/mask.png as camera mask. matcher 'sequential' (overlap = window, not
  quadratic) or 'exhaustive'. preset 'default' (COLMAP's SIFT settings, as the paper's
  SIFT-COLMAP) or 'paper_dog' (8 levels per octave, DoG peak threshold 5e-5, edge
  threshold 100: COLMAP has no sigma option); `extraction`: dotted-name overrides of
  FeatureExtractionOptions (e.g. {'sift.peak_threshold': 1e-3}). CPU only. Skips when done.
  """
  import pycolmap

  from .mapping import _set_fields, two_view_options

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
    extraction=extraction or {},
    verification=verification or {},
    names=names,
  )
  if is_done(db_path, COLMAP_STAGE, params, overwrite):
    return db_path
  if preset not in ("default", "paper_dog"):
    raise ValueError(f"preset must be 'default' or 'paper_dog', got {preset!r}")
  if matcher not in ("sequential", "exhaustive"):
    raise ValueError(f"matcher must be 'sequential' or 'exhaustive', got {matcher!r}")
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
  _set_fields(extract, extraction, "FeatureExtractionOptions")
  match = pycolmap.FeatureMatchingOptions()
  match.num_threads = num_threads
  match.use_gpu = False
  tvg = two_view_options(seed, num_threads, verification)
  bar = progress(total=2, desc="COLMAP SIFT (extract, match+verify)")
  with colmap_log_level(verbose):
    pycolmap.extract_features(
      tmp,
      seq / "images",
      image_names=names,
      camera_mode=pycolmap.CameraMode.SINGLE,
      reader_options=_camera_reader_options(camera, seq / "mask.png"),
      extraction_options=extract,
      device=pycolmap.Device.cpu,
    )
    bar.update(1)
    if matcher == "sequential":
      pairing = pycolmap.SequentialPairingOptions()
      pairing.overlap = window
      pairing.quadratic_overlap = False
      pairing.num_threads = num_threads
      pycolmap.match_sequential(
        tmp,
        matching_options=match,
        pairing_options=pairing,
        verification_options=tvg,
        device=pycolmap.Device.cpu,
      )
    else:
      pycolmap.match_exhaustive(
        tmp, matching_options=match, verification_options=tvg, device=pycolmap.Device.cpu
      )
    bar.update(1)
  bar.close()
  tmp.rename(db_path)
  write_stamp(db_path, COLMAP_STAGE, params)
  logger.info("COLMAP SIFT database %s", db_path)
  return db_path


# ----------------------------------------------------------------------------- dense SIFT


def dense_sift_descriptors(
  image: np.ndarray, step: int = 1, bin_size: int = 4, clip: float = 0.2, smoothing: float = 0.8
) -> np.ndarray:
  """SIFT-like descriptor at every pixel: (H, W, 128) float32, unit L2 norm.

  image (H, W, 3) or (H, W) uint8. Gradient magnitudes are soft-binned into 8 orientations
  (upright, no rotation invariance), pooled over 4x4 spatial cells of `bin_size` px with a
  bilinear (triangle) kernel and a Gaussian window, then SIFT-normalised (L2, clip at
  `clip`, L2). step > 1 computes on a grid and upsamples bilinearly (then renormalises).
  About 0.2 s for 256x320 at step 1 (0.1 s at step 4) on 2 CPU cores.
  """
  gray = to_gray(image).astype(np.float32) / 255.0
  if smoothing > 0:
    gray = cv2.GaussianBlur(gray, (0, 0), smoothing)
  h, w = gray.shape
  gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=1)
  gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=1)
  mag = np.hypot(gx, gy)
  ang = (np.arctan2(gy, gx) % (2 * np.pi)) * (8 / (2 * np.pi))  # in [0, 8)
  lo = np.floor(ang).astype(np.int64) % 8
  frac = ang - np.floor(ang)
  orient = np.zeros((8, h, w), np.float32)
  for o in range(8):
    orient[o] = mag * ((lo == o) * (1 - frac) + (((lo + 1) % 8) == o) * frac)
  # bilinear spatial pooling over a cell of bin_size px
  tri = np.concatenate([np.arange(1, bin_size + 1), np.arange(bin_size - 1, 0, -1)]).astype(
    np.float32
  )
  tri /= tri.sum()
  pooled = np.stack(
    [cv2.sepFilter2D(orient[o], -1, tri, tri, borderType=cv2.BORDER_REFLECT) for o in range(8)]
  )  # (8, H, W)
  # 4x4 cell centres around the pixel, Gaussian window (sigma = half the descriptor width)
  offsets = (np.arange(4) - 1.5) * bin_size
  sigma = 2.0 * bin_size
  ys = np.arange(0, h, step)
  xs = np.arange(0, w, step)
  desc = np.zeros((len(ys), len(xs), 4, 4, 8), np.float32)
  pad = int(np.ceil(2 * bin_size)) + 1
  padded = np.pad(pooled, ((0, 0), (pad, pad), (pad, pad)), mode="reflect")
  for a, dy in enumerate(offsets):
    for b, dx in enumerate(offsets):
      wgt = np.exp(-(dx * dx + dy * dy) / (2 * sigma * sigma))
      # sample pooled maps at (y + dy, x + dx) with bilinear interpolation (half-pixel offsets)
      mx = (xs + dx + pad).astype(np.float32)
      my = (ys + dy + pad).astype(np.float32)
      gx_, gy_ = np.meshgrid(mx, my)
      for o in range(8):
        desc[:, :, a, b, o] = wgt * cv2.remap(padded[o], gx_, gy_, cv2.INTER_LINEAR)
  desc = desc.reshape(len(ys), len(xs), 128)
  desc /= np.maximum(np.linalg.norm(desc, axis=-1, keepdims=True), 1e-8)
  np.minimum(desc, clip, out=desc)
  desc /= np.maximum(np.linalg.norm(desc, axis=-1, keepdims=True), 1e-8)
  if step > 1:
    full = np.empty((h, w, 128), np.float32)
    map_x, map_y = np.meshgrid(
      np.arange(w, dtype=np.float32) / step, np.arange(h, dtype=np.float32) / step
    )
    for c0 in range(0, 128, 4):  # remap handles up to 4 channels
      full[..., c0 : c0 + 4] = cv2.remap(
        np.ascontiguousarray(desc[..., c0 : c0 + 4]),
        map_x,
        map_y,
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
      )
    desc = full / np.maximum(np.linalg.norm(full, axis=-1, keepdims=True), 1e-8)
  return desc


def dense_sift_describe_fn(step: int = 1, bin_size: int = 4):
  """describe_fn(images (B,H,W,3) uint8) -> (B,H,W,128) from `dense_sift_descriptors`."""

  def describe(images: np.ndarray) -> np.ndarray:
    return np.stack(
      [dense_sift_descriptors(im, step=step, bin_size=bin_size) for im in np.asarray(images)]
    )

  describe.__qualname__ = f"dense_sift(step={step},bin_size={bin_size})"
  return describe
