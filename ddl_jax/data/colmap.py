"""Read a COLMAP sequence folder into an :class:`SfmSequence` of processed frames.

A *sequence folder* (see ``docs/CONVENTIONS.md``) holds ``images/``, a sparse COLMAP
model (default ``sparse/0``, binary or text, read with pycolmap 4.x) and an optional
``mask.png`` (255 inside the endoscope's field of view).

Processing, in this order:

1. **Downsampling** by an integer factor ``f`` (1 = none): frames of size ``(H0, W0)`` are
   resized with ``cv2.INTER_AREA`` to ``(H0 // f, W0 // f)``. With per-axis scales
   ``sx = (W0 // f) / W0`` and ``sy = (H0 // f) / H0`` (``= 1 / f`` when ``f`` divides the
   size), COLMAP image coordinates (origin at the top-left *corner* of the image) map as
   ``u -> u * sx``. In our pixel-centre convention (``x = u - 0.5``) this is
   ``x -> (x + 0.5) * sx - 0.5``. A downsampled mask pixel is inside the field of view only if
   *all* the source pixels it averages are inside (conservative).
2. **Cropping** to a window whose height and width are multiples of the network ``stride``
   (default 32), centred on the bounding box of the (downsampled) mask and clamped to the
   image (or to an explicit ``target_size``). A crop offset ``(x0, y0)`` (integer pixels) maps
   ``x -> x - x0`` in both conventions.
3. The camera is transformed consistently: COLMAP parameters ``fx, fy, cx, cy`` become
   ``fx * sx, fy * sy, cx * sx - x0, cy * sy - y0`` (distortion parameters act on normalised
   coordinates and are unchanged). The 3x3 ``K`` stored on the sequence uses our convention:
   ``K = [[fx', 0, cx' - 0.5], [0, fy', cy' - 0.5], [0, 0, 1]]``, so that for pinhole cameras
   ``x = K[0,0] X / Z + K[0,2]`` directly gives the pixel-centre coordinate.

Observations: for every registered frame, the 3D points whose COLMAP *track* contains that
image are projected with the estimated pose and camera; an observation is kept when the
point is in front of the camera (``Z > min_depth``) and its nearest pixel
``(floor(x + 0.5), floor(y + 0.5))`` is inside the processed image and inside the mask.
Correspondences of a pair ``(i, j)`` are the points observed in both (see ``pairs.py``).

Optional outlier pruning (as the paper's authors did for endoscopy, where the light source
is at the camera so brightness ~ 1 / depth^2): per frame, the value ``depth^2 * brightness``
(brightness = HSV value ``max(R, G, B) / 255`` of the processed frame at the projection) is
computed for every observation; values outside the central ``inlier_percentage`` percentile
range of that frame are flagged; a point flagged in more than ``outlier_frame_fraction`` of
its observing frames is removed everywhere.

Errors in the input raise :class:`SfmDataError` (a ``ValueError``) naming the offending
path or image.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")


class SfmDataError(ValueError):
  """Bad or inconsistent input data (sequence folder, COLMAP model, mask, pair)."""


@dataclasses.dataclass(frozen=True)
class ProcessingConfig:
  """How a sequence folder is turned into training frames.

  Attributes:
    downsample: integer downsampling factor (paper: 4 for 1080p endoscopy; 1 = none).
    stride: crop height/width to multiples of this (network stride, 32); ``None`` = no crop.
    target_size: optional exact ``(height, width)`` of the crop (overrides ``stride``);
      needed when sequences of different resolutions are batched together.
    sparse_subdir: sparse model folder relative to the sequence folder.
    images_subdir: image folder relative to the sequence folder.
    mask_name: mask file relative to the sequence folder (ignored when absent).
    inlier_percentage: central percentile range kept by outlier pruning, e.g. 0.99;
      ``None`` disables pruning.
    outlier_frame_fraction: a point flagged in more than this fraction of its observing
      frames is removed (pruning only).
    min_depth: minimum camera-frame depth for a point to count as in front of a camera.
  """

  downsample: int = 1
  stride: int | None = 32
  target_size: tuple[int, int] | None = None
  sparse_subdir: str = "sparse/0"
  images_subdir: str = "images"
  mask_name: str = "mask.png"
  inlier_percentage: float | None = None
  outlier_frame_fraction: float = 0.5
  min_depth: float = 1e-6

  def __post_init__(self):
    if int(self.downsample) != self.downsample or self.downsample < 1:
      raise SfmDataError(f"downsample must be a positive integer, got {self.downsample!r}")
    if self.stride is not None and (int(self.stride) != self.stride or self.stride < 1):
      raise SfmDataError(f"stride must be a positive integer or None, got {self.stride!r}")
    if self.target_size is not None:
      if len(self.target_size) != 2 or min(self.target_size) < 1:
        raise SfmDataError(f"target_size must be (height, width), got {self.target_size!r}")
      object.__setattr__(self, "target_size", (int(self.target_size[0]), int(self.target_size[1])))
    if self.inlier_percentage is not None and not 0.0 < self.inlier_percentage <= 1.0:
      raise SfmDataError(f"inlier_percentage must be in (0, 1], got {self.inlier_percentage!r}")
    if not 0.0 <= self.outlier_frame_fraction <= 1.0:
      raise SfmDataError(
        f"outlier_frame_fraction must be in [0, 1], got {self.outlier_frame_fraction!r}"
      )


@dataclasses.dataclass(frozen=True)
class FrameTransform:
  """Downsample-then-crop mapping from original frames to processed frames.

  Attributes:
    original_size: ``(H0, W0)`` of the original frames.
    scaled_size: ``(H1, W1)`` after downsampling.
    crop: ``(y0, x0, height, width)`` crop window in the downsampled frame.
  """

  original_size: tuple[int, int]
  scaled_size: tuple[int, int]
  crop: tuple[int, int, int, int]

  @property
  def scale(self) -> tuple[float, float]:
    """Per-axis scale ``(sx, sy)`` of the downsampling."""
    return (
      self.scaled_size[1] / self.original_size[1],
      self.scaled_size[0] / self.original_size[0],
    )

  @property
  def size(self) -> tuple[int, int]:
    """Processed ``(height, width)``."""
    return (self.crop[2], self.crop[3])

  def apply_points(self, xy: np.ndarray) -> np.ndarray:
    """Map original pixel-centre coordinates to processed ones.

    Args:
      xy: ``(..., 2)`` float (x, y) in original frames, our convention.
    Returns:
      ``(..., 2)`` float64 in processed frames: ``(x + 0.5) * s - 0.5 - offset``.
    """
    sx, sy = self.scale
    xy = np.asarray(xy, np.float64)
    out = np.empty_like(xy)
    out[..., 0] = (xy[..., 0] + 0.5) * sx - 0.5 - self.crop[1]
    out[..., 1] = (xy[..., 1] + 0.5) * sy - 0.5 - self.crop[0]
    return out

  def apply_image(self, image: np.ndarray) -> np.ndarray:
    """Downsample (``INTER_AREA``) and crop an ``(H0, W0, C)`` or ``(H0, W0)`` image."""
    if image.shape[:2] != tuple(self.original_size):
      raise SfmDataError(f"image of size {image.shape[:2]} does not match {self.original_size}")
    if tuple(self.scaled_size) != tuple(self.original_size):
      image = cv2.resize(
        image, (self.scaled_size[1], self.scaled_size[0]), interpolation=cv2.INTER_AREA
      )
    y0, x0, h, w = self.crop
    return np.ascontiguousarray(image[y0 : y0 + h, x0 : x0 + w])

  def apply_mask(self, mask: np.ndarray) -> np.ndarray:
    """Downsample (conservatively) and crop a ``(H0, W0)`` 0/1 mask; returns uint8 0/1."""
    if mask.shape != tuple(self.original_size):
      raise SfmDataError(f"mask of size {mask.shape} does not match {self.original_size}")
    m = mask.astype(np.float32)
    if tuple(self.scaled_size) != tuple(self.original_size):
      m = cv2.resize(m, (self.scaled_size[1], self.scaled_size[0]), interpolation=cv2.INTER_AREA)
    m = (m >= 1.0 - 1e-4).astype(np.uint8)
    y0, x0, h, w = self.crop
    return np.ascontiguousarray(m[y0 : y0 + h, x0 : x0 + w])


def compute_frame_transform(
  original_size: tuple[int, int], mask: np.ndarray | None, config: ProcessingConfig
) -> FrameTransform:
  """Choose the downsampled size and the crop window.

  Args:
    original_size: ``(H0, W0)``.
    mask: optional ``(H0, W0)`` 0/1 mask of the field of view.
    config: processing options.
  Returns:
    The :class:`FrameTransform`.
  """
  h0, w0 = int(original_size[0]), int(original_size[1])
  f = int(config.downsample)
  h1, w1 = h0 // f, w0 // f
  if h1 < 1 or w1 < 1:
    raise SfmDataError(f"downsample factor {f} is too large for frames of size {(h0, w0)}")
  scale_only = FrameTransform((h0, w0), (h1, w1), (0, 0, h1, w1))
  if mask is not None:
    m = scale_only.apply_mask(mask)
    rows, cols = np.nonzero(m.any(axis=1))[0], np.nonzero(m.any(axis=0))[0]
    if rows.size == 0:
      raise SfmDataError("mask is empty after downsampling (no pixel inside the field of view)")
    box = (rows[0], rows[-1] + 1, cols[0], cols[-1] + 1)
  else:
    box = (0, h1, 0, w1)

  def side(lo: int, hi: int, full: int, target: int | None) -> tuple[int, int]:
    extent = hi - lo
    if target is not None:
      n = target
      if n > full:
        raise SfmDataError(f"target size {n} exceeds the downsampled frame size {full}")
    elif config.stride is None:
      return 0, full
    else:
      s = int(config.stride)
      n = int(math.ceil(extent / s)) * s
      if n > full:
        n = (full // s) * s
      if n == 0:
        raise SfmDataError(f"downsampled frame side {full} is smaller than the stride {s}")
    start = int(math.floor((lo + hi) / 2.0 - n / 2.0 + 0.5))
    return int(min(max(start, 0), full - n)), n

  tgt = config.target_size or (None, None)
  y0, h = side(box[0], box[1], h1, tgt[0])
  x0, w = side(box[2], box[3], w1, tgt[1])
  return FrameTransform((h0, w0), (h1, w1), (y0, x0, h, w))


@dataclasses.dataclass
class CameraSpec:
  """A camera in COLMAP's model/parameter format (COLMAP corner convention).

  Attributes:
    model: COLMAP model name, e.g. ``"PINHOLE"``.
    width, height: image size.
    params: ``(P,)`` float64 COLMAP parameters.
  """

  model: str
  width: int
  height: int
  params: np.ndarray

  def to_pycolmap(self):
    """Return an equivalent ``pycolmap.Camera``."""
    import pycolmap

    return pycolmap.Camera(
      model=self.model,
      width=int(self.width),
      height=int(self.height),
      params=np.asarray(self.params, np.float64),
    )

  def transformed(self, t: FrameTransform) -> "CameraSpec":
    """The camera of the processed frames (scaled by ``t.scale``, shifted by the crop)."""
    cam = self.to_pycolmap()
    cam.rescale(int(t.scaled_size[1]), int(t.scaled_size[0]))
    cam.principal_point_x = cam.principal_point_x - t.crop[1]
    cam.principal_point_y = cam.principal_point_y - t.crop[0]
    return CameraSpec(self.model, int(t.crop[3]), int(t.crop[2]), np.array(cam.params, np.float64))

  def k_matrix(self) -> np.ndarray:
    """``(3, 3)`` float64 pinhole part of the camera in our pixel-centre convention."""
    cam = self.to_pycolmap()
    return np.array(
      [
        [cam.focal_length_x, 0.0, cam.principal_point_x - 0.5],
        [0.0, cam.focal_length_y, cam.principal_point_y - 0.5],
        [0.0, 0.0, 1.0],
      ],
      np.float64,
    )

  def project(self, points_cam: np.ndarray) -> np.ndarray:
    """Project camera-frame points (must have ``Z > 0``) to our pixel-centre coordinates.

    Args:
      points_cam: ``(M, 3)`` float64.
    Returns:
      ``(M, 2)`` float64 (x, y).
    """
    points_cam = np.asarray(points_cam, np.float64).reshape(-1, 3)
    if self.model in PINHOLE_MODELS:
      k = self.k_matrix()
      z = points_cam[:, 2]
      return np.stack(
        [k[0, 0] * points_cam[:, 0] / z + k[0, 2], k[1, 1] * points_cam[:, 1] / z + k[1, 2]],
        axis=-1,
      )
    if points_cam.shape[0] == 0:
      return np.zeros((0, 2), np.float64)
    uv = self.to_pycolmap().img_from_cam(points_cam, check_cheirality=False)
    return np.asarray(uv, np.float64).reshape(-1, 2) - 0.5


def natural_key(name: str) -> list:
  """Sort key that orders ``frame2`` before ``frame10``."""
  return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def list_image_files(images_dir: Path) -> list[str]:
  """Image files under ``images_dir`` (recursive), as ``/``-separated relative names, natural order."""
  names = []
  for root, _, files in os.walk(images_dir):
    for f in files:
      if f.lower().endswith(IMAGE_EXTENSIONS):
        rel = os.path.relpath(os.path.join(root, f), images_dir)
        names.append(rel.replace(os.sep, "/"))
  return sorted(names, key=natural_key)


def read_rgb(path: str | os.PathLike) -> np.ndarray:
  """Read an image file as ``(H, W, 3)`` uint8 RGB; raises :class:`SfmDataError` if unreadable."""
  img = cv2.imread(str(path), cv2.IMREAD_COLOR)
  if img is None:
    raise SfmDataError(f"cannot read image file {path}")
  return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_mask(path: str | os.PathLike) -> np.ndarray:
  """Read a mask image as ``(H, W)`` uint8 0/1 (inside = value > 127)."""
  m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
  if m is None:
    raise SfmDataError(f"cannot read mask file {path}")
  return (m > 127).astype(np.uint8)


class DiskFrameLoader:
  """Picklable loader: frame index -> processed ``(H, W, 3)`` uint8 RGB frame from disk."""

  def __init__(self, paths: Sequence[str], transform: FrameTransform):
    self.paths = [str(p) for p in paths]
    self.transform = transform

  def __call__(self, index: int) -> np.ndarray:
    img = read_rgb(self.paths[index])
    if img.shape[:2] != tuple(self.transform.original_size):
      raise SfmDataError(
        f"image {self.paths[index]} has size {img.shape[:2]}, expected "
        f"{tuple(self.transform.original_size)} (the camera size)"
      )
    return self.transform.apply_image(img)


@dataclasses.dataclass(eq=False)
class SfmSequence:
  """A processed sequence: frames, poses, cameras, 3D points and their valid projections.

  N frames (registered images, natural name order), P points, M observations.
  Observations are stored frame-major (CSR): those of frame ``k`` are
  ``obs_*[obs_offsets[k]:obs_offsets[k + 1]]``, sorted by point index.

  Attributes:
    name: sequence name (folder name).
    names: ``(N,)`` image names relative to ``images/``.
    frame_numbers: ``(N,)`` int64 position of each frame in the full video (rank among all
      files in ``images/``); pair intervals are differences of these.
    cam_from_world: ``(N, 3, 4)`` float64 ``[R | t]``, ``X_cam = R X_world + t``.
    K: ``(N, 3, 3)`` float64 intrinsics of the processed frames, pixel-centre convention.
    camera_models: ``(N,)`` COLMAP model names; camera_params: ``(N, Pmax)`` float64 processed
      COLMAP parameters (corner convention), NaN-padded.
    mask: ``(H, W)`` uint8, 1 inside the field of view.
    points3d: ``(P, 3)`` float64 world points; point_ids: ``(P,)`` int64 COLMAP ids.
    obs_offsets: ``(N + 1,)`` int64; obs_point: ``(M,)`` int32 point index;
    obs_xy: ``(M, 2)`` float64 (x, y) pixel-centre projection; obs_depth: ``(M,)`` float64.
    loader: callable ``index -> (H, W, 3)`` uint8 processed frame (lazy source).
    images: optional list of cached processed frames (``None`` entries not loaded yet).
    meta: free-form dict (original size, crop, processing options...).
  """

  name: str
  names: tuple[str, ...]
  frame_numbers: np.ndarray
  cam_from_world: np.ndarray
  K: np.ndarray
  camera_models: tuple[str, ...]
  camera_params: np.ndarray
  mask: np.ndarray
  points3d: np.ndarray
  point_ids: np.ndarray
  obs_offsets: np.ndarray
  obs_point: np.ndarray
  obs_xy: np.ndarray
  obs_depth: np.ndarray
  loader: Callable[[int], np.ndarray] | None = None
  images: list | None = None
  meta: dict = dataclasses.field(default_factory=dict)

  @property
  def num_frames(self) -> int:
    return len(self.names)

  @property
  def height(self) -> int:
    return int(self.mask.shape[0])

  @property
  def width(self) -> int:
    return int(self.mask.shape[1])

  def image(self, index: int) -> np.ndarray:
    """Processed frame ``index`` as ``(H, W, 3)`` uint8 RGB (cached when caching is on)."""
    if self.images is not None and self.images[index] is not None:
      return self.images[index]
    if self.loader is None:
      raise SfmDataError(f"sequence {self.name}: no image source for frame {index}")
    img = self.loader(index)
    if img.shape != (self.height, self.width, 3) or img.dtype != np.uint8:
      raise SfmDataError(
        f"sequence {self.name}: frame {self.names[index]} has shape "
        f"{img.shape} {img.dtype}, expected {(self.height, self.width, 3)} uint8"
      )
    if self.images is not None:
      self.images[index] = img
    return img

  def cache_images(self) -> "SfmSequence":
    """Load every frame into memory (returns self)."""
    if self.images is None:
      self.images = [None] * self.num_frames
    for k in range(self.num_frames):
      self.image(k)
    return self

  def observations(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Valid observations of frame ``index``.

    Returns:
      point index ``(m,)`` int32 (sorted), xy ``(m, 2)`` float64, depth ``(m,)`` float64.
    """
    a, b = int(self.obs_offsets[index]), int(self.obs_offsets[index + 1])
    return self.obs_point[a:b], self.obs_xy[a:b], self.obs_depth[a:b]

  def num_observations(self) -> int:
    return int(self.obs_offsets[-1])


def _wrap_pycolmap_error(path: Path, err: Exception) -> SfmDataError:
  return SfmDataError(f"cannot read the COLMAP model at {path}: {type(err).__name__}: {err}")


def read_reconstruction(model_dir: str | os.PathLike):
  """Read a COLMAP sparse model (``.bin`` or ``.txt``) with pycolmap, checking consistency.

  Raises:
    SfmDataError: folder missing, unreadable/inconsistent model (e.g. an image referencing
      a missing camera), no registered image or no 3D point.
  """
  import pycolmap

  model_dir = Path(model_dir)
  if not model_dir.is_dir():
    raise SfmDataError(f"sparse model folder {model_dir} does not exist")
  try:
    rec = pycolmap.Reconstruction(str(model_dir))
  except Exception as err:  # pycolmap raises ValueError/IndexError/RuntimeError
    raise _wrap_pycolmap_error(model_dir, err) from err
  for image_id, image in rec.images.items():
    if not rec.exists_camera(image.camera_id):
      raise SfmDataError(
        f"{model_dir}: image {image.name!r} (id {image_id}) references "
        f"missing camera {image.camera_id}"
      )
  registered = [iid for iid, im in rec.images.items() if im.has_pose]
  if not registered:
    raise SfmDataError(f"{model_dir}: the reconstruction has no registered image")
  if rec.num_points3D() == 0:
    raise SfmDataError(f"{model_dir}: the reconstruction has no 3D point")
  return rec


def _project_frame(
  camera: CameraSpec,
  cam_from_world: np.ndarray,
  xyz: np.ndarray,
  mask: np.ndarray,
  min_depth: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Project world points into one processed frame.

  Args:
    camera: processed camera; cam_from_world: ``(3, 4)``; xyz: ``(m, 3)``; mask: ``(H, W)``.
  Returns:
    keep ``(m,)`` bool, xy ``(m, 2)`` float64 (NaN where not in front), depth ``(m,)``.
  """
  pc = xyz @ cam_from_world[:, :3].T + cam_from_world[:, 3]
  depth = pc[:, 2]
  front = depth > min_depth
  xy = np.full((xyz.shape[0], 2), np.nan)
  if front.any():
    xy[front] = camera.project(pc[front])
  h, w = mask.shape
  with np.errstate(invalid="ignore"):
    ij = np.floor(xy + 0.5)
    inside = (
      front
      & np.isfinite(ij).all(axis=1)
      & (ij[:, 0] >= 0)
      & (ij[:, 0] < w)
      & (ij[:, 1] >= 0)
      & (ij[:, 1] < h)
    )
  ix = np.where(inside, ij[:, 0], 0).astype(np.int64)
  iy = np.where(inside, ij[:, 1], 0).astype(np.int64)
  keep = inside & (mask[iy, ix] > 0)
  return keep, xy, depth


def prune_outliers(
  obs_frame: np.ndarray,
  obs_point: np.ndarray,
  obs_xy: np.ndarray,
  obs_depth: np.ndarray,
  images: Callable[[int], np.ndarray],
  num_frames: int,
  inlier_percentage: float,
  outlier_frame_fraction: float,
) -> np.ndarray:
  """Flag outlier observations by ``depth^2 * brightness`` per frame; return removed points.

  Args:
    obs_frame, obs_point: ``(M,)`` int frame and point index of each observation.
    obs_xy: ``(M, 2)`` float64; obs_depth: ``(M,)`` float64.
    images: frame index -> ``(H, W, 3)`` uint8 processed frame.
    num_frames: N.
    inlier_percentage: central fraction of each frame's values considered inliers.
    outlier_frame_fraction: remove a point flagged in more than this fraction of its frames.
  Returns:
    Sorted ``(R,)`` array of removed point indices.
  """
  flagged = np.zeros(obs_point.shape[0], bool)
  lo_q, hi_q = 50.0 * (1.0 - inlier_percentage), 50.0 * (1.0 + inlier_percentage)
  for k in range(num_frames):
    sel = np.nonzero(obs_frame == k)[0]
    if sel.size == 0:
      continue
    img = images(k)
    ij = np.floor(obs_xy[sel] + 0.5).astype(np.int64)
    brightness = img[ij[:, 1], ij[:, 0]].max(axis=-1).astype(np.float64) / 255.0
    value = obs_depth[sel] ** 2 * brightness
    lo, hi = np.percentile(value, [lo_q, hi_q])
    flagged[sel] = (value < lo) | (value > hi)
  num_points = int(obs_point.max()) + 1 if obs_point.size else 0
  seen = np.bincount(obs_point, minlength=num_points)
  bad = np.bincount(obs_point, weights=flagged.astype(np.float64), minlength=num_points)
  return np.nonzero((seen > 0) & (bad > outlier_frame_fraction * seen))[0]


def load_sequence(
  seq_dir: str | os.PathLike,
  config: ProcessingConfig | None = None,
  *,
  cache_images: bool = True,
  name: str | None = None,
) -> SfmSequence:
  """Read a sequence folder into an :class:`SfmSequence`.

  Args:
    seq_dir: folder with ``images/``, the sparse model and an optional mask.
    config: processing options (default :class:`ProcessingConfig`).
    cache_images: load all processed frames into memory now (otherwise lazily from disk).
    name: sequence name (default: folder name).
  Returns:
    The sequence; unregistered images (no pose) are skipped.
  Raises:
    SfmDataError: missing folder/images, bad model, mask of the wrong size, cameras of
      different sizes, no valid observation.
  """
  config = config or ProcessingConfig()
  seq_dir = Path(seq_dir)
  name = name or seq_dir.name
  images_dir = seq_dir / config.images_subdir
  if not images_dir.is_dir():
    raise SfmDataError(f"sequence {seq_dir}: image folder {images_dir} does not exist")
  rec = read_reconstruction(seq_dir / config.sparse_subdir)

  files = list_image_files(images_dir)
  rank = {n: k for k, n in enumerate(files)}
  reg = [im for im in rec.images.values() if im.has_pose]
  reg.sort(key=lambda im: natural_key(im.name))
  missing = [im.name for im in reg if im.name not in rank or not (images_dir / im.name).is_file()]
  if missing:
    more = f" (and {len(missing) - 5} more)" if len(missing) > 5 else ""
    raise SfmDataError(
      f"sequence {seq_dir}: {len(missing)} image(s) of the model are missing from "
      f"{images_dir}: {', '.join(missing[:5])}{more}"
    )

  cams = {im.image_id: rec.cameras[im.camera_id] for im in reg}
  sizes = {(int(c.height), int(c.width)) for c in cams.values()}
  if len(sizes) != 1:
    raise SfmDataError(f"sequence {seq_dir}: cameras have different image sizes {sorted(sizes)}")
  original_size = sizes.pop()

  mask_path = seq_dir / config.mask_name
  mask0 = None
  if config.mask_name and mask_path.is_file():
    mask0 = read_mask(mask_path)
    if mask0.shape != original_size:
      raise SfmDataError(
        f"mask {mask_path} has size {mask0.shape}, but the frames (cameras) "
        f"have size {original_size}"
      )
  transform = compute_frame_transform(original_size, mask0, config)
  h, w = transform.size
  mask = transform.apply_mask(mask0) if mask0 is not None else np.ones((h, w), np.uint8)

  # Check the actual image size once (first frame) for a clear error.
  first = cv2.imread(str(images_dir / reg[0].name), cv2.IMREAD_UNCHANGED)
  if first is None:
    raise SfmDataError(f"cannot read image file {images_dir / reg[0].name}")
  if first.shape[:2] != original_size:
    raise SfmDataError(
      f"image {images_dir / reg[0].name} has size {first.shape[:2]}, but its COLMAP "
      f"camera says {original_size}"
    )

  n = len(reg)
  frame_of_image = {im.image_id: k for k, im in enumerate(reg)}
  poses = np.stack([np.asarray(im.cam_from_world().matrix(), np.float64) for im in reg])
  cam_specs = []
  for im in reg:
    c = cams[im.image_id]
    cam_specs.append(
      CameraSpec(
        c.model_name, int(c.width), int(c.height), np.array(c.params, np.float64)
      ).transformed(transform)
    )
  pmax = max(len(c.params) for c in cam_specs)
  cam_params = np.full((n, pmax), np.nan)
  for k, c in enumerate(cam_specs):
    cam_params[k, : len(c.params)] = c.params
  kmats = np.stack([c.k_matrix() for c in cam_specs])

  # Tracks -> (frame, point) pairs.
  pids = np.array(sorted(rec.points3D.keys()), np.int64)
  xyz = (
    np.stack([np.asarray(rec.points3D[int(p)].xyz, np.float64) for p in pids])
    if pids.size
    else np.zeros((0, 3))
  )
  tf, tp = [], []
  for pidx, pid in enumerate(pids):
    for el in rec.points3D[int(pid)].track.elements:
      k = frame_of_image.get(el.image_id)
      if k is not None:
        tf.append(k)
        tp.append(pidx)
  pairs = np.unique(np.array([tf, tp], np.int64).reshape(2, -1).T, axis=0)  # sorted by frame, point

  keep_all = np.zeros(pairs.shape[0], bool)
  xy_all = np.zeros((pairs.shape[0], 2))
  depth_all = np.zeros(pairs.shape[0])
  starts = np.searchsorted(pairs[:, 0], np.arange(n + 1))
  for k in range(n):
    a, b = starts[k], starts[k + 1]
    if a == b:
      continue
    keep, xy, depth = _project_frame(
      cam_specs[k], poses[k], xyz[pairs[a:b, 1]], mask, config.min_depth
    )
    keep_all[a:b], xy_all[a:b], depth_all[a:b] = keep, xy, depth
  obs_frame, obs_point = pairs[keep_all, 0], pairs[keep_all, 1]
  obs_xy, obs_depth = xy_all[keep_all], depth_all[keep_all]

  paths = [str(images_dir / im.name) for im in reg]
  loader = DiskFrameLoader(paths, transform)
  images = [None] * n if cache_images or config.inlier_percentage is not None else None

  def get_image(k: int) -> np.ndarray:
    if images is not None and images[k] is not None:
      return images[k]
    img = loader(k)
    if images is not None:
      images[k] = img
    return img

  removed = np.zeros(0, np.int64)
  if config.inlier_percentage is not None and obs_point.size:
    removed = prune_outliers(
      obs_frame,
      obs_point,
      obs_xy,
      obs_depth,
      get_image,
      n,
      config.inlier_percentage,
      config.outlier_frame_fraction,
    )
    ok = ~np.isin(obs_point, removed)
    obs_frame, obs_point, obs_xy, obs_depth = (
      obs_frame[ok],
      obs_point[ok],
      obs_xy[ok],
      obs_depth[ok],
    )

  if obs_point.size == 0:
    raise SfmDataError(
      f"sequence {seq_dir}: no 3D point projects inside the (masked) processed frames"
    )
  # Compact the point arrays to the observed points.
  used = np.unique(obs_point)
  remap = np.full(len(pids), -1, np.int64)
  remap[used] = np.arange(used.size)
  obs_point = remap[obs_point].astype(np.int32)
  order = np.lexsort((obs_point, obs_frame))
  obs_frame, obs_point, obs_xy, obs_depth = (
    obs_frame[order],
    obs_point[order],
    obs_xy[order],
    obs_depth[order],
  )
  offsets = np.searchsorted(obs_frame, np.arange(n + 1)).astype(np.int64)

  seq = SfmSequence(
    name=name,
    names=tuple(im.name for im in reg),
    frame_numbers=np.array([rank[im.name] for im in reg], np.int64),
    cam_from_world=poses,
    K=kmats,
    camera_models=tuple(c.model for c in cam_specs),
    camera_params=cam_params,
    mask=mask,
    points3d=xyz[used],
    point_ids=pids[used],
    obs_offsets=offsets,
    obs_point=obs_point,
    obs_xy=obs_xy,
    obs_depth=obs_depth,
    loader=loader,
    images=images if cache_images else None,
    meta={
      "source": str(seq_dir),
      "original_size": list(original_size),
      "scaled_size": list(transform.scaled_size),
      "crop": list(transform.crop),
      "num_pruned_points": int(removed.size),
      "processing": dataclasses.asdict(config),
    },
  )
  if cache_images:
    seq.cache_images()
  return seq


def find_sequence_dirs(root: str | os.PathLike, images_subdir: str = "images") -> list[Path]:
  """Sequence folders directly under ``root`` (those containing ``images/``), sorted by name.

  ``root`` itself is returned when it is a sequence folder.
  """
  root = Path(root)
  if not root.is_dir():
    raise SfmDataError(f"sequence root {root} does not exist")
  if (root / images_subdir).is_dir():
    return [root]
  dirs = sorted(
    (p for p in root.iterdir() if (p / images_subdir).is_dir()), key=lambda p: natural_key(p.name)
  )
  if not dirs:
    raise SfmDataError(f"no sequence folder (with {images_subdir}/) under {root}")
  return dirs


def load_sequences(
  root_or_dirs,
  config: ProcessingConfig | None = None,
  *,
  cache_images: bool = True,
  progress: bool = False,
) -> list[SfmSequence]:
  """Load several sequences: a root folder of sequence folders, or a list of sequence folders."""
  if isinstance(root_or_dirs, (str, os.PathLike)):
    dirs = find_sequence_dirs(root_or_dirs, (config or ProcessingConfig()).images_subdir)
  else:
    dirs = [Path(d) for d in root_or_dirs]
  it = dirs
  if progress:
    from tqdm import tqdm

    it = tqdm(dirs, desc="sequences", unit="seq")
  return [load_sequence(d, config, cache_images=cache_images) for d in it]
