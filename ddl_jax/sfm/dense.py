"""Stage 3: dense matching of source keypoints into target frames (cycle consistency).

For each pair (i, j) the source keypoints of frame i (rounded to the pixel, unique) are
matched into frame j's dense descriptor map by `match_fn` (the `ddl_jax.dense_match`
signature) or, batched over several target frames, by `match_batched_fn`
(`ddl_jax.dense_match_batched`). Descriptors are computed once per frame by `describe_fn`
and kept in a small LRU (`ddl_jax.describers.DescriptorCache`) that spans the temporal window, stored as
float16 by default (numpy or device arrays alike).

Raw matches file (HDF5, "dense_matches.h5"; also written by the SIFT baseline): one group
per pair at hloc's pair name '{name0}/{name1}' with
  points0 (M, 2) source (x, y), points1 (M, 2) target (x, y)   (int32 dense, float32 SIFT
        and dense with subpixel=True: targets refined by `ddl_jax.matching.refine_subpixel`)
  scores (M,) float32, cycle_error (M,) float32 (dense only)
  attrs: name0, name1, n_query, n_valid (cycle-consistent, not on over-exposed pixels),
  inlier_ratio = n_valid / n_query
and file attributes: format version, kind ('dense' | 'sift'), params_sha1 (full params in
the .meta.json stamp).
Only kept matches are stored (cycle-consistent and landing inside the target mask). Over-exposed
pixels (`MatchConf.saturation`) are neither source points nor targets.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Callable

import h5py
import numpy as np

from ddl_jax.describers import DescriptorCache, stack
from ddl_jax.errors import SequenceError
from ddl_jax.sequences import image_size, list_images, load_image, load_mask, saturated_pixels

from .common import (
  FORMAT_KEY,
  FORMAT_VERSION,
  is_done,
  logger,
  pair_key,
  params_digest,
  remove_output,
  stamp_path,
  write_stamp,
)
from .conf import MatchConf
from .output import bar
from .pairs import AdaptiveSearch, read_pairs
from .schedule import (
  SCHEDULE_RULES,
  Shares,
  bridges,
  drop_frame,
  left_out,
  overlaps_beyond,
  without_cut_side,
)

STAGE = "dense_matches"


def default_match_fns(matcher: str = "fast"):
  """(match_fn, match_batched_fn) of `matcher` (`MatchConf.matcher`): 'fast'
  (`ddl_jax.fast_dense_match`, the same answers as exhaustive matching) or 'exhaustive'
  (`ddl_jax.dense_match`). Imported on first use (jax)."""
  if matcher == "fast":
    from ddl_jax import fast_matching

    return fast_matching.fast_dense_match, fast_matching.fast_dense_match_batched
  if matcher == "exhaustive":
    from ddl_jax import matching

    return matching.dense_match, matching.dense_match_batched
  raise ValueError(f"matcher must be 'fast' or 'exhaustive', got {matcher!r}")


# ----------------------------------------------------------------------------- helpers


def source_points(keypoints: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
  """Keypoints (K, 2) float -> unique nearest pixels (N, 2) int32 (x, y), first-seen order."""
  h, w = shape
  q = np.rint(np.asarray(keypoints, np.float64)).astype(np.int64).reshape(-1, 2)
  q[:, 0] = np.clip(q[:, 0], 0, w - 1)
  q[:, 1] = np.clip(q[:, 1], 0, h - 1)
  _, first = np.unique(q[:, 1] * w + q[:, 0], return_index=True)
  return q[np.sort(first)].astype(np.int32)


def batch_bucket(n: int, batch_size: int) -> int:
  """Batch size a batch of n <= batch_size pairs is padded to: batch_size if n is, else the
  next power of two (at most batch_size), so few shapes compile and few pairs are padding."""
  if not 1 <= n <= batch_size:
    raise ValueError(f"batch of {n} pairs for a batch size of {batch_size}")
  return n if n == batch_size else min(batch_size, 1 << (n - 1).bit_length())


def _pad_points(points: np.ndarray, bucket: int) -> np.ndarray:
  """Pad (N, 2) to a multiple of `bucket` rows by repeating the last row (fixed jit shapes)."""
  n = len(points)
  m = max(bucket, int(np.ceil(n / bucket)) * bucket) if bucket > 0 else n
  if m == n:
    return points
  return np.concatenate([points, np.repeat(points[-1:], m - n, 0)])


def upstream_params(path) -> object:
  """The stamp params of an upstream output (so downstream stages notice changes)."""
  try:
    return json.loads(stamp_path(path).read_text()).get("params")
  except (OSError, ValueError):
    p = Path(path)
    return {"mtime": p.stat().st_mtime if p.exists() else None}


def read_raw_matches(path) -> list[dict]:
  """All pair groups of a raw matches file: dicts with name0, name1, arrays and attrs."""
  out = []
  try:
    f = h5py.File(path, "r")
  except OSError as exc:
    raise SequenceError(f"cannot open matches file {path}: {exc}") from exc
  with f:

    def visit(_, obj):
      if isinstance(obj, h5py.Group) and "name0" in obj.attrs:
        d = {k: v[()] for k, v in obj.items()}
        d.update({k: (v.item() if hasattr(v, "item") else v) for k, v in obj.attrs.items()})
        out.append(d)

    f.visititems(visit)
  return out


def _write_pair(f: h5py.File, name0: str, name1: str, data: dict, attrs: dict) -> None:
  key = pair_key(name0, name1)
  if key in f:
    del f[key]
  g = f.create_group(key)
  for k, v in data.items():
    g.create_dataset(k, data=v)
  g.attrs["name0"], g.attrs["name1"] = name0, name1
  for k, v in attrs.items():
    g.attrs[k] = v


def _open_partial(partial: Path, params: dict) -> h5py.File:
  """Resume a half-written output with the same params, else start a new one."""
  text = params_digest(params)
  if partial.exists():
    try:
      f = h5py.File(partial, "a")
      if f.attrs.get("params_sha1") == text:
        return f
      f.close()
    except OSError:
      pass
    partial.unlink()
  f = h5py.File(partial, "w")
  f.attrs[FORMAT_KEY] = FORMAT_VERSION
  f.attrs["params_sha1"] = text  # full params: the .meta.json stamp
  return f


# ----------------------------------------------------------------------------- stage


def match_dense(
  seq_dir,
  keypoints_path,
  pairs_path,
  out_path,
  describe_fn: Callable,
  conf: MatchConf | None = None,
  match_fn: Callable | None = None,
  match_batched_fn: Callable | None = None,
  descriptor_tag: str | None = None,
  allow_gaps: bool = False,
  overwrite: bool = False,
  progress: bool = True,
) -> Path:
  """Stage 3: dense matches of every pair -> raw matches HDF5 (layout in the module docs).

  describe_fn(images (B,H,W,3) uint8) -> (B,H,W,C) float32; match_fn: dense_match API;
  match_batched_fn: dense_match_batched API (used when given, or when neither is given:
  ddl_jax's). `descriptor_tag` names the descriptor (e.g. the checkpoint) in the stamp, so
  a new model recomputes. Resumes a half-written file pair by pair; skips when done.

  The options are `conf` (`MatchConf`). Source frames are processed in order; each batch
  matches one source frame into up to `pair_batch_size` targets (a shorter last batch padded
  to the next power of two, `batch_bucket`, and the points to a `point_bucket` multiple, so
  jitted matchers compile once per shape and little is matched twice; the default 2 was the
  fastest of 1, 2 and 4 in `benchmarks/pair_batching.py`, and the matches do not depend on
  it). `adaptive=True` extends each source frame's pairs past the window (`AdaptiveSearch`).
  `window_falloff` > 0 is the opposite schedule: each source frame's targets are matched
  nearest first, and the first one whose cycle-consistent share falls below `window_falloff`
  times that of the nearest target ends the frame's pairs (the stamp's `num_pairs` counts the
  stored ones); a cut, a bad frame and a frame left out are the rules of
  `ddl_jax.sfm.schedule` (the stamp's `left_out` lists the frames left out).
  Descriptors are passed to the matcher in `storage_dtype` unless `match_dtype` is given
  (ddl_jax.dense_match casts to its compute dtype inside the jitted program).
  subpixel=True refines each kept target to sub-pixel precision (a parabola through the
  source descriptor's responses around it, `ddl_jax.matching.refine_subpixel`) and
  stores points1 as float32. `target_mask_margin` > 0 drops matches whose target lies within
  that many px of the field-of-view rim (mask.png eroded; 0: anywhere inside the mask).
  """
  conf = conf or MatchConf()
  cycle_threshold, subpixel, adaptive = conf.cycle_threshold, conf.subpixel, conf.adaptive
  adaptive_max_extra, target_mask_margin = conf.adaptive_max_extra, conf.target_mask_margin
  falloff = conf.window_falloff
  pair_batch_size, describe_batch_size = conf.pair_batch_size, conf.describe_batch_size
  point_bucket, match_dtype, match_kwargs = conf.point_bucket, conf.match_dtype, conf.match_kwargs
  seq, out_path = Path(seq_dir), Path(out_path)
  names = list_images(seq, allow_gaps=allow_gaps)
  if describe_fn is None:
    raise ValueError("match_dense needs describe_fn(images (B,H,W,3) uint8) -> (B,H,W,C)")
  builtin = match_fn is None and match_batched_fn is None
  if builtin:
    match_fn, match_batched_fn = default_match_fns(conf.matcher)
  pairs = read_pairs(pairs_path, names)
  tag = (
    descriptor_tag
    or f"{getattr(describe_fn, '__module__', '')}.{getattr(describe_fn, '__qualname__', repr(describe_fn))}"
  )
  params = dict(
    cycle_threshold=cycle_threshold,
    adaptive=adaptive,
    adaptive_max_extra=adaptive_max_extra if adaptive else None,
    descriptor=tag,
    match_kwargs=dict(match_kwargs or {}),
    keypoints=upstream_params(keypoints_path),
    pairs=[list(p) for p in pairs],
  )
  if subpixel:  # only when on, so outputs of earlier versions stay valid
    params["subpixel"] = True
  if target_mask_margin:
    params["target_mask_margin"] = int(target_mask_margin)
  if falloff:
    params["window_falloff"] = float(falloff)
    params["schedule_rules"] = SCHEDULE_RULES  # outputs of earlier rules are recomputed
  params["saturation"] = int(conf.saturation)
  if builtin:
    from ddl_jax.ops import precision_name

    params["matcher"] = conf.matcher
    params["precision"] = precision_name(conf.precision)
  if is_done(out_path, STAGE, params, overwrite):
    return out_path
  remove_output(out_path)
  out_path.parent.mkdir(parents=True, exist_ok=True)
  shape = image_size(seq, names)
  tgt_mask = load_mask(seq, shape, margin=target_mask_margin)
  with h5py.File(keypoints_path, "r") as kf:
    queries = {}
    for i, name in enumerate(names):
      if name not in kf:
        raise SequenceError(f"keypoints file {keypoints_path} has no image {name}")
      queries[i] = source_points(kf[name]["keypoints"][()], shape)
  # over-exposed pixels of each frame (None: none): no source point there, no target either
  sat = dict.fromkeys(range(len(names)))
  if conf.saturation:  # (the frames are read once more only when it is on)
    sat = {k: saturated_pixels(load_image(seq, n), conf.saturation) for k, n in enumerate(names)}
  sources = {i: len(q) for i, q in queries.items()}  # before the over-exposed ones are dropped
  for i, s in sat.items():
    if s is not None:
      queries[i] = queries[i][~s[queries[i][:, 1], queries[i][:, 0]]]
  by_source: dict[int, list[int]] = {}
  for i, j in pairs:
    by_source.setdefault(i, []).append(j)
  span = max([j - i for i, j in pairs] + [1])
  cache = DescriptorCache(
    describe_fn,
    lambda k: load_image(seq, names[k]),
    len(names),
    capacity=conf.cache_size or span + pair_batch_size + describe_batch_size + 1,
    batch_size=describe_batch_size,
    dtype=conf.storage_dtype,
  )
  kw = dict(match_kwargs or {})
  kw["cycle_threshold"] = cycle_threshold
  if builtin:
    kw.setdefault("precision", conf.precision)

  def run_batch(i: int, targets: list[int]) -> list[dict]:
    """Match frame i's queries into `targets`; list of per-target numpy result dicts."""
    pts = queries[i]
    n = len(pts)
    if n == 0:
      return [None] * len(targets)
    padded = _pad_points(pts, point_bucket)
    desc_a = cache.get(i)
    descs_b = [cache.get(j) for j in targets]
    if match_dtype is not None:
      desc_a = desc_a.astype(match_dtype)
      descs_b = [d.astype(match_dtype) for d in descs_b]
    if match_batched_fn is not None:
      p = len(targets)
      full = descs_b + [descs_b[-1]] * (batch_bucket(p, pair_batch_size) - p)
      stack_b = stack(full)
      stack_a = stack([desc_a] * len(full))
      res = match_batched_fn(
        stack_a, stack_b, np.broadcast_to(padded, (len(full),) + padded.shape), **kw
      )
      res = {k: np.asarray(v) for k, v in res.items()}
      outs = [{k: v[b, :n] for k, v in res.items()} for b in range(p)]
    else:
      outs = []
      for d_b in descs_b:
        res = match_fn(desc_a, d_b, padded, **kw)
        outs.append({k: np.asarray(v)[:n] for k, v in res.items()})
    if subpixel:
      from ddl_jax.matching import refine_subpixel  # numpy and jax arrays alike

      for out, d_b in zip(outs, descs_b):
        out["points_b_subpixel"] = refine_subpixel(desc_a, d_b, pts, out["points_b"])
    return outs

  def keep(i: int, j: int, res: dict | None) -> tuple[dict, dict]:
    """Filter the result of pair (i, j) -> (datasets, attrs)."""
    pts = queries[i]
    if res is None:
      z = np.zeros((0, 2), np.int32)
      return (
        dict(
          points0=z, points1=z, scores=np.zeros(0, np.float32), cycle_error=np.zeros(0, np.float32)
        ),
        dict(n_query=0, n_valid=0, inlier_ratio=0.0),
      )
    pb = np.rint(res["points_b"]).astype(np.int64)
    valid = res["valid"].astype(bool)
    h, w = shape
    inside = (pb[:, 0] >= 0) & (pb[:, 0] < w) & (pb[:, 1] >= 0) & (pb[:, 1] < h)
    inside[inside] = tgt_mask[pb[inside, 1], pb[inside, 0]]
    if sat[j] is not None:  # a target on over-exposed pixels is no match
      valid = valid.copy()
      valid[inside] &= ~sat[j][pb[inside, 1], pb[inside, 0]]
    sel = valid & inside
    ratio = float(valid.mean()) if len(valid) else 0.0
    p1 = res["points_b_subpixel"][sel].astype(np.float32) if subpixel else pb[sel].astype(np.int32)
    return (
      dict(
        points0=pts[sel].astype(np.int32),
        points1=p1,
        scores=res["score"][sel].astype(np.float32),
        cycle_error=res["cycle_error"][sel].astype(np.float32),
      ),
      dict(n_query=len(pts), n_valid=int(valid.sum()), inlier_ratio=ratio),
    )

  def pair_attrs(i: int, js: list[int], computed: dict) -> list[dict]:
    """Attrs (n_query, n_valid, inlier_ratio) of the pairs (i, j), j in js: stored ones read,
    the others matched (their results added to `computed`)."""
    missing = [j for j in js if j not in computed and pair_key(names[i], names[j]) not in f]
    for s in range(0, len(missing), pair_batch_size):
      batch = missing[s : s + pair_batch_size]
      computed.update((j, keep(i, j, r)) for j, r in zip(batch, run_batch(i, batch)))
    return [
      computed[j][1] if j in computed else dict(f[pair_key(names[i], names[j])].attrs) for j in js
    ]

  def ratios(i: int, js: list[int], computed: dict) -> list[float]:
    """Cycle-consistent shares of the pairs (i, j), j in js (`pair_attrs`)."""
    return [float(a["inlier_ratio"]) for a in pair_attrs(i, js, computed)]

  partial = out_path.with_name(out_path.name + ".partial")
  f = _open_partial(partial, params)
  f.attrs["kind"] = "dense"
  f.attrs["cycle_threshold"] = cycle_threshold
  f.attrs["subpixel"] = bool(subpixel)
  n_pairs, skipped_by = 0, {}  # skipped_by: bad frame -> {frame that skipped it: its mark}
  try:
    pbar = bar(progress, total=len(pairs), desc="dense matching", unit="pair")
    for i in sorted(by_source):
      targets = all_targets = by_source[i]
      computed = {}  # j -> (datasets, attrs) of pairs (i, j) matched and not yet written
      share = functools.partial(ratios, i, computed=computed)  # share(js): pairs (i, j) shares
      shares = Shares(i, frozenset(all_targets), share, pair_batch_size, falloff)
      first = None  # the share each target's is measured against (None: the first one's)
      if falloff:  # nearest first: the schedule stops at the first pair whose matches fell off
        targets = sorted(targets, key=lambda j, i=i: (abs(j - i), j))
        targets, first = without_cut_side(shares, targets)
      search = AdaptiveSearch(adaptive_max_extra)
      kept, ended, last = 0, set(), {}  # ended: sides (j > i) whose pairs ended; last: kept
      gap = {}  # side -> bad frames skipped there and no farther target kept yet
      step = pair_batch_size if falloff else len(targets)  # falloff: decide after each batch
      for start in range(0, len(targets), step):
        if len(ended) == 2:  # the matches fell off: frame i's farther targets are left out
          break
        chunk = [j for j in targets[start : start + step] if (j > i) not in ended]
        for j, ratio in zip(chunk, share(chunk)):
          side = j > i
          if side in ended:
            continue
          mark = falloff * first if falloff and first is not None else 0.0
          if ratio < mark and not (gap.get(side) and bridges(shares, j, ratio)):
            sudden = ratio < falloff * last.get(side, first)  # against the side's last kept
            if sudden and overlaps_beyond(shares, j, ratio, targets, mark):
              computed.pop(j, None)  # a bad frame (dark, a glitch) between overlapping ones
              skipped_by.setdefault(j, {})[i] = mark
              gap[side] = True
              continue
            # the pairs end, but a side with bad frames skipped goes on past them (a bridge)
            ended.update([side] if gap.get(not side) else [False, True])
            continue
          first = ratio if first is None else first
          last[side], gap[side] = ratio, False
          if j in computed:
            _write_pair(f, names[i], names[j], *computed.pop(j))
          search.add(ratio)
          kept += 1
          pbar.update(1)
      pbar.update(len(all_targets) - kept)
      n_pairs += kept
      if adaptive and targets and kept == len(all_targets):
        j = max(targets) + 1
        stop = False
        while not stop and j < len(names):
          batch = list(range(j, min(len(names), j + pair_batch_size)))
          results = []
          for k in batch:  # resume: reuse stored extra pairs
            key = pair_key(names[i], names[k])
            results.append(("stored", float(f[key].attrs["inlier_ratio"])) if key in f else None)
          missing = [k for k, r in zip(batch, results) if r is None]
          computed = dict(zip(missing, run_batch(i, missing))) if missing else {}
          for k, r in zip(batch, results):
            if r is None:
              data, attrs = keep(i, k, computed[k])
              ratio = attrs["inlier_ratio"]
            else:
              ratio = r[1]
            if not search.accept(ratio):
              stop = True
              key = pair_key(names[i], names[k])
              if key in f:
                del f[key]
              break
            if r is None:
              _write_pair(f, names[i], names[k], data, attrs)
            n_pairs += 1
          j += pair_batch_size
    pbar.close()

    def own_shares(k: int, xs: list[int]) -> list[float]:
      """Shares of frame k's own matches into xs over all of k's source points (over-exposed
      ones count as failed)."""
      return [int(a["n_valid"]) / max(sources[k], 1) for a in pair_attrs(k, xs, {})]

    bad = left_out(skipped_by, lambda k: by_source.get(k, []), own_shares, pair_batch_size)
    for k in bad:
      n_pairs -= drop_frame(f, names, k)
      logger.warning(
        "dense matching: frame %s left out (its matches fell off from both sides)", names[k]
      )
    f.attrs["described_frames"] = cache.described
  finally:
    f.close()
  partial.rename(out_path)
  write_stamp(out_path, STAGE, params, num_pairs=n_pairs, left_out=[names[k] for k in bad])
  logger.info("dense matching: %d pairs, %d frames described", n_pairs, cache.described)
  return out_path
