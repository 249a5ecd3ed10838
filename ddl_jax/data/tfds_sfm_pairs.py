"""TFDS dataset ``sfm_pairs``: processed SfM sequences in ArrayRecord files (no TensorFlow).

Build from a *manual* folder whose sub-folders are sequence folders (CONVENTIONS.md)::

    builder = SfmPairs(config=SfmPairsConfig(name="default"), data_dir=OUT, file_format="array_record")
    builder.download_and_prepare(download_config=tfds.download.DownloadConfig(manual_dir=SEQS))

or ``python -m ddl_jax.data.build --manual_dir SEQS --data_dir OUT``; read back with
:func:`load_tfds_sequences` (``tfds`` ``as_data_source``, random access, picklable).

Record layout (``disable_shuffling=True``, integer keys, so record order = generation order):
each sequence is ``1 + N`` consecutive records of one split: first a *sequence record*
(``frame == -1``) holding everything needed to produce pairs (names, frame numbers, poses,
intrinsics, cameras, the mask as PNG, 3D points and the CSR list of valid 2D projections),
then one *frame record* per frame (``frame == k``) with the processed image as PNG bytes
(encoded with OpenCV) and that frame's pose and intrinsics. Fields a record kind does not
use are empty. Splits are by sequence: ``train`` and, when configured, ``validation``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Iterator, Sequence

import cv2
import numpy as np
import tensorflow_datasets as tfds

from ddl_jax.data.colmap import ProcessingConfig, SfmSequence, load_sequence
from ddl_jax.errors import SequenceError
from ddl_jax.sequences import find_sequence_dirs, natural_sort_key

VERSION = "1.0.0"
_EMPTY_IMAGE = b""


@dataclasses.dataclass(eq=False)
class SfmPairsConfig(tfds.core.BuilderConfig):
  """Builder config of ``sfm_pairs``.

  Attributes:
    processing: how sequence folders are processed (downsampling, crop, pruning...).
    validation_sequences: names of the sequence folders that form the ``validation`` split.
    validation_fraction: if no names are given, the last ``ceil(fraction * n)`` sequences
      (natural name order) form the ``validation`` split (0 = no validation split).
  """

  processing: ProcessingConfig = ProcessingConfig()
  validation_sequences: tuple[str, ...] = ()
  validation_fraction: float = 0.0


def config_description(config: SfmPairsConfig) -> str:
  """Description stored with a build: the processing and split options as JSON."""
  return "Processed SfM sequences; options: " + json.dumps(
    {
      "processing": dataclasses.asdict(config.processing),
      "validation_sequences": list(config.validation_sequences),
      "validation_fraction": config.validation_fraction,
    },
    sort_keys=True,
  )


def _features() -> tfds.features.FeaturesDict:
  def t(shape, dtype):
    # float64 must be stored as raw bytes: TFDS' default encoding goes through float32.
    enc = "none" if dtype is np.object_ else "bytes"
    return tfds.features.Tensor(shape=shape, dtype=dtype, encoding=enc)

  string = np.object_
  return tfds.features.FeaturesDict(
    {
      # both record kinds
      "sequence": tfds.features.Text(),
      "frame": tfds.features.Scalar(np.int32),  # -1 = sequence record
      "num_frames": tfds.features.Scalar(np.int32),
      "height": tfds.features.Scalar(np.int32),
      "width": tfds.features.Scalar(np.int32),
      # frame records
      "name": tfds.features.Text(),
      "image": t(shape=(), dtype=string),  # PNG bytes (RGB frame), b"" otherwise
      "cam_from_world": t(shape=(3, 4), dtype=np.float64),
      "K": t(shape=(3, 3), dtype=np.float64),
      # sequence records
      "seq_mask_png": t(shape=(), dtype=string),
      "seq_names": t(shape=(None,), dtype=string),
      "seq_frame_numbers": t(shape=(None,), dtype=np.int64),
      "seq_cam_from_world": t(shape=(None, 3, 4), dtype=np.float64),
      "seq_K": t(shape=(None, 3, 3), dtype=np.float64),
      "seq_camera_models": t(shape=(None,), dtype=string),
      "seq_camera_params": t(shape=(None,), dtype=np.float64),  # (N * Pmax,) NaN-padded
      "seq_points3d": t(shape=(None, 3), dtype=np.float64),
      "seq_point_ids": t(shape=(None,), dtype=np.int64),
      "seq_obs_offsets": t(shape=(None,), dtype=np.int64),
      "seq_obs_point": t(shape=(None,), dtype=np.int32),
      "seq_obs_xy": t(shape=(None, 2), dtype=np.float64),
      "seq_obs_depth": t(shape=(None,), dtype=np.float64),
      "seq_meta_json": tfds.features.Text(),
    }
  )


def encode_png(image: np.ndarray) -> bytes:
  """PNG bytes of an ``(H, W, 3)`` RGB or ``(H, W)`` gray uint8 image (OpenCV)."""
  if image.ndim == 3:
    image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
  ok, buf = cv2.imencode(".png", image)
  if not ok:
    raise SequenceError("PNG encoding failed")
  return buf.tobytes()


def decode_png(data: bytes, color: bool = True) -> np.ndarray:
  """Inverse of :func:`encode_png`: ``(H, W, 3)`` RGB (``color``) or ``(H, W)`` uint8."""
  arr = cv2.imdecode(
    np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR if color else cv2.IMREAD_GRAYSCALE
  )
  if arr is None:
    raise SequenceError("cannot decode PNG bytes")
  return cv2.cvtColor(arr, cv2.COLOR_BGR2RGB) if color else arr


def _blank(seq: SfmSequence, frame: int) -> dict:
  return {
    "sequence": seq.name,
    "frame": frame,
    "num_frames": seq.num_frames,
    "height": seq.height,
    "width": seq.width,
    "name": "",
    "image": _EMPTY_IMAGE,
    "cam_from_world": np.zeros((3, 4)),
    "K": np.zeros((3, 3)),
    "seq_mask_png": _EMPTY_IMAGE,
    "seq_names": np.zeros((0,), object),
    "seq_frame_numbers": np.zeros((0,), np.int64),
    "seq_cam_from_world": np.zeros((0, 3, 4)),
    "seq_K": np.zeros((0, 3, 3)),
    "seq_camera_models": np.zeros((0,), object),
    "seq_camera_params": np.zeros((0,)),
    "seq_points3d": np.zeros((0, 3)),
    "seq_point_ids": np.zeros((0,), np.int64),
    "seq_obs_offsets": np.zeros((0,), np.int64),
    "seq_obs_point": np.zeros((0,), np.int32),
    "seq_obs_xy": np.zeros((0, 2)),
    "seq_obs_depth": np.zeros((0,)),
    "seq_meta_json": "",
  }


def sequence_records(seq: SfmSequence) -> Iterator[dict]:
  """The ``1 + N`` records of a sequence (sequence record first, then frames in order)."""
  rec = _blank(seq, -1)
  rec.update(
    {
      "seq_mask_png": encode_png(seq.mask * 255),
      "seq_names": np.array(seq.names, object),
      "seq_frame_numbers": np.asarray(seq.frame_numbers, np.int64),
      "seq_cam_from_world": np.asarray(seq.cam_from_world, np.float64),
      "seq_K": np.asarray(seq.K, np.float64),
      "seq_camera_models": np.array(seq.camera_models, object),
      "seq_camera_params": np.asarray(seq.camera_params, np.float64).reshape(-1),
      "seq_points3d": np.asarray(seq.points3d, np.float64),
      "seq_point_ids": np.asarray(seq.point_ids, np.int64),
      "seq_obs_offsets": np.asarray(seq.obs_offsets, np.int64),
      "seq_obs_point": np.asarray(seq.obs_point, np.int32),
      "seq_obs_xy": np.asarray(seq.obs_xy, np.float64),
      "seq_obs_depth": np.asarray(seq.obs_depth, np.float64),
      "seq_meta_json": json.dumps(seq.meta),
    }
  )
  yield rec
  for k in range(seq.num_frames):
    rec = _blank(seq, k)
    rec.update(
      {
        "name": seq.names[k],
        "image": encode_png(seq.image(k)),
        "cam_from_world": seq.cam_from_world[k],
        "K": seq.K[k],
      }
    )
    yield rec


def split_sequences(dirs: Sequence[Path], config: SfmPairsConfig) -> dict[str, list[Path]]:
  """Assign sequence folders to ``train`` / ``validation`` (empty splits are omitted)."""
  dirs = sorted(dirs, key=lambda p: natural_sort_key(p.name))
  names = [p.name for p in dirs]
  if config.validation_sequences:
    unknown = sorted(set(config.validation_sequences) - set(names))
    if unknown:
      raise SequenceError(f"validation sequences {unknown} not found among {names}")
    val = [p for p in dirs if p.name in set(config.validation_sequences)]
  elif config.validation_fraction > 0:
    n_val = min(len(dirs), int(math.ceil(config.validation_fraction * len(dirs))))
    val = dirs[len(dirs) - n_val :]
  else:
    val = []
  train = [p for p in dirs if p not in val]
  return {k: v for k, v in (("train", train), ("validation", val)) if v}


class _LocalDatasetInfo(tfds.core.DatasetInfo):
  """DatasetInfo of a dataset that exists only where it is built.

  A builder without a finished build asks its info to load TFDS's published metadata
  from GCS, which makes an empty temporary folder before finding that GCS is off, and
  leaves it: one per build. This dataset is never published, so there is nothing to load.
  """

  def initialize_from_bucket(self) -> None:
    return None


class SfmPairs(tfds.core.GeneratorBasedBuilder):
  """Self-supervised dense-descriptor training data from COLMAP sequence folders."""

  VERSION = tfds.core.Version(VERSION)
  RELEASE_NOTES = {"1.0.0": "Sequence records + PNG frame records."}
  # No predefined configs: every build passes its own SfmPairsConfig (its name is the
  # sub-folder of the data dir), since TFDS refuses custom configs named like predefined ones.
  MANUAL_DOWNLOAD_INSTRUCTIONS = (
    "Put one sequence folder per sub-folder of the manual dir: images/, sparse/0 (COLMAP "
    "binary or text model) and an optional mask.png (see docs/CONVENTIONS.md)."
  )

  def _info(self) -> tfds.core.DatasetInfo:
    cfg = self.builder_config
    return _LocalDatasetInfo(
      builder=self,
      description=config_description(cfg),
      features=_features(),
      disable_shuffling=True,
    )

  def _split_generators(self, dl_manager):
    manual = dl_manager.manual_dir
    if manual is None or not Path(manual).is_dir():
      raise SequenceError(f"sfm_pairs needs a manual dir of sequence folders (got {manual})")
    dirs = find_sequence_dirs(Path(manual), self.builder_config.processing.images_subdir)
    splits = split_sequences(dirs, self.builder_config)
    return {name: self._generate_examples(ds) for name, ds in splits.items()}

  def _generate_examples(self, dirs):
    key = 0
    for d in dirs:
      seq = load_sequence(d, self.builder_config.processing, cache_images=False)
      for rec in sequence_records(seq):
        yield key, rec
        key += 1


def build_tfds(
  manual_dir: str | os.PathLike, data_dir: str | os.PathLike, config: SfmPairsConfig | None = None
) -> SfmPairs:
  """Build (``download_and_prepare``) ``sfm_pairs`` from ``manual_dir`` into ``data_dir``.

  An existing build of the same config name is reused by TFDS; it must have been built
  with the same options, else :class:`SequenceError` (use another config name or delete it).
  """
  config = config or SfmPairsConfig(name="default")
  existing = Path(data_dir) / "sfm_pairs" / config.name / VERSION / "dataset_info.json"
  if existing.is_file():
    old = json.loads(existing.read_text()).get("description", "")
    if old.strip() != config_description(config).strip():
      raise SequenceError(
        f"{existing.parent} was built with other options ({old}); choose another "
        "config name (--config_name) or delete that folder"
      )
  builder = SfmPairs(config=config, data_dir=str(data_dir), file_format="array_record")
  builder.download_and_prepare(
    download_config=tfds.download.DownloadConfig(manual_dir=str(manual_dir))
  )
  return builder


def _dataset_dir(data_dir, config_name: str, version: str | None) -> Path:
  base = Path(data_dir) / "sfm_pairs" / config_name
  if version is None:
    versions = sorted(
      (p for p in base.glob("*.*.*") if (p / "dataset_info.json").is_file()),
      key=lambda p: tuple(int(x) for x in p.name.split(".")),
    )
    if not versions:
      raise SequenceError(f"no built sfm_pairs dataset under {base}")
    return versions[-1]
  path = base / version
  if not (path / "dataset_info.json").is_file():
    raise SequenceError(f"no built sfm_pairs dataset at {path}")
  return path


def _text(v) -> str:
  return v.decode("utf-8") if isinstance(v, bytes) else str(v)


class TfdsFrameLoader:
  """Picklable loader: frame index -> ``(H, W, 3)`` uint8 RGB decoded from a frame record."""

  def __init__(self, source, offset: int, name: str):
    self.source, self.offset, self.name = source, int(offset), name

  def __call__(self, index: int) -> np.ndarray:
    rec = self.source[self.offset + 1 + int(index)]
    if _text(rec["sequence"]) != self.name or int(rec["frame"]) != int(index):
      raise SequenceError(
        f"sfm_pairs record order broken: expected {self.name} frame {index}, found "
        f"{_text(rec['sequence'])} frame {int(rec['frame'])}"
      )
    return decode_png(rec["image"])


def sequence_from_record(rec: dict, loader=None) -> SfmSequence:
  """Rebuild an :class:`SfmSequence` (without images) from a sequence record."""
  n = int(rec["num_frames"])
  params = np.asarray(rec["seq_camera_params"], np.float64)
  return SfmSequence(
    name=_text(rec["sequence"]),
    names=tuple(_text(v) for v in rec["seq_names"]),
    frame_numbers=np.asarray(rec["seq_frame_numbers"], np.int64),
    cam_from_world=np.asarray(rec["seq_cam_from_world"], np.float64),
    K=np.asarray(rec["seq_K"], np.float64),
    camera_models=tuple(_text(v) for v in rec["seq_camera_models"]),
    camera_params=params.reshape(n, -1) if n else params.reshape(0, 0),
    mask=(decode_png(rec["seq_mask_png"], color=False) > 127).astype(np.uint8),
    points3d=np.asarray(rec["seq_points3d"], np.float64),
    point_ids=np.asarray(rec["seq_point_ids"], np.int64),
    obs_offsets=np.asarray(rec["seq_obs_offsets"], np.int64),
    obs_point=np.asarray(rec["seq_obs_point"], np.int32),
    obs_xy=np.asarray(rec["seq_obs_xy"], np.float64),
    obs_depth=np.asarray(rec["seq_obs_depth"], np.float64),
    loader=loader,
    images=None,
    meta=json.loads(_text(rec["seq_meta_json"]) or "{}"),
  )


def load_tfds_sequences(
  data_dir: str | os.PathLike,
  split: str = "train",
  config_name: str = "default",
  version: str | None = None,
  cache_images: bool = False,
) -> list[SfmSequence]:
  """Sequences of a built ``sfm_pairs`` split, with frames read lazily from ArrayRecord.

  Reads only the ``num_sequences`` sequence records (one per sequence) at start.

  Args:
    data_dir: the TFDS data dir used at build time.
    split: ``"train"`` or ``"validation"``.
    config_name, version: which build (default: config ``default``, newest version).
    cache_images: decode every frame into memory now.
  """
  builder = tfds.builder_from_directory(str(_dataset_dir(data_dir, config_name, version)))
  if split not in builder.info.splits:
    raise SequenceError(
      f"split {split!r} not in sfm_pairs at {data_dir} (available: {sorted(builder.info.splits)})"
    )
  source = builder.as_data_source(split=split)
  seqs, offset, total = [], 0, len(source)
  while offset < total:
    rec = source[offset]
    if int(rec["frame"]) != -1:
      raise SequenceError(f"sfm_pairs {split}: record {offset} is not a sequence record")
    seq = sequence_from_record(rec, TfdsFrameLoader(source, offset, _text(rec["sequence"])))
    if cache_images:
      seq.cache_images()
    seqs.append(seq)
    offset += 1 + seq.num_frames
  return seqs
