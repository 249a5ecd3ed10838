"""The one reader of a sequence folder, shared by training, evaluation and SfM.

A sequence folder (docs/CONVENTIONS.md) holds ``images/`` (the frames), an optional
``mask.png`` (255 inside the field of view), an optional ``ground_truth.npz`` and an optional
COLMAP model ``sparse/0``. This module lists, orders and reads them; every problem raises
:class:`~ddl_jax.errors.SequenceError` naming the file or folder.

Frames (:func:`list_frames`): every file under ``images/``, in sub-folders too, whose
extension is one of :data:`IMAGE_EXTENSIONS` in any letter case; names starting with ``.``
(hidden files and folders) are skipped and symbolic links to folders are not followed. A
frame's name is its ``/``-separated path relative to ``images/`` (the name COLMAP gives it).
Frames are in natural order (:func:`natural_sort_key`): component by component, runs of
digits compare as numbers and the rest case-insensitively, so ``frame2.png`` comes before
``frame10.PNG``; names that compare equal that way are ordered by their exact text.

A leaf module: it imports numpy, OpenCV, pycolmap (inside functions) and
:mod:`ddl_jax.errors` only.

pycolmap 4.2.1 wheel quirk: if ``import pycolmap`` is the first thing to load libz into the
process, later zlib users (Python's zlib, OpenCV's PNG writer) abort with "free(): invalid
pointer". Importing zlib / cv2 / h5py / jax (or ``ddl_jax``, whose ``__init__`` imports
zlib) before pycolmap avoids it; this module imports zlib and cv2 before any pycolmap
import for that reason.
"""

from __future__ import annotations

import os
import re
import zlib  # noqa: F401  (must be loaded before pycolmap, see module docstring)
from pathlib import Path

import cv2
import numpy as np

from ddl_jax.errors import SequenceError

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
IMAGES_DIR = "images"
MASK_FILE = "mask.png"
GROUND_TRUTH_FILE = "ground_truth.npz"
SPARSE_DIR = "sparse/0"

_DIGITS = re.compile(r"(\d+)")


# ----------------------------------------------------------------------------- listing


def natural_sort_key(name: str) -> tuple:
  """Sort key of a frame (or folder) name: see the module docstring.

  ``/`` separates components; in each, digit runs compare as integers and text
  case-insensitively; the exact name breaks ties (``a.png`` / ``A.png``, ``1.png`` / ``01.png``).
  """
  parts = tuple(
    tuple(int(t) if k % 2 else t.lower() for k, t in enumerate(_DIGITS.split(part)))
    for part in name.split("/")
  )
  return parts, name


def is_image_name(name: str) -> bool:
  """Whether a file name has one of :data:`IMAGE_EXTENSIONS` (any case) and is not hidden."""
  return not name.startswith(".") and os.path.splitext(name)[1].lower() in IMAGE_EXTENSIONS


def list_frames(seq_dir, images_subdir: str = IMAGES_DIR) -> list[str]:
  """Frame names of a sequence folder (relative to ``images/``, ``/``-separated, natural order).

  Raises:
    SequenceError: ``images/`` is missing or holds no image.
  """
  seq = Path(seq_dir)
  img_dir = seq / images_subdir
  if not img_dir.is_dir():
    raise SequenceError(
      f"sequence folder {seq}: no {images_subdir}/ folder ({img_dir} does not exist)"
    )
  names = []
  for root, dirs, files in os.walk(img_dir):
    dirs[:] = [d for d in dirs if not d.startswith(".")]
    rel = Path(root).relative_to(img_dir)
    names.extend((rel / f).as_posix() for f in files if is_image_name(f))
  if not names:
    raise SequenceError(
      f"image folder {img_dir} contains no images ({', '.join(IMAGE_EXTENSIONS)}, any case)"
    )
  return sorted(names, key=natural_sort_key)


def _check_gaps(img_dir: Path, names: list[str]) -> None:
  """SequenceError when the numbered frames of one folder skip numbers (any regular step)."""
  folders: dict[str, list[str]] = {}
  for n in names:
    folders.setdefault(n.rpartition("/")[0], []).append(n.rpartition("/")[2])
  for folder, files in folders.items():
    stems = [Path(f).stem for f in files]
    if len(files) < 2 or not all(s.isdigit() for s in stems):
      continue
    idx = np.array([int(s) for s in stems])
    step = max(int(np.min(np.diff(idx))), 1)
    missing = sorted(set(np.arange(idx[0], idx[-1] + 1, step).tolist()) - set(idx.tolist()))
    if missing:
      where = img_dir / folder if folder else img_dir
      width, ext = len(stems[0]), Path(files[0]).suffix
      shown = ", ".join(f"{m:0{width}d}{ext}" for m in missing[:10])
      more = f" and {len(missing) - 10} more" if len(missing) > 10 else ""
      raise SequenceError(
        f"image folder {where} is missing frames: {shown}{more} "
        f"(found {len(files)} frames numbered {idx[0]}..{idx[-1]}; pass allow_gaps=True "
        "to accept a subsampled sequence)"
      )


def list_images(seq_dir, allow_gaps: bool = False) -> list[str]:
  """:func:`list_frames` of a sequence that must be complete (SfM and evaluation).

  Raises SequenceError naming the folder when, in addition to :func:`list_frames`' checks,
  numbered frames have gaps (e.g. ``00000003.png`` missing between ``00000002.png`` and
  ``00000004.png``; ``allow_gaps=True`` accepts them) or ``ground_truth.npz`` lists frames
  that are not on disk.
  """
  seq = Path(seq_dir)
  names = list_frames(seq)
  if not allow_gaps:
    _check_gaps(seq / IMAGES_DIR, names)
  gt = load_ground_truth(seq)
  if gt is not None:
    on_disk = set(names)
    missing = [n for n in gt["names"] if n not in on_disk]
    if missing:
      raise SequenceError(
        f"image folder {seq / IMAGES_DIR} is missing frames listed in "
        f"{seq / GROUND_TRUTH_FILE}: "
        + ", ".join(missing[:10])
        + (" ..." if len(missing) > 10 else "")
      )
  return names


def find_sequence_dirs(root, images_subdir: str = IMAGES_DIR) -> list[Path]:
  """Sequence folders directly under ``root`` (those containing ``images/``), natural order.

  ``root`` itself is returned when it is a sequence folder.
  """
  root = Path(root)
  if not root.is_dir():
    raise SequenceError(f"sequence root {root} does not exist")
  if (root / images_subdir).is_dir():
    return [root]
  dirs = sorted(
    (p for p in root.iterdir() if (p / images_subdir).is_dir()),
    key=lambda p: natural_sort_key(p.name),
  )
  if not dirs:
    raise SequenceError(f"no sequence folder (with {images_subdir}/) under {root}")
  return dirs


# ----------------------------------------------------------------------------- images and mask


def _size_text(shape) -> str:
  return f"{shape[1]}x{shape[0]}"


def _truncated_jpeg(path) -> bool:
  """A JPEG file whose last scan has no end-of-image marker after it (a cut-off file).

  Inside a scan's entropy-coded data every 0xFF byte is stuffed, so the markers SOS (FFDA)
  and EOI (FFD9) found there are real ones; data appended after the end is allowed."""
  with open(path, "rb") as f:
    if f.read(2) != b"\xff\xd8":
      return False
    data = f.read()
  sos = data.rfind(b"\xff\xda")
  return sos >= 0 and data.find(b"\xff\xd9", sos) < 0


def read_image(path, shape: tuple[int, int] | None = None) -> np.ndarray:
  """An image file as ``(H, W, 3)`` uint8 RGB.

  Args:
    path: the file.
    shape: optional expected ``(H, W)`` (the size of the sequence's frames).
  Raises:
    SequenceError naming the file: missing, unreadable, or not of size ``shape``.
  """
  img = cv2.imread(str(path), cv2.IMREAD_COLOR)
  if img is None:
    why = "corrupt or not an image" if Path(path).is_file() else "no such file"
    raise SequenceError(f"cannot read image file {path} ({why})")
  if _truncated_jpeg(path):  # OpenCV decodes those, greying out the missing rows
    raise SequenceError(f"cannot read image file {path} (truncated JPEG: no end after its data)")
  if shape is not None and img.shape[:2] != tuple(shape):
    raise SequenceError(
      f"image {path} is {_size_text(img.shape)} pixels, the sequence's frames are "
      f"{_size_text(shape)}"
    )
  return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def load_image(seq_dir, name: str, shape: tuple[int, int] | None = None) -> np.ndarray:
  """Frame ``name`` of a sequence folder (``SEQ/images/name``): :func:`read_image`."""
  return read_image(Path(seq_dir) / IMAGES_DIR / name, shape)


def image_size(seq_dir, names: list[str]) -> tuple[int, int]:
  """``(H, W)`` of the first frame (every frame of a sequence has that size)."""
  return load_image(seq_dir, names[0]).shape[:2]


def check_frames(seq_dir, names: list[str]) -> tuple[int, int]:
  """Read every frame ``names`` of a sequence folder once and return their ``(H, W)``.

  For a pipeline to call before it writes anything, so that a bad frame stops it at once
  rather than stages later. Raises SequenceError naming the first bad file: unreadable,
  truncated, or not of the first frame's size.
  """
  if not names:
    raise SequenceError(f"sequence {seq_dir} has no frames")
  shape = image_size(seq_dir, names)
  for name in names[1:]:
    load_image(seq_dir, name, shape)
  return shape


def read_mask(
  seq_dir, shape: tuple[int, int] | None = None, mask_name: str = MASK_FILE
) -> np.ndarray | None:
  """The field-of-view mask ``SEQ/mask.png`` as ``(H, W)`` uint8 0/1 (1 = value > 127).

  Returns ``None`` when the sequence has no mask (or ``mask_name`` is empty).
  Raises SequenceError naming the file when it is unreadable or not of size ``shape``.
  """
  if not mask_name:
    return None
  path = Path(seq_dir) / mask_name
  if not path.is_file():
    return None
  m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
  if m is None:
    raise SequenceError(f"cannot read mask file {path} (corrupt or not an image)")
  if shape is not None and m.shape != tuple(shape):
    raise SequenceError(
      f"mask {path} is {_size_text(m.shape)} pixels, the sequence's frames are {_size_text(shape)}"
    )
  return (m > 127).astype(np.uint8)


def load_mask(seq_dir, shape: tuple[int, int], margin: int = 0) -> np.ndarray:
  """Field-of-view mask ``(H, W)`` bool (all True without ``mask.png``).

  ``margin`` > 0 erodes the mask by that many pixels (drops points at the rim).
  """
  m = read_mask(seq_dir, shape)
  mask = np.ones(shape, bool) if m is None else m > 0
  if margin > 0:
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin + 1, 2 * margin + 1))
    padded = np.pad(mask.astype(np.uint8), margin, constant_values=0)
    mask = cv2.erode(padded, k)[margin:-margin, margin:-margin] > 0
  return mask


def saturated_pixels(image: np.ndarray, level: int, grow: int = 2) -> np.ndarray | None:
  """Pixels of an ``(H, W, 3)`` uint8 frame whose every channel is at least ``level``
  (over-exposed: a specular highlight, light reflected into the lens), grown by ``grow`` px,
  as ``(H, W)`` bool; ``None`` when there are none (or ``level`` is 0)."""
  image = np.asarray(image)
  if image.ndim != 3 or image.dtype != np.uint8:
    raise ValueError(f"saturated_pixels expects (H, W, C) uint8, got {image.dtype} {image.shape}")
  if not level:
    return None
  sat = (image.min(axis=2) >= level).astype(np.uint8)
  if not sat.any():
    return None
  if grow > 0:
    yy, xx = np.mgrid[-grow : grow + 1, -grow : grow + 1]
    sat = cv2.dilate(sat, (yy**2 + xx**2 <= grow**2).astype(np.uint8))  # a disk of radius grow
  return sat > 0


# ----------------------------------------------------------------------------- ground truth


def load_ground_truth(seq_dir, required: bool = False) -> dict | None:
  """``SEQ/ground_truth.npz`` as a dict, or ``None`` when there is none (and not ``required``).

  Keys: ``K`` (3, 3) float64 in the pixel-centre convention, ``cam_from_world`` (N, 3, 4)
  float64, ``names`` (list of N str, frame names), and any other array of the file.
  Raises SequenceError naming the file when it is unreadable or malformed (or missing and
  ``required``).
  """
  path = Path(seq_dir) / GROUND_TRUTH_FILE
  if not path.is_file():
    if required:
      raise SequenceError(f"ground truth {path} does not exist")
    return None
  try:
    with np.load(path) as z:
      gt = {k: z[k] for k in z.files}
  except Exception as exc:  # noqa: BLE001  (numpy raises OSError, ValueError, zipfile errors)
    raise SequenceError(f"cannot read ground truth {path}: {exc}") from exc
  for key in ("K", "cam_from_world", "names"):
    if key not in gt:
      raise SequenceError(f"ground truth {path} has no '{key}' array")
  n = len(gt["names"])
  if gt["K"].shape != (3, 3) or gt["cam_from_world"].shape != (n, 3, 4):
    raise SequenceError(
      f"ground truth {path}: K is {gt['K'].shape} and cam_from_world {gt['cam_from_world'].shape}"
      f", expected (3, 3) and ({n}, 3, 4) for {n} names"
    )
  gt["names"] = [str(name) for name in gt["names"]]
  return gt


# ----------------------------------------------------------------------------- COLMAP model


def read_sparse_model(model_dir):
  """A COLMAP sparse model (``.bin`` or ``.txt``) as a ``pycolmap.Reconstruction``.

  Raises:
    SequenceError naming the folder: missing, unreadable or inconsistent (e.g. an image
    referencing a missing camera), or empty (no registered image). A model without 3D
    points (known poses and cameras only) is read.
  """
  import pycolmap

  model_dir = Path(model_dir)
  if not model_dir.is_dir():
    raise SequenceError(f"COLMAP model folder {model_dir} does not exist")
  try:
    rec = pycolmap.Reconstruction(str(model_dir))
  except Exception as err:  # noqa: BLE001  (pycolmap raises ValueError/IndexError/RuntimeError)
    raise SequenceError(
      f"cannot read the COLMAP model at {model_dir}: {type(err).__name__}: {err}"
    ) from err
  for image_id, image in rec.images.items():
    if not rec.exists_camera(image.camera_id):
      raise SequenceError(
        f"{model_dir}: image {image.name!r} (id {image_id}) references "
        f"missing camera {image.camera_id}"
      )
  if not any(im.has_pose for im in rec.images.values()):
    raise SequenceError(f"{model_dir}: the reconstruction has no registered image")
  return rec
