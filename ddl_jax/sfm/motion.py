"""Camera motion of a verified database: do the matched points move at all?

COLMAP's mapper needs parallax. A video from a camera that does not move (a tripod, an
endoscope held still) still gives thousands of verified matches per pair, but they stay where
they are: the mapper then either finds no initial pair or, worse, builds a model from the few
points that do move, slowly and wrongly. (Large moving objects before a still camera, such as
people filling a film shot, move the matches too; this check does not catch them.)
`pair_motion` measures, per verified pair, the median displacement of its inlier matches
(px); `check_motion` stops a run whose pairs all stay below a share of the image diagonal,
with one line that says so, before any mapping.

The default floor, 0.7 % of the diagonal (`MappingConf.min_motion`), lies between a static
camera (opencv-doc's tree.avi at 128x160: 0.49 % in its most moving pair) and the slowest
sequence of the geometry test bed (`planes` preset "slow", seed 1, 120x160: 1.12 %).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ddl_jax.errors import SequenceError

from .database import _query_ro, check_database


def pair_motion(db_path) -> tuple[np.ndarray, float]:
  """Median displacement (px) of the inlier matches of every verified pair of db_path.

  Returns ((P,) float64, one value per pair with inlier matches (empty when there is none),
  the largest image diagonal of its cameras in px). Read-only; SequenceError naming the file
  if it is missing or corrupt.
  """
  import sqlite3

  import pycolmap

  db_path = check_database(db_path)
  try:
    sizes, keypoints, geometries = _query_ro(
      db_path,
      [
        "SELECT width, height FROM cameras",
        "SELECT image_id, rows, cols, data FROM keypoints WHERE rows > 0",
        "SELECT pair_id, rows, cols, data FROM two_view_geometries WHERE rows > 0",
      ],
      all_rows=True,
    )
  except sqlite3.Error as exc:
    raise SequenceError(f"COLMAP database {db_path} is corrupt or unreadable: {exc}") from exc
  diagonal = max((float(np.hypot(w, h)) for w, h in sizes), default=0.0)
  points = {
    i: np.frombuffer(data, np.float32).reshape(rows, cols)[:, :2]
    for i, rows, cols, data in keypoints
    if data is not None
  }
  motion = []
  for pair_id, rows, cols, data in geometries:
    id0, id1 = pycolmap.pair_id_to_image_pair(pair_id)
    if id0 not in points or id1 not in points or data is None:
      continue
    idx = np.frombuffer(data, np.uint32).reshape(rows, cols).astype(np.int64)
    idx = idx[(idx[:, 0] < len(points[id0])) & (idx[:, 1] < len(points[id1]))]
    if len(idx):
      d = points[id0][idx[:, 0]] - points[id1][idx[:, 1]]
      motion.append(float(np.median(np.hypot(d[:, 0], d[:, 1]))))
  return np.asarray(motion, np.float64), diagonal


def check_motion(db_path, min_motion: float) -> dict:
  """Stop a run whose camera does not move: SequenceError unless some verified pair of
  db_path has a median match displacement of at least `min_motion` x the image diagonal.

  Returns {'motion': that largest median displacement over the pairs, as a share of the
  diagonal, 'motion_pairs': pairs measured}; `min_motion` 0 measures without checking.
  """
  motion, diagonal = pair_motion(db_path)
  largest = float(motion.max()) / diagonal if len(motion) and diagonal > 0 else 0.0
  if len(motion) and largest < min_motion:
    raise SequenceError(
      f"{Path(db_path)}: the camera does not move: in the most moving of {len(motion)} verified"
      f" pairs the matched points move {100 * largest:.2f} % of the image diagonal (median;"
      f" at least {100 * min_motion:g} % needed), too little to triangulate (a slow camera:"
      " take frames further apart or widen the window; min_motion 0, --min-motion 0, maps anyway)"
    )
  return {"motion": round(largest, 5), "motion_pairs": int(len(motion))}
