"""Shared helpers of the SfM pipeline: known intrinsics, stage stamps, progress, logging.

Sequence folders are read by :mod:`ddl_jax.sequences` (frames, mask, ground truth, COLMAP
models; errors are :class:`~ddl_jax.errors.SequenceError`), cameras converted by
:mod:`ddl_jax.geometry`. Coordinates follow docs/CONVENTIONS.md: points are (x, y) with
integer = pixel centre; COLMAP coordinates are ours + 0.5. pycolmap is imported inside
functions, after zlib (see :mod:`ddl_jax.sequences` for why the order matters).
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from ddl_jax.errors import SequenceError
from ddl_jax.geometry import CameraSpec
from ddl_jax.sequences import SPARSE_DIR, load_ground_truth, read_sparse_model

logger = logging.getLogger("ddl_jax.sfm")

#: Version of every file this package writes (HDF5 attribute / sidecar JSON field).
FORMAT_VERSION = 1
FORMAT_KEY = "ddl_sfm_format_version"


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
    gt = load_ground_truth(seq, required=source == "ground_truth")
    if gt is not None:
      return CameraSpec.from_k(gt["K"], h, w).to_pycolmap()
  if source in ("auto", "sparse"):
    sp = seq / SPARSE_DIR
    if sp.is_dir() or source == "sparse":
      rec = read_sparse_model(sp)
      cam = rec.cameras[sorted(rec.cameras.keys())[0]]
      if (cam.width, cam.height) != (w, h):
        raise SequenceError(f"camera of {sp} is {cam.width}x{cam.height}, images are {w}x{h}")
      return pycolmap.Camera(model=cam.model_name, width=w, height=h, params=list(cam.params))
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
