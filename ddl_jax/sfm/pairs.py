"""Stage 2: image pairs within a temporal window (paper: every pair at most 30 frames apart).

The adaptive search beyond the window (continue to further frames while the pair's inlier
ratio stays above the running mean) needs match results, so it runs inside the matching
stage (`match_dense(..., adaptive=True)`, see `AdaptiveSearch`); this stage writes the
in-window pairs only. Pairs file: one 'name0 name1' per line (hloc / COLMAP format).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np

from ddl_jax.errors import SequenceError

from .common import is_done, write_stamp
from .conf import PairConf

STAGE = "pairs"


def temporal_pairs(num_frames: int, window: int = 30) -> list[tuple[int, int]]:
  """All (i, j) with 0 < j - i <= window, sorted by i then j."""
  if window < 1:
    raise ValueError(f"window must be >= 1, got {window}")
  return [(i, j) for i in range(num_frames) for j in range(i + 1, min(num_frames, i + window + 1))]


def write_pairs(path, names: list[str], pairs: list[tuple[int, int]]) -> Path:
  """Write 'name_i name_j' lines; returns the path."""
  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_name(path.name + ".tmp")
  tmp.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in pairs))
  tmp.replace(path)
  return path


def read_pairs(path, names: list[str]) -> list[tuple[int, int]]:
  """Pairs file -> list of (i, j) frame indices into `names`."""
  index = {n: k for k, n in enumerate(names)}
  out = []
  for lineno, line in enumerate(Path(path).read_text().splitlines(), 1):
    if not line.strip() or line.startswith("#"):
      continue
    parts = line.split()
    if len(parts) < 2 or parts[0] not in index or parts[1] not in index:
      raise SequenceError(f"pairs file {path} line {lineno}: unknown image in {line!r}")
    out.append((index[parts[0]], index[parts[1]]))
  return out


def select_keyframes(
  seq_dir, names: list[str], describe_fn: Callable, conf: PairConf, progress: bool = True
) -> tuple[list[int], list[dict]]:
  """Keyframes of a sequence from its images (`PairConf` documents the rule).

  describe_fn(images (B,H,W,3) uint8) -> (B,H,W,C). The probe grid lies inside mask.png
  (3 px margin) and is matched with `ddl_jax.dense_match` (3-px cycle check) from the last
  keyframe into each following frame. Returns the keyframe indices (frame 0 first) and, per
  frame after the first, `{"frame", "motion", "overlap"}` measured from its keyframe.
  """
  from ddl_jax.matching import dense_match
  from ddl_jax.sequences import image_size, load_image, load_mask

  from .common import progress as bar

  seq = Path(seq_dir)
  h, w = image_size(seq, names)
  mask = load_mask(seq, (h, w), margin=3)
  s = int(conf.probe_step)
  ys, xs = np.mgrid[s // 2 : h : s, s // 2 : w : s]
  probe = np.stack([xs.ravel(), ys.ravel()], -1)
  probe = probe[mask[probe[:, 1], probe[:, 0]]].astype(np.int32)
  if len(probe) == 0:
    raise SequenceError(f"{seq}: no probe point inside mask.png (probe_step {s} px)")
  diag = float(np.hypot(h, w))

  def describe(k):
    return np.asarray(describe_fn(load_image(seq, names[k])[None]), np.float32)[0]

  keys, log = [0], []
  ref = describe(0)
  for k in bar(range(1, len(names)), desc="keyframes", unit="frame", disable=not progress):
    cur = describe(k)
    out = dense_match(ref, cur, probe, cycle_threshold=3.0)
    ok = np.asarray(out["valid"])
    shift = np.linalg.norm(np.asarray(out["points_b"])[ok] - probe[ok], axis=-1)
    motion = float(np.median(shift)) / diag if ok.any() else 0.0
    overlap = float(ok.mean())
    log.append(dict(frame=k, motion=round(motion, 4), overlap=round(overlap, 3)))
    if motion >= conf.keyframe_motion or overlap < conf.min_overlap:
      keys.append(k)
      ref = cur
  return keys, log


def keyframe_pairs(keys: list[int], keyframe_window: int, num_frames: int) -> list[tuple[int, int]]:
  """(keys[a], keys[b]) for 0 < b - a <= keyframe_window, and every other frame with the
  keyframes before and after it (sorted, each pair once, earlier frame first)."""
  out = {
    (keys[a], keys[b])
    for a in range(len(keys))
    for b in range(a + 1, min(len(keys), a + keyframe_window + 1))
  }
  for i in range(num_frames):
    before = [k for k in keys if k < i]
    after = [k for k in keys if k > i]
    if i not in keys and before:
      out.add((before[-1], i))
    if i not in keys and after:
      out.add((i, after[0]))
  return sorted(out)


def make_pairs(
  names: list[str],
  out_path,
  conf: PairConf | None = None,
  overwrite: bool = False,
  seq_dir=None,
  describe_fn: Callable | None = None,
  descriptor_tag: str | None = None,
  progress: bool = True,
) -> Path:
  """Stage 2: write the pairs of the frames `names` at most `conf.window` apart to
  `out_path` (skips if done); returns out_path.

  conf.bidirectional also lists each pair reversed (j, i), so the dense matcher matches
  the later frame's keypoints back into the earlier frame too. conf.keyframes adds the
  keyframe pairs (`select_keyframes` on the frames of `seq_dir` with `describe_fn`, named by
  `descriptor_tag` in the stamp); the stamp records the keyframes and the measured motion.
  """
  conf = conf or PairConf()
  window, bidirectional = conf.window, conf.bidirectional
  params = dict(window=window, names=list(names))
  if bidirectional:  # only when on, so earlier outputs stay valid
    params["bidirectional"] = True
  if conf.keyframes:
    if describe_fn is None or seq_dir is None:
      raise ValueError("pairs.keyframes needs the sequence folder and a describe_fn")
    params["keyframes"] = dict(
      motion=conf.keyframe_motion,
      window=conf.keyframe_window,
      min_overlap=conf.min_overlap,
      probe_step=conf.probe_step,
      descriptor=descriptor_tag or getattr(describe_fn, "descriptor_tag", None),
    )
  if is_done(out_path, STAGE, params, overwrite):
    return Path(out_path)
  pairs = temporal_pairs(len(names), window)
  extra = {}
  if conf.keyframes:
    keys, log = select_keyframes(seq_dir, names, describe_fn, conf, progress)
    pairs = sorted(set(pairs) | set(keyframe_pairs(keys, conf.keyframe_window, len(names))))
    extra = dict(keyframes=keys, motion=log)
  if bidirectional:
    pairs = sorted(pairs + [(j, i) for i, j in pairs])
  write_pairs(out_path, names, pairs)
  write_stamp(out_path, STAGE, params, **extra)
  return Path(out_path)


def pairs_info(out_path) -> dict:
  """The keyframes and measured motion that `make_pairs` recorded (empty without keyframes)."""
  from .common import stamp_path

  p = stamp_path(out_path)
  if not p.is_file():
    return {}
  st = json.loads(p.read_text())
  return {k: st[k] for k in ("keyframes", "motion") if k in st}


class AdaptiveSearch:
  """The authors' adaptive frame search beyond the temporal window, for one source frame.

  After the in-window pairs of source frame i, frames i + window + 1, i + window + 2, ...
  are matched one after another while the pair's inlier ratio (cycle-consistent fraction
  of the source keypoints) is at least the running mean of the ratios of frame i's pairs
  so far; the first pair below the mean stops the search (and is not kept). At most
  `max_extra` extra frames.
  """

  def __init__(self, max_extra: int = 30):
    self.max_extra = max_extra
    self.ratios: list[float] = []
    self.extra = 0

  def add(self, ratio: float) -> None:
    """Record an in-window (or accepted) pair's inlier ratio."""
    self.ratios.append(float(ratio))

  def accept(self, ratio: float) -> bool:
    """Decide on an extra pair; accepted ratios join the running mean."""
    if self.extra >= self.max_extra:
      return False
    mean = sum(self.ratios) / len(self.ratios) if self.ratios else 0.0
    if ratio >= mean and ratio > 0:
      self.ratios.append(float(ratio))
      self.extra += 1
      return True
    return False
