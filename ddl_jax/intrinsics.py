"""Known intrinsics for a reconstruction from frames: `--camera` and `--fov`.

Without them COLMAP guesses the focal length (1.2 x the larger side, about 45 deg across)
and refines it, which a slowly moving camera or a mostly planar scene does not constrain.
A calibration gives the mapper the true camera, held fixed.

Accepted `--camera` values (the camera of the *input* frames, before `--size` scales and
crops them; `frames_camera` maps it onto the written frames):

- an OpenCV calibration file (`.yml`, `.yaml`, `.xml`, `.json`; `cv2.FileStorage`) with
  `camera_matrix` (3x3), optional `distortion_coefficients` (4, 5 or 8 values) and
  `image_width` / `image_height` (absent: the input's size);
- a COLMAP model folder or its `cameras.txt` / `cameras.bin` (the first camera);
- a camera in COLMAP's text form, `MODEL WIDTH HEIGHT PARAMS...`, e.g.
  `"PINHOLE 640 480 520 520 320 240"` (COLMAP's corner convention; commas allowed).

A calibration made at another resolution of the same aspect ratio is scaled to the input's.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from ddl_jax.errors import SequenceError
from ddl_jax.geometry import CameraSpec, FrameTransform

_OPENCV_SUFFIXES = (".yml", ".yaml", ".xml", ".json")
_OPENCV_LENGTHS = (4, 5, 8)  # distortion vectors: k1 k2 p1 p2 [k3 [k4 k5 k6]]
_ASPECT_TOL = 0.01  # a calibration's aspect ratio may differ from the input's by this share


def _model_params(model: str, name: str) -> int:
  import pycolmap

  model_id = pycolmap.CameraModelId.__members__.get(model)
  if model_id is None or model == "INVALID":
    raise SequenceError(f"--camera {name!r}: unknown COLMAP camera model {model!r}")
  return len(pycolmap.Camera.create_from_model_id(0, model_id, 1.0, 1, 1).params)


def _from_text(text: str, name: str | None = None) -> CameraSpec:
  name = text if name is None else name
  parts = [p for p in re.split(r"[\s,]+", text.strip()) if p]
  usage = "expected MODEL WIDTH HEIGHT PARAMS..., e.g. 'PINHOLE 640 480 520 520 320 240'"
  if len(parts) < 4:
    raise SequenceError(f"--camera {name!r}: no such file, and not a camera ({usage})")
  model = parts[0].upper()
  try:
    width, height = int(parts[1]), int(parts[2])
    params = np.array([float(p) for p in parts[3:]], np.float64)
  except ValueError:
    raise SequenceError(f"--camera {name!r}: not a camera ({usage})") from None
  if width <= 0 or height <= 0:
    raise SequenceError(f"--camera {name!r}: width and height must be positive")
  want = _model_params(model, name)
  if len(params) != want:
    raise SequenceError(f"--camera {name!r}: {model} takes {want} parameters, got {len(params)}")
  return CameraSpec(model, width, height, params)


def _from_opencv(path: Path, input_shape) -> CameraSpec:
  import cv2

  fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
  try:
    if not fs.isOpened():
      raise SequenceError(f"--camera {path}: cannot read it as an OpenCV calibration file")
    k = fs.getNode("camera_matrix").mat()
    d = fs.getNode("distortion_coefficients").mat()
    w, h = fs.getNode("image_width").real(), fs.getNode("image_height").real()
  finally:
    fs.release()
  if k is None or k.shape != (3, 3):
    raise SequenceError(f"--camera {path}: no 3x3 camera_matrix")
  width, height = (int(w), int(h)) if w > 0 and h > 0 else (input_shape[1], input_shape[0])
  fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2] + 0.5, k[1, 2] + 0.5  # OpenCV: pixel centres
  dist = np.zeros(0) if d is None else np.asarray(d, np.float64).ravel()
  if not np.any(dist):
    return CameraSpec("PINHOLE", width, height, np.array([fx, fy, cx, cy]))
  if dist.size not in _OPENCV_LENGTHS:
    raise SequenceError(
      f"--camera {path}: distortion_coefficients has {dist.size} values (4, 5 or 8 expected)"
    )
  coeffs = np.zeros(8)
  coeffs[: dist.size] = dist  # OpenCV order k1 k2 p1 p2 k3 k4 k5 k6, as COLMAP's FULL_OPENCV
  model = "OPENCV" if dist.size == 4 or not np.any(coeffs[4:]) else "FULL_OPENCV"
  keep = 4 if model == "OPENCV" else 8
  return CameraSpec(model, width, height, np.concatenate([[fx, fy, cx, cy], coeffs[:keep]]))


def _from_colmap(path: Path) -> CameraSpec:
  from ddl_jax.sequences import read_sparse_model

  if path.is_dir():
    try:
      rec = read_sparse_model(path)
    except SequenceError as e:
      raise SequenceError(f"--camera {path}: {e}") from None
    return CameraSpec.from_pycolmap(rec.cameras[sorted(rec.cameras)[0]])
  if path.name != "cameras.txt":
    raise SequenceError(
      f"--camera {path}: not a calibration file (.yml, .yaml, .xml, .json), a COLMAP model "
      "folder or cameras.txt"
    )
  lines = [ln for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
  if not lines:
    raise SequenceError(f"--camera {path}: holds no camera")
  return _from_text(lines[0].split(None, 1)[1] if len(lines[0].split()) > 1 else "", str(path))


def read_camera(spec: str, input_shape: tuple[int, int]) -> CameraSpec:
  """The camera of the input frames `(H, W)` `input_shape` from a `--camera` value.

  Raises SequenceError naming `spec`: unreadable, an unknown model, the wrong number of
  parameters, or an aspect ratio other than the input's.
  """
  path = Path(spec)
  if path.exists():
    if path.is_file() and path.suffix.lower() in _OPENCV_SUFFIXES:
      cam = _from_opencv(path, input_shape)
    else:
      cam = _from_colmap(path)
  else:
    cam = _from_text(spec)
  return at_size(cam, input_shape, spec)


def at_size(cam: CameraSpec, shape: tuple[int, int], name) -> CameraSpec:
  """`cam` scaled to images of `(H, W)` `shape` of its aspect ratio (SequenceError naming
  `name` for another aspect ratio)."""
  h, w = shape
  if (cam.height, cam.width) == (h, w):
    return cam
  if abs(cam.width / cam.height - w / h) > _ASPECT_TOL * (w / h):
    raise SequenceError(
      f"--camera {name}: calibrated at {cam.width}x{cam.height}, the input is {w}x{h} "
      "(another aspect ratio: calibrate at the input's size)"
    )
  return cam.transformed(FrameTransform((cam.height, cam.width), (h, w), (0, 0, h, w)))


def fov_camera(fov_deg: float, input_shape: tuple[int, int]) -> CameraSpec:
  """SIMPLE_PINHOLE camera of the input with horizontal field of view `fov_deg` (0-180)."""
  if not 0.0 < float(fov_deg) < 180.0:
    raise SequenceError(f"--fov {fov_deg}: the horizontal field of view must be in (0, 180) deg")
  h, w = input_shape
  f = 0.5 * w / math.tan(math.radians(float(fov_deg)) / 2.0)
  return CameraSpec("SIMPLE_PINHOLE", int(w), int(h), np.array([f, w / 2.0, h / 2.0]))


def frames_camera(camera: CameraSpec, transform: FrameTransform) -> CameraSpec:
  """The camera of frames made from the input by `transform` (scaled, then centre-cropped)."""
  if (camera.height, camera.width) != tuple(transform.original_size):
    raise SequenceError(
      f"camera of {camera.width}x{camera.height} for frames of "
      f"{transform.original_size[1]}x{transform.original_size[0]}"
    )
  return camera.transformed(transform)
