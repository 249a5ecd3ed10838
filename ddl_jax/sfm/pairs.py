"""Stage 2: image pairs within a temporal window (paper: every pair at most 30 frames apart).

The adaptive search beyond the window (continue to further frames while the pair's inlier
ratio stays above the running mean) needs match results, so it runs inside the matching
stage (`match_dense(..., adaptive=True)`, see `AdaptiveSearch`); this stage writes the
in-window pairs only. Pairs file: one 'name0 name1' per line (hloc / COLMAP format).
"""

from __future__ import annotations

from pathlib import Path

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


def make_pairs(
  names: list[str], out_path, conf: PairConf | None = None, overwrite: bool = False
) -> Path:
  """Stage 2: write the pairs of the frames `names` at most `conf.window` apart to
  `out_path` (skips if done); returns out_path.

  conf.bidirectional also lists each pair reversed (j, i), so the dense matcher matches
  the later frame's keypoints back into the earlier frame too.
  """
  conf = conf or PairConf()
  window, bidirectional = conf.window, conf.bidirectional
  params = dict(window=window, names=list(names))
  if bidirectional:  # only when on, so earlier outputs stay valid
    params["bidirectional"] = True
  if is_done(out_path, STAGE, params, overwrite):
    return Path(out_path)
  pairs = temporal_pairs(len(names), window)
  if bidirectional:
    pairs = sorted(pairs + [(j, i) for i, j in pairs])
  write_pairs(out_path, names, pairs)
  write_stamp(out_path, STAGE, params)
  return Path(out_path)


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
