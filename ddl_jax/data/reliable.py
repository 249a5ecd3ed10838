"""Training ground truth from a reconstruction: its reliable points, as COLMAP sequences.

`write_reliable_split(sfm_dir, frames_dir, train_dir, val_dir, conf)` reads the model an SfM
run wrote (`SFM/sparse`), keeps the points that are reliable enough to train on
(`ReliableConf`: tracks of at least `min_track_length` images, mean reprojection error at most
`max_reprojection_error` px, triangulation angle at least `min_triangulation_angle` degrees)
and writes two sequence folders that `ddl_jax.data.colmap.load_sequence` reads:

    TRAIN/images -> FRAMES/images (a link), TRAIN/mask.png, TRAIN/sparse/0   (frames before the split)
    VAL/images   -> FRAMES/images,          VAL/mask.png,   VAL/sparse/0     (the last frames)

The validation frames are the last `val_fraction` of the registered frames (at least
`min_val_frames`; none when fewer than `min_val_frames + min_train_frames` are registered),
so no training pair shares a frame with a validation pair. Each split keeps the reliable
points observed at least twice in it. The summary dict records the counts and
`format_version`.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
from pathlib import Path

import numpy as np

from ddl_jax.errors import ConfigError
from ddl_jax.sequences import natural_sort_key

FORMAT_VERSION = 1


@dataclasses.dataclass(frozen=True)
class ReliableConf:
  """Which reconstructed points are training ground truth, and the validation split."""

  min_track_length: int = 3  # distinct images observing the point
  max_reprojection_error: float = 1.0  # px, the point's mean error
  min_triangulation_angle: float = 2.0  # degrees, the widest pair of viewing rays
  val_fraction: float = 0.2  # the last frames of each sequence
  min_val_frames: int = 2
  min_train_frames: int = 2

  def __post_init__(self):
    checks = (
      (self.min_track_length >= 2, "min_track_length", ">= 2"),
      (self.max_reprojection_error > 0, "max_reprojection_error", "> 0"),
      (0 <= self.min_triangulation_angle < 90, "min_triangulation_angle", "in [0, 90)"),
      (0 <= self.val_fraction < 1, "val_fraction", "in [0, 1)"),
      (self.min_val_frames >= 2, "min_val_frames", ">= 2"),
      (self.min_train_frames >= 2, "min_train_frames", ">= 2"),
    )
    for ok, name, what in checks:
      if not ok:
        raise ConfigError(f"config.adapt.{name} must be {what}, got {getattr(self, name)!r}")

  @classmethod
  def from_config(cls, adapt) -> ReliableConf:
    """The conf of a config's `adapt` section (its fields by name)."""
    names = [f.name for f in dataclasses.fields(cls)]
    return cls(**{k: type(getattr(cls, k))(adapt[k]) for k in names if k in adapt})


def triangulation_angles(centres: np.ndarray, xyz: np.ndarray, track_frames: list) -> np.ndarray:
  """Widest angle (degrees) between the viewing rays of each point.

  centres: (N, 3) camera centres; xyz: (P, 3) points; track_frames: P index arrays into
  centres. Returns (P,) float64.
  """
  out = np.zeros(len(xyz))
  for p, frames in enumerate(track_frames):
    rays = xyz[p] - centres[np.asarray(frames)]
    rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-12)
    cos = np.clip(rays @ rays.T, -1.0, 1.0)
    out[p] = np.degrees(np.arccos(cos.min()))
  return out


def reliable_points(rec, conf: ReliableConf) -> tuple[list[int], dict]:
  """Ids of the reliable points of a `pycolmap.Reconstruction`, and the counts per test."""
  image_ids = sorted(rec.reg_image_ids())
  index = {i: k for k, i in enumerate(image_ids)}
  centres = np.stack([np.asarray(rec.image(i).projection_center()) for i in image_ids])
  pids = sorted(rec.points3D.keys())
  tracks, errors, xyz = [], np.zeros(len(pids)), np.zeros((len(pids), 3))
  for k, pid in enumerate(pids):
    pt = rec.points3D[pid]
    tracks.append(sorted({index[e.image_id] for e in pt.track.elements if e.image_id in index}))
    errors[k], xyz[k] = float(pt.error), np.asarray(pt.xyz)
  lengths = np.array([len(t) for t in tracks], np.int64)
  long_enough = lengths >= conf.min_track_length
  accurate = errors <= conf.max_reprojection_error
  angles = np.zeros(len(pids))
  keep = long_enough & accurate
  sel = np.flatnonzero(keep)
  angles[sel] = triangulation_angles(centres, xyz[sel], [tracks[k] for k in sel])
  keep &= angles >= conf.min_triangulation_angle
  counts = dict(
    points=len(pids),
    long_tracks=int(long_enough.sum()),
    accurate=int((long_enough & accurate).sum()),
    kept=int(keep.sum()),
  )
  return [pids[k] for k in np.flatnonzero(keep)], counts


def write_subset(rec, image_ids: list[int], point_ids: list[int], out_dir: Path) -> int:
  """Write the images `image_ids` with the points `point_ids` observed twice among them.

  A binary COLMAP model in `out_dir` (the cameras and poses as in `rec`); returns the number
  of points written.
  """
  import pycolmap

  keep_images = set(image_ids)
  obs: dict[int, list] = {i: [] for i in image_ids}  # image -> [(point id, xy)]
  points = []
  for pid in point_ids:
    pt = rec.points3D[pid]
    els = [e for e in pt.track.elements if e.image_id in keep_images]
    if len({e.image_id for e in els}) < 2:
      continue
    points.append(pid)
    for e in els:
      obs[e.image_id].append((pid, np.asarray(rec.image(e.image_id).points2D[e.point2D_idx].xy)))
  new = pycolmap.Reconstruction()
  for cid in sorted({rec.image(i).camera_id for i in image_ids}):
    new.add_camera_with_trivial_rig(rec.cameras[cid])
  where = {}
  for i in image_ids:
    im = rec.image(i)
    pts = pycolmap.Point2DList([pycolmap.Point2D(xy) for _, xy in obs[i]])
    new.add_image_with_trivial_frame(
      pycolmap.Image(name=im.name, points2D=pts, camera_id=im.camera_id, image_id=i),
      im.cam_from_world(),
    )
    for k, (pid, _) in enumerate(obs[i]):
      where.setdefault(pid, []).append(pycolmap.TrackElement(i, k))
  for pid in points:
    pt = rec.points3D[pid]
    new.add_point3D(np.asarray(pt.xyz, np.float64), pycolmap.Track(where[pid]), pt.color)
  out_dir.mkdir(parents=True, exist_ok=True)
  new.write_binary(str(out_dir))
  return len(points)


def split_frames(names: list[str], conf: ReliableConf) -> tuple[list[str], list[str]]:
  """(training, validation) frames: the validation ones are the last `val_fraction`."""
  names = sorted(names, key=natural_sort_key)
  n_val = max(conf.min_val_frames, int(round(conf.val_fraction * len(names))))
  if conf.val_fraction == 0 or len(names) - n_val < conf.min_train_frames:
    return names, []
  return names[:-n_val], names[-n_val:]


def _sequence_folder(frames_dir: Path, out: Path) -> Path:
  """OUT with images/ linked to FRAMES/images and FRAMES/mask.png copied (when present)."""
  if out.exists():
    shutil.rmtree(out)
  out.mkdir(parents=True)
  os.symlink(Path(frames_dir, "images").absolute(), out / "images", target_is_directory=True)
  if (frames_dir / "mask.png").is_file():
    shutil.copy2(frames_dir / "mask.png", out / "mask.png")
  return out


def write_reliable_split(
  sfm_dir, frames_dir, train_dir, val_dir, conf: ReliableConf | None = None
) -> dict:
  """Training (and validation) sequence folders of the reliable part of SFM/sparse.

  Returns the summary: registered, points (of the reconstruction), long_tracks, accurate,
  kept (reliable points), train_frames, val_frames, train_points, val_points, train_dir and
  val_dir (None when that split is empty), format_version. No folder is written for a split
  without frames or points.
  """
  from ddl_jax.sfm.mapping import load_model

  conf = conf or ReliableConf()
  frames_dir, train_dir, val_dir = Path(frames_dir), Path(train_dir), Path(val_dir)
  rec = load_model(Path(sfm_dir) / "sparse")
  summary = dict(format_version=FORMAT_VERSION, registered=0, points=0, kept=0)
  summary.update(train_frames=0, val_frames=0, train_points=0, val_points=0)
  summary.update(train_dir=None, val_dir=None)
  if rec is None or rec.num_reg_images() == 0:
    return summary
  ids, counts = reliable_points(rec, conf)
  summary.update(registered=rec.num_reg_images(), **counts)
  by_name = {rec.image(i).name: i for i in rec.reg_image_ids()}
  splits = zip(("train", "val"), split_frames(list(by_name), conf), (train_dir, val_dir))
  for split, names, out in splits:
    if len(names) < 2 or not ids:
      continue
    _sequence_folder(frames_dir, out)
    n = write_subset(rec, [by_name[n] for n in names], ids, out / "sparse" / "0")
    if n == 0:
      shutil.rmtree(out)
      continue
    summary.update({f"{split}_frames": len(names), f"{split}_points": n, f"{split}_dir": str(out)})
  return summary
