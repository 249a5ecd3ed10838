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

`probe_motion` measures the same thing before any matching, on a few frame pairs spread over
the sequence (each frame against the one 2 and `window` frames later, every `window // 2`
frames, `window` being the farthest a matched pair may be apart; a grid of query points,
ddl's cycle-checked matches, OpenCV's RANSAC for the inliers): a static video then stops
within seconds instead of after its whole matching. It stops only on
evidence (pairs with enough inliers); `check_motion` after verification stays the final word.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ddl_jax.errors import SequenceError

from .common import logger
from .common import progress as progress_bar
from .database import _query_ro, check_database

PROBE_GRID = 8  # px between the probe's query points
PROBE_MIN_INLIERS = 20  # a probe pair with fewer RANSAC inliers says nothing
PROBE_STAGE = "motion_probe"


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


def _static_error(where, largest: float, pairs: int, min_motion: float, what: str) -> SequenceError:
  return SequenceError(
    f"{Path(where)}: the camera does not move: in the most moving of {pairs} {what}"
    f" the matched points move {100 * largest:.2f} % of the image diagonal (median;"
    f" at least {100 * min_motion:g} % needed), too little to triangulate (a slow camera:"
    " take frames further apart or widen the window; min_motion 0, --min-motion 0, maps anyway)"
  )


def check_motion(db_path, min_motion: float) -> dict:
  """Stop a run whose camera does not move: SequenceError unless some verified pair of
  db_path has a median match displacement of at least `min_motion` x the image diagonal.

  Returns {'motion': that largest median displacement over the pairs, as a share of the
  diagonal, 'motion_pairs': pairs measured}; `min_motion` 0 measures without checking.
  """
  motion, diagonal = pair_motion(db_path)
  largest = float(motion.max()) / diagonal if len(motion) and diagonal > 0 else 0.0
  if len(motion) and largest < min_motion:
    raise _static_error(db_path, largest, len(motion), min_motion, "verified pairs")
  return {"motion": round(largest, 5), "motion_pairs": int(len(motion))}


def probe_pairs(num_frames: int, window: int) -> list[tuple[int, int]]:
  """The probe's frame pairs: (i, i + 2) and (i, i + window), cut at the last frame, for
  i = 0, window // 2, ... (every stretch of `window` frames is spanned by one pair)."""
  if num_frames < 2 or window < 1:
    return []
  step, pairs = max(1, window // 2), set()
  for i in range(0, num_frames - 1, step):
    pairs.update((i, min(i + d, num_frames - 1)) for d in {min(2, window), window})
  return sorted(pairs)


def probe_motion(
  seq_dir, describe_fn, window: int, max_error: float, match_fn=None, progress: bool = True
) -> dict:
  """Camera motion of a sequence folder before matching (`probe_pairs`).

  describe_fn(images (B,H,W,3) uint8) -> (B,H,W,C); match_fn: the `ddl_jax.dense_match` API
  (default ddl_jax's). Per pair: query points every PROBE_GRID px inside the mask, their
  cycle-consistent matches, the inliers of a fundamental matrix (OpenCV RANSAC, `max_error`
  px), and the median inlier displacement; pairs with fewer than PROBE_MIN_INLIERS inliers
  are not measured. Returns {'motion': the largest median over the measured pairs as a share of
  the image diagonal (None when none was measured), 'pairs': measured, 'probed': pairs tried}.
  """
  import cv2

  from ddl_jax.sequences import image_size, list_images, load_image, load_mask

  from .keypoints import grid_keypoints

  if match_fn is None:
    from ddl_jax.matching import dense_match as match_fn
  seq = Path(seq_dir)
  names = list_images(seq, allow_gaps=True)
  shape = image_size(seq, names)
  points = grid_keypoints(load_mask(seq, shape), PROBE_GRID)
  diagonal = float(np.hypot(*shape))
  pairs = probe_pairs(len(names), window)
  cache: dict[int, np.ndarray] = {}

  def describe(k):
    if k not in cache:
      cache[k] = np.asarray(describe_fn(load_image(seq, names[k])[None]))[0]
    return cache[k]

  medians = []
  quiet = {} if progress else {"disable": True}
  todo = pairs if len(points) >= 8 else []
  for i, j in progress_bar(todo, desc="motion probe", unit="pair", **quiet):
    for k in [k for k in cache if k < i]:  # pairs come in source order: earlier frames are done
      del cache[k]
    res = match_fn(describe(i), describe(j), points)
    keep = np.asarray(res["valid"], bool)
    a = points[keep].astype(np.float64)
    b = np.asarray(res["points_b"], np.float64)[keep]
    if len(a) < PROBE_MIN_INLIERS:
      continue
    _, inliers = cv2.findFundamentalMat(a, b, cv2.FM_RANSAC, float(max_error), 0.999)
    inliers = np.zeros(len(a), bool) if inliers is None else inliers.ravel().astype(bool)
    if inliers.sum() >= PROBE_MIN_INLIERS:
      medians.append(float(np.median(np.hypot(*(a[inliers] - b[inliers]).T))))
  largest = max(medians) / diagonal if medians else None
  return {"motion": largest, "pairs": len(medians), "probed": len(todo)}


def check_motion_early(
  seq_dir,
  out_path,
  describe_fn,
  window: int,
  max_error: float,
  min_motion: float,
  descriptor_tag: str | None = None,
  match_fn=None,
  overwrite: bool = False,
  progress: bool = True,
) -> dict:
  """Stage 2b: `probe_motion` -> out_path (JSON, with its stamp; a rerun reads it), then
  SequenceError naming seq_dir when the measured pairs all move less than `min_motion` of the
  diagonal. `descriptor_tag` names the descriptor in the stamp (as in `match_dense`).
  Returns {'motion_probe': the probe's share, or None when no pair was measured}."""
  import json

  from ddl_jax.sequences import list_images

  from .common import is_done, write_stamp

  out_path = Path(out_path)
  params = dict(
    frames=list_images(seq_dir, allow_gaps=True),
    window=int(window),
    max_error=float(max_error),
    grid=PROBE_GRID,
    min_inliers=PROBE_MIN_INLIERS,
    descriptor=descriptor_tag or getattr(describe_fn, "__qualname__", repr(describe_fn)),
  )  # match_fn gives dense_match's answers (as in match_dense's stamp, not recorded)
  if is_done(out_path, PROBE_STAGE, params, overwrite):
    probe = json.loads(out_path.read_text())
  else:
    probe = probe_motion(seq_dir, describe_fn, window, max_error, match_fn, progress)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(out_path.name + ".tmp")
    tmp.write_text(json.dumps(probe, indent=1))
    tmp.replace(out_path)
    write_stamp(out_path, PROBE_STAGE, params)
  if probe["pairs"] and probe["motion"] < min_motion:
    raise _static_error(seq_dir, probe["motion"], probe["pairs"], min_motion, "probed frame pairs")
  if probe["probed"] and not probe["pairs"]:
    logger.warning(
      "%s: none of %d probed frame pairs has %d consistent matches: the frames may barely"
      " overlap (a fast camera: take every frame) or show too little texture",
      seq_dir,
      probe["probed"],
      PROBE_MIN_INLIERS,
    )
  return {"motion_probe": None if probe["motion"] is None else round(probe["motion"], 5)}
