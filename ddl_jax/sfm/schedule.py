"""The falloff pair schedule's rules (`MatchConf.window_falloff`, used by `match_dense`).

Each source frame's targets are matched nearest first. `ratios_of(js)` gives the
cycle-consistent shares of the pairs (i, j), j in js (read when stored, else matched), and
is asked `batch` targets at a time, so no more pairs are matched than a decision needs.

- A cut: a side of frame i (earlier or later frames) none of whose targets reaches
  `falloff` times the other side's nearest share is left out (`without_cut_side`); when a
  farther one does, the better of the two nearest shares is the reference.
- A bad frame: a target whose share falls below the mark (`falloff` times the reference,
  the nearest share) and also below `falloff` times the last kept share on its side (a sudden drop)
  is skipped when a farther target on that side still reaches the mark
  (`overlaps_beyond`); otherwise the frame's pairs end there, except on the other side when
  that side has skipped bad frames and kept no farther target yet: it goes on past them (a
  bridge over blurred frames, whose far side would otherwise come after the first side ended).
- A frame skipped so from both sides whose own matches fail too is left out with its own
  pairs (`left_out`, `drop_frame`).
"""

from __future__ import annotations

from typing import Callable

import h5py

from .common import pair_key

#: version of these rules, in the matching stage's params (a change recomputes the matching)
SCHEDULE_RULES = 2


def overlaps_beyond(
  i: int, j: int, targets: list[int], threshold: float, ratios_of: Callable, batch: int
) -> bool:
  """Whether a target of frame i farther than j on j's side has a share of at least
  `threshold` (asked `batch` at a time, nearest first, until one has)."""
  rest = [k for k in targets if (k > i) == (j > i) and abs(k - i) > abs(j - i)]
  for s in range(0, len(rest), batch):
    if any(r >= threshold for r in ratios_of(rest[s : s + batch])):
      return True
  return False


def without_cut_side(
  i: int, targets: list[int], falloff: float, ratios_of: Callable, batch: int
) -> tuple[list[int], float | None]:
  """Frame i's `targets` (nearest first) less a side of i (earlier or later frames) that it
  does not overlap, and the share the schedule measures against (None: that of the first
  target). A side goes when its nearest target has a share below `falloff` times the other
  side's nearest, and so has each of its farther targets (a cut). When a farther one reaches
  it, the nearest one is a bad frame (one blurred or dark frame in between is no cut), and
  the other side's nearest share is the reference, so a bad nearest frame does not lower the
  bar for the others. All of the targets when one side has none."""
  sides = [j for j in targets if j < i], [j for j in targets if j > i]
  if not all(sides):
    return targets, None
  near = ratios_of([sides[0][0], sides[1][0]])
  for weak in (0, 1):
    ref = falloff * near[1 - weak]
    if near[weak] < ref:  # then the other side is the better one
      if overlaps_beyond(i, sides[weak][0], targets, ref, ratios_of, batch):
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
