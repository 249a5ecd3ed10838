"""Stage 1: keypoint locations in the source frames (DoG as in the paper, or a dense grid).

Paper (Experiments, SfM in endoscopy): DoG with 8 layers per octave, contrast threshold
5e-5, edge threshold 100, sigma 1.1. OpenCV's SIFT divides `contrastThreshold` by
`nOctaveLayers` before thresholding |DoG| (on the [0, 1] intensity scale), so to get the
paper's *effective* threshold 5e-5 we pass contrastThreshold = 5e-5 * 8 = 4e-4
(`DOG_PARAMS['contrast_threshold']` is the effective value; `opencv_sift()` does the
multiplication). If the authors passed 5e-5 to OpenCV directly their effective threshold
was 6.25e-6; with either value almost every DoG extremum passes, so the difference in
keypoint count is small.

OpenCV returns one keypoint per dominant orientation, so ~12-18% of its keypoints repeat a
location; `detect_dog` keeps one (the strongest) per location.

Output file (HDF5, keypoints.h5): one group per image name with
  keypoints (K, 2) float32 (x, y), our convention (integer = pixel centre)
  size, angle, response (K,) float32, octave (K,) int32   (OpenCV keypoint fields; grid: 0)
and file attributes: format version, method, dog (JSON of the DoG parameters, '' for grid),
grid_step, params_sha1 (full parameters in the .meta.json stamp).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import h5py
import numpy as np

from ddl_jax.errors import SequenceError
from ddl_jax.sequences import image_size, list_images, load_image, load_mask

from .common import (
  FORMAT_KEY,
  FORMAT_VERSION,
  is_done,
  params_digest,
  remove_output,
  write_stamp,
)
from .conf import KeypointConf
from .output import bar

STAGE = "keypoints"

#: The paper's DoG parameters (contrast threshold is the effective one, see module docs).
DOG_PARAMS = dict(n_octave_layers=8, contrast_threshold=5e-5, edge_threshold=100.0, sigma=1.1)


def opencv_sift(
  n_octave_layers: int = 8,
  contrast_threshold: float = 5e-5,
  edge_threshold: float = 100.0,
  sigma: float = 1.1,
  n_features: int = 0,
):
  """cv2.SIFT with the paper's DoG settings; `contrast_threshold` is the effective one."""
  return cv2.SIFT_create(
    nfeatures=n_features,
    nOctaveLayers=n_octave_layers,
    contrastThreshold=contrast_threshold * n_octave_layers,
    edgeThreshold=edge_threshold,
    sigma=sigma,
  )


def to_gray(image: np.ndarray) -> np.ndarray:
  """(H, W, 3) RGB uint8 -> (H, W) uint8."""
  return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


def dedup_keypoints(points: np.ndarray, response: np.ndarray) -> np.ndarray:
  """Indices keeping one keypoint per exact (x, y) location: the highest response.

  points (K, 2) float, response (K,) -> sorted int indices (K',).
  """
  if len(points) == 0:
    return np.zeros(0, np.int64)
  order = np.argsort(-response, kind="stable")
  _, first = np.unique(points[order], axis=0, return_index=True)
  return np.sort(order[first])


def inside_mask(points: np.ndarray, mask: np.ndarray) -> np.ndarray:
  """(K,) bool: the nearest pixel of each (x, y) point is inside the image and the mask."""
  h, w = mask.shape
  ix = np.rint(points[:, 0]).astype(np.int64)
  iy = np.rint(points[:, 1]).astype(np.int64)
  ok = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
  ok[ok] = mask[iy[ok], ix[ok]]
  return ok


def detect_dog(
  image: np.ndarray, mask: np.ndarray | None = None, max_keypoints: int | None = None, **dog_params
) -> dict:
  """DoG keypoints of one frame, de-duplicated and inside the mask.

  image (H, W, 3) or (H, W) uint8, mask (H, W) bool. Returns dict of arrays:
  keypoints (K, 2) float32 (x, y), size, angle, response (K,) float32, octave (K,) int32,
  sorted by decreasing response; at most `max_keypoints` when given.
  """
  params = {**DOG_PARAMS, **dog_params}
  gray = to_gray(image)
  cv_mask = None if mask is None else mask.astype(np.uint8) * 255
  kps = opencv_sift(**params).detect(gray, cv_mask)
  pts = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
  resp = np.array([k.response for k in kps], np.float32)
  keep = dedup_keypoints(pts, resp)
  if mask is not None and len(keep):
    keep = keep[inside_mask(pts[keep], mask)]
  keep = keep[np.argsort(-resp[keep], kind="stable")]
  if max_keypoints is not None:
    keep = keep[:max_keypoints]
  return dict(
    keypoints=pts[keep],
    size=np.array([kps[i].size for i in keep], np.float32),
    angle=np.array([kps[i].angle for i in keep], np.float32),
    response=resp[keep],
    octave=np.array([kps[i].octave for i in keep], np.int32),
  )


def grid_keypoints(mask: np.ndarray, step: int = 4) -> np.ndarray:
  """Regular grid every `step` pixels (offset step // 2) inside the mask: (K, 2) float32 (x, y)."""
  h, w = mask.shape
  xs, ys = np.meshgrid(np.arange(step // 2, w, step), np.arange(step // 2, h, step))
  pts = np.stack([xs.ravel(), ys.ravel()], 1)
  pts = pts[mask[pts[:, 1], pts[:, 0]]]
  return pts.astype(np.float32)


def cv_keypoints(feats: dict) -> list:
  """cv2.KeyPoint list from a keypoints-file group dict (for descriptor computation)."""
  return [
    cv2.KeyPoint(float(x), float(y), float(s), float(a), float(r), int(o))
    for (x, y), s, a, r, o in zip(
      feats["keypoints"], feats["size"], feats["angle"], feats["response"], feats["octave"]
    )
  ]


def read_keypoints(path, name: str) -> dict:
  """One image's group of a keypoints file as a dict of arrays."""
  with h5py.File(path, "r") as f:
    if name not in f:
      raise SequenceError(f"keypoints file {path} has no image {name}")
    return {k: v[()] for k, v in f[name].items()}


def extract_keypoints(
  seq_dir,
  out_path,
  conf: KeypointConf | None = None,
  allow_gaps: bool = False,
  overwrite: bool = False,
  progress: bool = True,
) -> Path:
  """Stage 1: keypoints of every frame -> HDF5 file (layout in the module docstring).

  conf.method 'dog' (paper) or 'grid' (every `conf.grid_step` px, "extremely dense"). Points
  lie inside mask.png eroded by `conf.mask_margin` px. Skips work when `out_path` exists with
  the same parameters; a half-written file is resumed image by image. Returns out_path.
  """
  conf = conf or KeypointConf()
  method, grid_step, dog_params = conf.method, conf.grid_step, conf.dog_params
  seq, out_path = Path(seq_dir), Path(out_path)
  names = list_images(seq, allow_gaps=allow_gaps)
  params = dict(
    method=method,
    grid_step=grid_step if method == "grid" else None,
    mask_margin=conf.mask_margin,
    max_keypoints=conf.max_keypoints,
    dog=({**DOG_PARAMS, **(dog_params or {})} if method == "dog" else None),
    names=names,
  )
  if is_done(out_path, STAGE, params, overwrite):
    return out_path
  mask = load_mask(seq, image_size(seq, names), margin=conf.mask_margin)
  partial = out_path.with_name(out_path.name + ".partial")
  mode = "a"
  if partial.exists():
    try:
      with h5py.File(partial, "r") as f:
        if f.attrs.get("params_sha1") != params_digest(params):
          mode = "w"
    except OSError:
      mode = "w"
  remove_output(out_path)
  out_path.parent.mkdir(parents=True, exist_ok=True)
  with h5py.File(partial, mode) as f:
    f.attrs[FORMAT_KEY] = FORMAT_VERSION
    f.attrs["method"] = method
    f.attrs["params_sha1"] = params_digest(params)  # full params: the .meta.json stamp
    f.attrs["dog"] = json.dumps(params["dog"]) if params["dog"] else ""
    f.attrs["grid_step"] = grid_step if method == "grid" else 0
    for name in bar(progress, names, desc=f"keypoints ({method})", unit="frame"):
      if name in f:
        continue
      if method == "dog":
        image = load_image(seq, name)
        if image.shape[:2] != mask.shape:
          raise SequenceError(
            f"image {seq / 'images' / name} is {image.shape[1]}x{image.shape[0]}, "
            f"the sequence's frames are {mask.shape[1]}x{mask.shape[0]}"
          )
        feats = detect_dog(image, mask, conf.max_keypoints, **(dog_params or {}))
      else:
        pts = grid_keypoints(mask, grid_step)
        z = np.zeros(len(pts), np.float32)
        feats = dict(
          keypoints=pts, size=z, angle=z, response=z, octave=np.zeros(len(pts), np.int32)
        )
      g = f.create_group(name)
      for k, v in feats.items():
        g.create_dataset(k, data=v)
  partial.rename(out_path)
  write_stamp(out_path, STAGE, params)
  return out_path
