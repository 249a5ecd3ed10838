"""The falloff pair schedule's rules (`MatchConf.window_falloff`, used by `match_dense`).

Each source frame's targets are matched nearest first. `Shares` gives the cycle-consistent
shares of frame i's pairs (i, j) (read when stored, else matched), asked `batch` targets at a
time, so no more pairs are matched than a decision needs.

- A cut: a side of frame i (earlier or later frames) none of whose targets overlaps i beyond
  its nearest one is left out (`without_cut_side`); when a farther one does, the better of
  the two nearest shares is the reference.
- A bad frame: a target whose share falls below the mark (`falloff` times the reference,
  the nearest share) and also below `falloff` times the last kept share on its side (a sudden drop)
  is skipped when a farther target on that side still overlaps i (`overlaps_beyond`);
  otherwise the frame's pairs end there, except on the other side when that side has skipped
  bad frames and kept no farther target yet: it goes on past them (a bridge over blurred
  frames, whose far side would otherwise come after the first side ended).
- A farther target overlaps i when its share reaches the mark, or when it matches better
  than the bad one (the bad share below `falloff` times its share) and as well as the frame
  at the same distance on the other side does (at least `falloff` times that share): frames
  far beyond a run of bad frames are measured against frames as far. The first target past
  skipped bad frames that does so is kept although it is below the mark (the bridge's pair).
- A frame skipped so from both sides whose own matches fail too is left out with its own
  pairs (`left_out`, `drop_frame`).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import h5py

from .common import pair_key

#: version of these rules, in the matching stage's params (a change recomputes the matching)
SCHEDULE_RULES = 3


class Shares(NamedTuple):
  """Frame i's shares: `of(js)` the cycle-consistent shares of the pairs (i, j), j in js;
  `listed`: i's listed targets; `batch`: targets asked at a time; `falloff`: the schedule's."""

  i: int
  listed: frozenset
  of: Callable
  batch: int
  falloff: float

  def as_far(self, ks: list[int]) -> list[float | None]:
    """Shares of the frames at the same distance as each of ks on the other side of i
    (2 i - k), None where that frame is not listed."""
    far = [2 * self.i - k for k in ks]
    known = [m for m in far if m in self.listed]
    got = dict(zip(known, self.of(known))) if known else {}
    return [got.get(m) for m in far]


def overlaps_beyond(s: Shares, j: int, share_j: float, targets: list[int], mark: float) -> bool:
  """Whether a target of frame s.i farther than j (share `share_j`) on j's side overlaps
  s.i: its share reaches `mark`, or it is above share_j / falloff and at least falloff times
  the share of the frame as far on the other side (module docs). Asked `batch` at a time,
  nearest first, until one does."""
  rest = [k for k in targets if (k > s.i) == (j > s.i) and abs(k - s.i) > abs(j - s.i)]
  for b in range(0, len(rest), s.batch):
    ks = rest[b : b + s.batch]
    got = s.of(ks)
    if any(r >= mark for r in got):
      return True
    better = [(k, r) for k, r in zip(ks, got) if share_j < s.falloff * r]
    far = s.as_far([k for k, _ in better]) if better else []
    if any(m is not None and r >= s.falloff * m for (_, r), m in zip(better, far)):
      return True
  return False


def bridges(s: Shares, j: int, share_j: float) -> bool:
  """Whether target j, on a side where bad frames were skipped and nothing kept since, is
  kept below the mark: its share is at least falloff times that of the frame as far on the
  other side."""
  (far,) = s.as_far([j])
  return far is not None and share_j >= s.falloff * far


def without_cut_side(s: Shares, targets: list[int]) -> tuple[list[int], float | None]:
  """Frame s.i's `targets` (nearest first) less a side of i (earlier or later frames) that it
  does not overlap, and the share the schedule measures against (None: that of the first
  target). A side goes when its nearest target has a share below `falloff` times the other
  side's nearest, and none of its farther targets overlaps i (`overlaps_beyond`: a cut).
  When one does, the nearest one is a bad frame (blurred or dark frames in between are no
  cut), and the other side's nearest share is the reference, so a bad nearest frame does not
  lower the bar for the others. All of the targets when one side has none."""
  i = s.i
  sides = [j for j in targets if j < i], [j for j in targets if j > i]
  if not all(sides):
    return targets, None
  near = s.of([sides[0][0], sides[1][0]])
  for weak in (0, 1):
    ref = s.falloff * near[1 - weak]
    if near[weak] < ref:  # then the other side is the better one
      if overlaps_beyond(s, sides[weak][0], near[weak], targets, ref):
        return targets, near[1 - weak]
      return sides[1 - weak], None
  return targets, None


def drop_frame(f: h5py.File, names: list[str], k: int) -> int:
  """Delete every stored pair of frame k, either way; how many there were."""
  keys = [pair_key(names[k], n) for n in names] + [pair_key(n, names[k]) for n in names]
  found = [key for key in keys if key in f]
  for key in found:
    del f[key]
  return len(found)


def left_out(
  skipped_by: dict[int, dict[int, float]], targets_of: Callable, own_shares: Callable, batch: int
) -> list[int]:
  """The frames to leave out, sorted. `skipped_by[k]` maps each frame that skipped frame k as
  bad to its mark. A candidate is a frame skipped by an earlier and a later frame; it is left
  out when its own matches fall below the lowest of its marks into every frame that is no
  candidate among its listed targets `targets_of(k)` and the frames that skipped it (a dark
  or washed-out frame). One that matches some such frame well stays (a frame of other
  brightness than its neighbours, which still matches frames like it).
  `own_shares(k, xs)`: the shares of k's own matches into xs, over all of k's source points;
  asked `batch` at a time, nearest first, until one reaches the mark."""
  candidates = {k for k, by in skipped_by.items() if min(by) < k < max(by)}
  out = []
  for k in sorted(candidates):
    mark = min(skipped_by[k].values())
    others = {x for x in [*targets_of(k), *skipped_by[k]] if x not in candidates}
    others = sorted(others, key=lambda x, k=k: (abs(x - k), x))
    good = any(
      s >= mark for b in range(0, len(others), batch) for s in own_shares(k, others[b : b + batch])
    )
    if not good:
      out.append(k)
  return out
