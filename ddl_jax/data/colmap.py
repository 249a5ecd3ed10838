"""Turn a sequence folder into an :class:`SfmSequence` of processed training frames.

The folder is read by :mod:`ddl_jax.sequences` (frames, mask, COLMAP model ``sparse/0``);
cameras, projection and the downsample/crop :class:`~ddl_jax.geometry.FrameTransform` are in
:mod:`ddl_jax.geometry`. This module does the training-specific processing, in this order:

1. **Downsampling** by an integer factor (``ProcessingConfig.downsample``) and **cropping**
   to a window whose sides are multiples of the network ``stride`` (default 32), centred on
   the bounding box of the (downsampled) mask (or to an explicit ``target_size``); cameras
   are transformed consistently (formulas in :mod:`ddl_jax.geometry`). ``K`` on the sequence
   is in our pixel-centre convention, so for pinhole cameras ``x = K[0,0] X / Z + K[0,2]``.
2. **Observations** of the COLMAP tracks in the processed frames and optional **outlier
   pruning** (``inlier_percentage``): :mod:`ddl_jax.data.observations`.

Bad input raises :class:`~ddl_jax.errors.SequenceError` naming the path or image; bad
options raise :class:`~ddl_jax.errors.ConfigError`.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ddl_jax.data.observations import prune_outliers, track_observations
from ddl_jax.errors import ConfigError, SequenceError
from ddl_jax.geometry import CameraSpec, FrameTransform, compute_frame_transform
from ddl_jax.sequences import (
  find_sequence_dirs,
  list_frames,
  natural_sort_key,
  read_image,
  read_mask,
  read_sparse_model,
)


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
      raise ConfigError(f"downsample must be a positive integer, got {self.downsample!r}")
    if self.stride is not None and (int(self.stride) != self.stride or self.stride < 1):
      raise ConfigError(f"stride must be a positive integer or None, got {self.stride!r}")
    if self.target_size is not None:
      if len(self.target_size) != 2 or min(self.target_size) < 1:
        raise ConfigError(f"target_size must be (height, width), got {self.target_size!r}")
      object.__setattr__(self, "target_size", (int(self.target_size[0]), int(self.target_size[1])))
    if self.inlier_percentage is not None and not 0.0 < self.inlier_percentage <= 1.0:
      raise ConfigError(f"inlier_percentage must be in (0, 1], got {self.inlier_percentage!r}")
    if not 0.0 <= self.outlier_frame_fraction <= 1.0:
      raise ConfigError(
        f"outlier_frame_fraction must be in [0, 1], got {self.outlier_frame_fraction!r}"
      )


class DiskFrameLoader:
  """Picklable loader: frame index -> processed ``(H, W, 3)`` uint8 RGB frame from disk."""

  def __init__(self, paths: Sequence[str], transform: FrameTransform):
    self.paths = [str(p) for p in paths]
    self.transform = transform

  def __call__(self, index: int) -> np.ndarray:
    return self.transform.apply_image(read_image(self.paths[index], self.transform.original_size))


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
      raise SequenceError(f"sequence {self.name}: no image source for frame {index}")
    img = self.loader(index)
    if img.shape != (self.height, self.width, 3) or img.dtype != np.uint8:
      raise SequenceError(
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


def _registered_images(rec, files: list[str], seq_dir: Path, images_dir: Path) -> list:
  """The model's registered images in natural name order; SequenceError if any is not on disk."""
  on_disk = set(files)
  reg = sorted(
    (im for im in rec.images.values() if im.has_pose), key=lambda im: natural_sort_key(im.name)
  )
  missing = [im.name for im in reg if im.name not in on_disk]
  if missing:
    more = f" (and {len(missing) - 5} more)" if len(missing) > 5 else ""
    raise SequenceError(
      f"sequence {seq_dir}: {len(missing)} image(s) of the model are missing from "
      f"{images_dir}: {', '.join(missing[:5])}{more}"
    )
  return reg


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
    SequenceError: missing folder/images, bad model, mask of the wrong size, cameras of
      different sizes, no valid observation.
  """
  config = config or ProcessingConfig()
  seq_dir = Path(seq_dir)
  name = name or seq_dir.name
  images_dir = seq_dir / config.images_subdir
  files = list_frames(seq_dir, config.images_subdir)
  rec = read_sparse_model(seq_dir / config.sparse_subdir)
  if rec.num_points3D() == 0:
    raise SequenceError(f"{seq_dir / config.sparse_subdir}: the reconstruction has no 3D point")
  reg = _registered_images(rec, files, seq_dir, images_dir)

  cams = {im.image_id: rec.cameras[im.camera_id] for im in reg}
  sizes = {(int(c.height), int(c.width)) for c in cams.values()}
  if len(sizes) != 1:
    raise SequenceError(f"sequence {seq_dir}: cameras have different image sizes {sorted(sizes)}")
  original_size = sizes.pop()
  mask0 = read_mask(seq_dir, original_size, config.mask_name)
  transform = compute_frame_transform(
    original_size,
    mask0,
    downsample=config.downsample,
    stride=config.stride,
    target_size=config.target_size,
  )
  h, w = transform.size
  mask = transform.apply_mask(mask0) if mask0 is not None else np.ones((h, w), np.uint8)
  read_image(images_dir / reg[0].name, original_size)  # a clear error now if sizes differ

  n = len(reg)
  poses = np.stack([np.asarray(im.cam_from_world().matrix(), np.float64) for im in reg])
  cam_specs = [CameraSpec.from_pycolmap(cams[im.image_id]).transformed(transform) for im in reg]
  pmax = max(len(c.params) for c in cam_specs)
  cam_params = np.full((n, pmax), np.nan)
  for k, c in enumerate(cam_specs):
    cam_params[k, : len(c.params)] = c.params
  kmats = np.stack([c.k_matrix() for c in cam_specs])
  pids, xyz, obs_frame, obs_point, obs_xy, obs_depth = track_observations(
    rec, reg, cam_specs, poses, mask, config.min_depth
  )

  loader = DiskFrameLoader([images_dir / im.name for im in reg], transform)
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
      a[ok] for a in (obs_frame, obs_point, obs_xy, obs_depth)
    )

  if obs_point.size == 0:
    raise SequenceError(
      f"sequence {seq_dir}: no 3D point projects inside the (masked) processed frames"
    )
  # Compact the point arrays to the observed points.
  used = np.unique(obs_point)
  remap = np.full(len(pids), -1, np.int64)
  remap[used] = np.arange(used.size)
  obs_point = remap[obs_point].astype(np.int32)
  order = np.lexsort((obs_point, obs_frame))
  obs_frame, obs_point, obs_xy, obs_depth = (
    a[order] for a in (obs_frame, obs_point, obs_xy, obs_depth)
  )
  rank = {f: k for k, f in enumerate(files)}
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
    obs_offsets=np.searchsorted(obs_frame, np.arange(n + 1)).astype(np.int64),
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
