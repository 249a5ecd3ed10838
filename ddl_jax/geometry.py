"""Cameras, projection and frame transforms, in the pixel-centre convention.

Coordinates (docs/CONVENTIONS.md): a point is ``(x, y)`` with integer values at pixel
centres; COLMAP's image coordinates put the origin at the top-left *corner* of the image, so
``x_colmap = x + 0.5``. A 3x3 ``K`` is in our convention (``x = K[0,0] X / Z + K[0,2]``);
``cam_from_world`` is ``(3, 4)`` ``[R | t]`` with ``X_cam = R X_world + t``.

Frame transforms (downsample by an integer factor ``f``, then crop): frames of size
``(H0, W0)`` are resized with ``cv2.INTER_AREA`` to ``(H0 // f, W0 // f)``. With per-axis
scales ``sx = (W0 // f) / W0`` and ``sy = (H0 // f) / H0``, COLMAP coordinates map as
``u -> u * sx``, i.e. ours as ``x -> (x + 0.5) * sx - 0.5``; a crop offset ``(x0, y0)`` maps
``x -> x - x0``. A camera's ``fx, fy, cx, cy`` (COLMAP) become
``fx * sx, fy * sy, cx * sx - x0, cy * sy - y0``; distortion parameters act on normalised
coordinates and are unchanged. A downsampled mask pixel is inside the field of view only if
*all* the source pixels it averages are inside (conservative).

A leaf module: numpy, OpenCV, pycolmap (inside functions; see :mod:`ddl_jax.sequences` for
the order in which it must load) and :mod:`ddl_jax.errors`.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from ddl_jax.errors import SequenceError

PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")


# ----------------------------------------------------------------------------- pinhole


def project(K: np.ndarray, cam_from_world: np.ndarray, xyz: np.ndarray):
  """World points ``xyz`` (N, 3) -> pixels (N, 2) (our convention) and camera z (N,)."""
  cam = xyz @ cam_from_world[:, :3].T + cam_from_world[:, 3]
  z = cam[:, 2]
  with np.errstate(divide="ignore", invalid="ignore"):
    uv = cam[:, :2] / z[:, None]
  return uv * K[[0, 1], [0, 1]] + K[:2, 2], z


def backproject(
  K: np.ndarray, cam_from_world: np.ndarray, xy: np.ndarray, z: np.ndarray
) -> np.ndarray:
  """Pixels ``xy`` (N, 2) with camera depth ``z`` (N,) -> world points (N, 3)."""
  cam = np.concatenate([(xy - K[:2, 2]) / K[[0, 1], [0, 1]], np.ones((len(xy), 1))], 1) * z[:, None]
  return (cam - cam_from_world[:, 3]) @ cam_from_world[:, :3]


# ----------------------------------------------------------------------------- frame transforms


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
      raise SequenceError(f"image of size {image.shape[:2]} does not match {self.original_size}")
    if tuple(self.scaled_size) != tuple(self.original_size):
      image = cv2.resize(
        image, (self.scaled_size[1], self.scaled_size[0]), interpolation=cv2.INTER_AREA
      )
    y0, x0, h, w = self.crop
    return np.ascontiguousarray(image[y0 : y0 + h, x0 : x0 + w])

  def apply_mask(self, mask: np.ndarray) -> np.ndarray:
    """Downsample (conservatively) and crop a ``(H0, W0)`` 0/1 mask; returns uint8 0/1."""
    if mask.shape != tuple(self.original_size):
      raise SequenceError(f"mask of size {mask.shape} does not match {self.original_size}")
    m = mask.astype(np.float32)
    if tuple(self.scaled_size) != tuple(self.original_size):
      m = cv2.resize(m, (self.scaled_size[1], self.scaled_size[0]), interpolation=cv2.INTER_AREA)
    m = (m >= 1.0 - 1e-4).astype(np.uint8)
    y0, x0, h, w = self.crop
    return np.ascontiguousarray(m[y0 : y0 + h, x0 : x0 + w])


def compute_frame_transform(
  original_size: tuple[int, int],
  mask: np.ndarray | None,
  *,
  downsample: int = 1,
  stride: int | None = 32,
  target_size: tuple[int, int] | None = None,
) -> FrameTransform:
  """Choose the downsampled size and the crop window.

  The crop's height and width are multiples of ``stride`` (or exactly ``target_size``),
  centred on the bounding box of the downsampled mask (the whole frame without a mask) and
  clamped to the frame; ``stride=None`` and no ``target_size``: no crop.

  Args:
    original_size: ``(H0, W0)``.
    mask: optional ``(H0, W0)`` 0/1 mask of the field of view.
    downsample: integer factor ``f`` (1 = none).
    stride: crop sides are multiples of this, or ``None``.
    target_size: optional exact ``(height, width)`` of the crop (overrides ``stride``).
  Returns:
    The :class:`FrameTransform`.
  """
  h0, w0 = int(original_size[0]), int(original_size[1])
  f = int(downsample)
  h1, w1 = h0 // f, w0 // f
  if h1 < 1 or w1 < 1:
    raise SequenceError(f"downsample factor {f} is too large for frames of size {(h0, w0)}")
  scale_only = FrameTransform((h0, w0), (h1, w1), (0, 0, h1, w1))
  if mask is not None:
    m = scale_only.apply_mask(mask)
    rows, cols = np.nonzero(m.any(axis=1))[0], np.nonzero(m.any(axis=0))[0]
    if rows.size == 0:
      raise SequenceError("mask is empty after downsampling (no pixel inside the field of view)")
    box = (rows[0], rows[-1] + 1, cols[0], cols[-1] + 1)
  else:
    box = (0, h1, 0, w1)

  def side(lo: int, hi: int, full: int, target: int | None) -> tuple[int, int]:
    extent = hi - lo
    if target is not None:
      n = target
      if n > full:
        raise SequenceError(f"target size {n} exceeds the downsampled frame size {full}")
    elif stride is None:
      return 0, full
    else:
      s = int(stride)
      n = int(math.ceil(extent / s)) * s
      if n > full:
        n = (full // s) * s
      if n == 0:
        raise SequenceError(f"downsampled frame side {full} is smaller than the stride {s}")
    start = int(math.floor((lo + hi) / 2.0 - n / 2.0 + 0.5))
    return int(min(max(start, 0), full - n)), n

  tgt = target_size or (None, None)
  y0, h = side(box[0], box[1], h1, tgt[0])
  x0, w = side(box[2], box[3], w1, tgt[1])
  return FrameTransform((h0, w0), (h1, w1), (y0, x0, h, w))


# ----------------------------------------------------------------------------- cameras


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

  @classmethod
  def from_pycolmap(cls, camera) -> "CameraSpec":
    """The spec of a ``pycolmap.Camera``."""
    return cls(
      camera.model_name, int(camera.width), int(camera.height), np.array(camera.params, np.float64)
    )

  @classmethod
  def from_k(cls, K: np.ndarray, height: int, width: int) -> "CameraSpec":
    """PINHOLE camera of a ``K`` in our convention (principal point + 0.5 in COLMAP's)."""
    K = np.asarray(K, np.float64)
    params = np.array([K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5], np.float64)
    return cls("PINHOLE", int(width), int(height), params)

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


def visible_projections(
  camera: CameraSpec,
  cam_from_world: np.ndarray,
  xyz: np.ndarray,
  mask: np.ndarray,
  min_depth: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Project world points into one frame and say which land inside it.

  A point is kept when it is in front of the camera (``Z > min_depth``) and its nearest
  pixel ``(floor(x + 0.5), floor(y + 0.5))`` is inside the frame and inside ``mask``.

  Args:
    camera: the frame's camera; cam_from_world: ``(3, 4)``; xyz: ``(m, 3)``;
    mask: ``(H, W)`` (non-zero inside; its shape is the frame's size).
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
