"""Shared helpers of the SfM pipeline: sequence-folder reading, errors, stage stamps.

Coordinates follow docs/CONVENTIONS.md: points are (x, y) with integer = pixel centre;
COLMAP coordinates are ours + 0.5.

pycolmap 4.2.1 wheel quirk: if `import pycolmap` is the first thing to load libz into the
process, later zlib users (Python's zlib, OpenCV's PNG writer) abort with "free(): invalid
pointer". Importing zlib / cv2 / h5py / jax (or this package) before pycolmap avoids it;
this module imports zlib and cv2 first for that reason.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import zlib  # noqa: F401  (must be loaded before pycolmap, see module docstring)
from pathlib import Path
from typing import Any, Iterable

import cv2
import numpy as np

logger = logging.getLogger("ddl_jax.sfm")

#: Version of every file this package writes (HDF5 attribute / sidecar JSON field).
FORMAT_VERSION = 1
FORMAT_KEY = "ddl_sfm_format_version"
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


class SfMInputError(RuntimeError):
  """An input (sequence folder, image, database, model) is missing or unusable."""


# ----------------------------------------------------------------------------- sequence folder


def _natural_key(name: str):
  return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def list_images(seq_dir, allow_gaps: bool = False) -> list[str]:
  """Frame names (relative to SEQ/images/, naturally sorted) of a sequence folder.

  Raises SfMInputError naming the folder when images/ is missing or empty, when numbered
  frames have gaps (e.g. 00000003.png missing between 00000002.png and 00000004.png;
  `allow_gaps=True` accepts them), or when ground_truth.npz lists frames not on disk.
  """
  seq = Path(seq_dir)
  img_dir = seq / "images"
  if not img_dir.is_dir():
    raise SfMInputError(f"sequence folder {seq}: no images/ folder ({img_dir} does not exist)")
  names = sorted(
    (p.name for p in img_dir.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS),
    key=_natural_key,
  )
  if not names:
    raise SfMInputError(
      f"image folder {img_dir} contains no images ({', '.join(IMAGE_EXTENSIONS)})"
    )
  stems = [Path(n).stem for n in names]
  if not allow_gaps and all(s.isdigit() for s in stems) and len(names) > 1:
    idx = np.array([int(s) for s in stems])
    step = int(np.min(np.diff(idx))) if len(idx) > 1 else 1
    step = max(step, 1)
    expected = np.arange(idx[0], idx[-1] + 1, step)
    missing = sorted(set(expected.tolist()) - set(idx.tolist()))
    if missing:
      width = len(stems[0])
      ext = Path(names[0]).suffix
      shown = ", ".join(f"{m:0{width}d}{ext}" for m in missing[:10])
      more = f" and {len(missing) - 10} more" if len(missing) > 10 else ""
      raise SfMInputError(
        f"image folder {img_dir} is missing frames: {shown}{more} "
        f"(found {len(names)} frames numbered {idx[0]}..{idx[-1]}; pass allow_gaps=True "
        "to accept a subsampled sequence)"
      )
  gt_path = seq / "ground_truth.npz"
  if gt_path.exists():
    try:
      gt_names = [str(n) for n in np.load(gt_path)["names"]]
    except Exception as exc:  # noqa: BLE001
      raise SfMInputError(f"cannot read frame names from {gt_path}: {exc}") from exc
    missing = [n for n in gt_names if n not in set(names)]
    if missing:
      raise SfMInputError(
        f"image folder {img_dir} is missing frames listed in {gt_path}: "
        + ", ".join(missing[:10])
        + (" ..." if len(missing) > 10 else "")
      )
  return names


def load_image(seq_dir, name: str) -> np.ndarray:
  """RGB uint8 image (H, W, 3) SEQ/images/name; SfMInputError naming the file if unreadable."""
  path = Path(seq_dir) / "images" / name
  img = cv2.imread(str(path), cv2.IMREAD_COLOR)
  if img is None:
    raise SfMInputError(f"cannot read image {path} (missing or corrupt)")
  return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def image_size(seq_dir, names: list[str]) -> tuple[int, int]:
  """(H, W) of the first frame (all frames of a sequence share it)."""
  return load_image(seq_dir, names[0]).shape[:2]


def load_mask(seq_dir, shape: tuple[int, int], margin: int = 0) -> np.ndarray:
  """Field-of-view mask (H, W) bool from SEQ/mask.png (all True without one).

  `margin` > 0 erodes the mask by that many pixels (drops points at the FOV border).
  """
  path = Path(seq_dir) / "mask.png"
  if path.exists():
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if m is None:
      raise SfMInputError(f"cannot read mask {path}")
    if m.shape != tuple(shape):
      raise SfMInputError(f"mask {path} has shape {m.shape}, images have {tuple(shape)}")
    mask = m > 127
  else:
    mask = np.ones(shape, bool)
  if margin > 0:
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin + 1, 2 * margin + 1))
    padded = np.pad(mask.astype(np.uint8), margin, constant_values=0)
    mask = cv2.erode(padded, k)[margin:-margin, margin:-margin] > 0
  return mask


def load_ground_truth(seq_dir) -> dict | None:
  """ground_truth.npz as a dict (K (3,3), cam_from_world (N,3,4), names (N,) str) or None."""
  path = Path(seq_dir) / "ground_truth.npz"
  if not path.exists():
    return None
  try:
    with np.load(path) as z:
      gt = {k: z[k] for k in z.files}
  except Exception as exc:  # noqa: BLE001
    raise SfMInputError(f"cannot read {path}: {exc}") from exc
  for key in ("K", "cam_from_world", "names"):
    if key not in gt:
      raise SfMInputError(f"{path} has no '{key}' array")
  gt["names"] = np.array([str(n) for n in gt["names"]])
  return gt


def read_sparse_model(path):
  """pycolmap.Reconstruction from a COLMAP model folder (.bin or .txt), clear error otherwise."""
  import pycolmap

  path = Path(path)
  if not path.is_dir():
    raise SfMInputError(f"COLMAP model folder {path} does not exist")
  try:
    return pycolmap.Reconstruction(path)
  except Exception as exc:  # noqa: BLE001
    raise SfMInputError(f"cannot read COLMAP model {path}: {exc}") from exc


def known_camera(seq_dir, shape: tuple[int, int], source: str = "auto"):
  """Known intrinsics of a sequence as a pycolmap.Camera (COLMAP convention) or None.

  source: 'ground_truth' (K of ground_truth.npz, PINHOLE, principal point + 0.5),
  'sparse' (first camera of SEQ/sparse/0, as stored), 'auto' (ground truth, then sparse),
  'none'.
  """
  import pycolmap

  seq = Path(seq_dir)
  h, w = shape
  if source in ("auto", "ground_truth"):
    gt = load_ground_truth(seq)
    if gt is not None:
      K = gt["K"]
      return pycolmap.Camera(
        model="PINHOLE", width=w, height=h, params=[K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]
      )
    if source == "ground_truth":
      raise SfMInputError(f"{seq / 'ground_truth.npz'} does not exist")
  if source in ("auto", "sparse"):
    sp = seq / "sparse" / "0"
    if sp.is_dir():
      rec = read_sparse_model(sp)
      if rec.num_cameras() == 0:
        raise SfMInputError(f"COLMAP model {sp} has no camera")
      cam = rec.cameras[sorted(rec.cameras.keys())[0]]
      if (cam.width, cam.height) != (w, h):
        raise SfMInputError(f"camera of {sp} is {cam.width}x{cam.height}, images are {w}x{h}")
      return pycolmap.Camera(model=cam.model_name, width=w, height=h, params=list(cam.params))
    if source == "sparse":
      raise SfMInputError(f"{sp} does not exist")
  return None


def default_camera(shape: tuple[int, int]):
  """Unknown intrinsics: SIMPLE_RADIAL with focal 1.2 * max(H, W), centred principal point."""
  import pycolmap

  h, w = shape
  return pycolmap.Camera(
    model="SIMPLE_RADIAL", width=w, height=h, params=[1.2 * max(h, w), w / 2.0, h / 2.0, 0.0]
  )


# ----------------------------------------------------------------------------- stage stamps


def _jsonable(obj):
  if isinstance(obj, dict):
    return {str(k): _jsonable(v) for k, v in obj.items()}
  if isinstance(obj, (list, tuple)):
    return [_jsonable(v) for v in obj]
  if isinstance(obj, (np.integer,)):
    return int(obj)
  if isinstance(obj, (np.floating,)):
    return float(obj)
  if isinstance(obj, Path):
    return str(obj)
  if isinstance(obj, (str, int, float, bool)) or obj is None:
    return obj
  return repr(obj)


def params_digest(params: dict) -> str:
  """sha1 of the canonical JSON of params (stored in HDF5 attributes, which must stay small)."""
  import hashlib

  text = json.dumps(_jsonable(params), sort_keys=True)
  return hashlib.sha1(text.encode()).hexdigest()


def stamp_path(path) -> Path:
  """Sidecar JSON of an output: PATH.meta.json."""
  path = Path(path)
  return path.with_name(path.name + ".meta.json")


def is_done(path, stage: str, params: dict, overwrite: bool = False) -> bool:
  """True when `path` exists with a stamp of the same stage, format version and params.

  An existing output with different params (or none) is recomputed, with a log line.
  """
  path = Path(path)
  if overwrite or not path.exists():
    return False
  sp = stamp_path(path)
  try:
    meta = json.loads(sp.read_text())
  except (OSError, ValueError):
    logger.warning("%s exists without a readable stamp %s: recomputing", path, sp)
    return False
  if meta.get(FORMAT_KEY) != FORMAT_VERSION or meta.get("stage") != stage:
    logger.warning(
      "%s has format %s/stage %s: recomputing", path, meta.get(FORMAT_KEY), meta.get("stage")
    )
    return False
  if meta.get("params") != _jsonable(params):
    logger.warning("%s was made with other parameters: recomputing", path)
    return False
  logger.info("%s: already done, skipping (%s)", stage, path)
  return True


def write_stamp(path, stage: str, params: dict, **extra: Any) -> None:
  """Write PATH.meta.json {format version, stage, params, extra}."""
  meta = {FORMAT_KEY: FORMAT_VERSION, "stage": stage, "params": _jsonable(params)}
  meta.update(_jsonable(extra))
  tmp = stamp_path(path).with_suffix(".tmp")
  tmp.write_text(json.dumps(meta, indent=1))
  os.replace(tmp, stamp_path(path))


def remove_output(path) -> None:
  """Delete an output file/folder and its stamp (before recomputing it)."""
  import shutil

  path = Path(path)
  sp = stamp_path(path)
  if sp.exists():
    sp.unlink()
  if path.is_dir():
    shutil.rmtree(path)
  elif path.exists():
    path.unlink()


def pair_key(name0: str, name1: str) -> str:
  """hloc's pair name: '{name0}/{name1}' with '/' inside names replaced by '-'."""
  return name0.replace("/", "-") + "/" + name1.replace("/", "-")


def progress(iterable: Iterable | None = None, **kw):
  """tqdm progress bar (disabled when DDL_SFM_NO_PROGRESS=1)."""
  from tqdm.auto import tqdm

  kw.setdefault("disable", os.environ.get("DDL_SFM_NO_PROGRESS") == "1")
  kw.setdefault("leave", False)
  kw.setdefault("dynamic_ncols", True)
  return tqdm(iterable, **kw)


@contextlib.contextmanager
def colmap_log_level(verbose: bool):
  """Silence COLMAP's INFO logging (glog minloglevel=WARNING) unless verbose."""
  import pycolmap

  old = pycolmap.logging.minloglevel
  if not verbose:
    pycolmap.logging.minloglevel = max(old, 1)
  try:
    yield
  finally:
    pycolmap.logging.minloglevel = old
