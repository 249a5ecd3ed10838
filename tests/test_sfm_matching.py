"""The dense-matching stage of `ddl_jax.sfm`: pairs, the descriptor cache, matchers, targets."""

from __future__ import annotations

import json
import os

import cv2
import h5py
import numpy as np
import pytest
from sfm_oracle import tracks_from_db
from sfm_toy import numpy_dense_match, oracle_describe_fn, world_points

from ddl_jax import describers, sfm
from ddl_jax.sequences import list_images, load_image
from ddl_jax.sfm import KeypointConf, MatchConf, PairConf, SfMConf

os.environ.setdefault("DDL_SFM_NO_PROGRESS", "1")


def test_adaptive_search_beyond_window(tmp_path):
  """Frame index encoded in the descriptors; the fake matcher's inlier ratio depends on distance."""
  seq = tmp_path / "seq"
  (seq / "images").mkdir(parents=True)
  rng = np.random.default_rng(0)
  for i in range(8):
    cv2.imwrite(
      str(seq / "images" / f"{i:08d}.png"), rng.integers(0, 255, (16, 16, 3), dtype=np.uint8)
    )
  names = list_images(seq)
  lookup = {load_image(seq, n).tobytes(): i for i, n in enumerate(names)}
  calls = []

  def describe(images):
    calls.append(len(images))
    out = np.zeros(images.shape[:3] + (2,), np.float32)
    for b, im in enumerate(images):
      out[b, ..., 0] = lookup[im.tobytes()]
    return out

  ratio = {1: 0.9, 2: 0.8, 3: 0.86, 4: 0.5, 5: 0.95}

  def match(desc_a, desc_b, points_a, cycle_threshold=3.0):
    d = int(round(float(desc_b[0, 0, 0]) - float(desc_a[0, 0, 0])))
    n = len(points_a)
    valid = np.arange(n) < int(round(ratio.get(d, 0.0) * n))
    return dict(
      points_b=np.asarray(points_a, np.int32),
      valid=valid,
      cycle_error=np.zeros(n, np.float32),
      score=np.ones(n, np.float32),
    )

  kp = sfm.extract_keypoints(
    seq, tmp_path / "kp.h5", KeypointConf(method="grid", grid_step=1, mask_margin=0)
  )
  pairs = sfm.make_pairs(names, tmp_path / "pairs.txt", PairConf(window=2))
  raw = sfm.match_dense(
    seq,
    kp,
    pairs,
    tmp_path / "raw.h5",
    describe_fn=describe,
    conf=MatchConf(adaptive=True, pair_batch_size=2, point_bucket=0),
    match_fn=match,
    descriptor_tag="fake",
  )
  got = {(r["name0"], r["name1"]) for r in sfm.dense.read_raw_matches(raw)}
  assert {n1 for n0, n1 in got if n0 == names[0]} == {names[1], names[2], names[3]}
  assert (names[0], names[4]) not in got and (names[0], names[5]) not in got
  for r in sfm.dense.read_raw_matches(raw):
    assert (
      len(r["points0"])
      == r["n_valid"]
      == int(round(ratio[int(r["name1"][:8]) - int(r["name0"][:8])] * 256))
    )
  n_calls = len(calls)
  sfm.match_dense(
    seq,
    kp,
    pairs,
    tmp_path / "raw.h5",
    describe_fn=describe,
    conf=MatchConf(adaptive=True, pair_batch_size=2, point_bucket=0),
    match_fn=match,
    descriptor_tag="fake",
  )
  assert len(calls) == n_calls  # skipped


def test_descriptor_cache_is_bounded():
  described = []

  def describe(images):
    described.extend(int(im[0, 0, 0]) for im in images)
    return images.astype(np.float32)

  cache = describers.DescriptorCache(
    describe, lambda k: np.full((2, 2, 3), k, np.uint8), num_frames=10, capacity=3, batch_size=2
  )
  for i in range(10):
    assert float(cache.get(i)[0, 0, 0]) == i
    assert len(cache._data) <= 3
  assert described == list(range(10)) and cache.calls == 5
  assert cache.get(9).dtype == np.float16


def test_numpy_matcher_agrees_with_ddl_jax(toy_seq):
  """The production matcher (ddl_jax.dense_match_batched) through match_dense's batching."""
  import jax.numpy as jnp

  ddl_jax = pytest.importorskip("ddl_jax")
  if not hasattr(ddl_jax, "dense_match_batched"):
    pytest.skip("ddl_jax.dense_match_batched not available")
  desc = oracle_describe_fn(toy_seq)(
    np.stack([load_image(toy_seq, n) for n in ("00000000.png", "00000002.png")])
  )
  pts = sfm.keypoints.grid_keypoints(np.ones((96, 128), bool), 8).astype(np.int32)
  ref = numpy_dense_match(desc[0], desc[1], pts, cycle_threshold=3.0)
  got = ddl_jax.dense_match_batched(
    jnp.asarray(desc[:1]), jnp.asarray(desc[1:]), pts[None], cycle_threshold=3.0
  )
  np.testing.assert_array_equal(np.asarray(got["valid"][0]), ref["valid"])
  v = ref["valid"]
  assert v.mean() > 0.6
  np.testing.assert_array_equal(np.asarray(got["points_b"][0])[v], ref["points_b"][v])


@pytest.mark.parametrize("matcher", ["fast", "exhaustive"])
def test_match_dense_with_default_jax_matcher(toy_seq, tmp_path, matcher):
  import jax.numpy as jnp

  oracle = oracle_describe_fn(toy_seq)
  names = list_images(toy_seq)
  kp = sfm.extract_keypoints(toy_seq, tmp_path / "kp.h5", KeypointConf(method="grid", grid_step=8))
  pairs = sfm.make_pairs(names, tmp_path / "pairs.txt", PairConf(window=2))
  raw_jax = sfm.match_dense(
    toy_seq,
    kp,
    pairs,
    tmp_path / "jax.h5",
    describe_fn=lambda im: jnp.asarray(oracle(im)),
    conf=MatchConf(pair_batch_size=2, matcher=matcher),
    descriptor_tag="oracle",
  )
  raw_np = sfm.match_dense(
    toy_seq,
    kp,
    pairs,
    tmp_path / "np.h5",
    describe_fn=oracle,
    match_fn=numpy_dense_match,
    descriptor_tag="oracle",
  )
  a = {(r["name0"], r["name1"]): r for r in sfm.dense.read_raw_matches(raw_jax)}
  b = {(r["name0"], r["name1"]): r for r in sfm.dense.read_raw_matches(raw_np)}
  assert a.keys() == b.keys() and len(a) == 13
  for k in a:
    assert len(a[k]["points0"]) > 0.5 * a[k]["n_query"]
    # same float16 storage and float32 matching: identical matches
    np.testing.assert_array_equal(a[k]["points1"], b[k]["points1"])
  stamp = json.loads(sfm.common.stamp_path(raw_jax).read_text())["params"]
  assert stamp["matcher"] == matcher and stamp["precision"] == "highest"


def _project(seq_dir, i, j, points):
  """Ground-truth location in frame j of frame i's pixels `points` (N, 2) int (x, y)."""
  gt = np.load(os.path.join(seq_dir, "ground_truth.npz"))
  world, _ = world_points(seq_dir, i)
  xyz = world[points[:, 1], points[:, 0]]
  cam = xyz @ gt["cam_from_world"][j][:, :3].T + gt["cam_from_world"][j][:, 3]
  uv = cam @ gt["K"].T
  return uv[:, :2] / uv[:, 2:]


def _oracle_stage_inputs(seq, tmp_path, **keypoint_kwargs):
  """(names, keypoints file, pairs file (window 2), match_dense kwargs with the oracle descriptors)."""
  names = list_images(seq)
  kp = sfm.extract_keypoints(seq, tmp_path / "kp.h5", KeypointConf(**keypoint_kwargs))
  pairs = sfm.make_pairs(names, tmp_path / "pairs.txt", PairConf(window=2))
  kw = dict(
    describe_fn=oracle_describe_fn(seq), match_fn=numpy_dense_match, descriptor_tag="oracle"
  )
  return names, kp, pairs, kw


def test_subpixel_dense_targets_are_closer_to_the_truth(toy_seq, tmp_path):
  names, kp, pairs, kw = _oracle_stage_inputs(toy_seq, tmp_path, method="dog", max_keypoints=600)
  raw_i = sfm.match_dense(toy_seq, kp, pairs, tmp_path / "int.h5", **kw)
  raw_s = sfm.match_dense(
    toy_seq, kp, pairs, tmp_path / "sub.h5", conf=MatchConf(subpixel=True), **kw
  )
  with h5py.File(raw_s, "r") as f:
    assert bool(f.attrs["subpixel"])
  err_i, err_s = [], []
  ri = {(r["name0"], r["name1"]): r for r in sfm.dense.read_raw_matches(raw_i)}
  for r in sfm.dense.read_raw_matches(raw_s):
    a = ri[(r["name0"], r["name1"])]
    np.testing.assert_array_equal(a["points0"], r["points0"])  # same kept matches
    assert r["points1"].dtype == np.float32 and a["points1"].dtype == np.int32
    np.testing.assert_array_less(np.abs(r["points1"] - a["points1"]), 0.5 + 1e-6)
    truth = _project(toy_seq, names.index(r["name0"]), names.index(r["name1"]), r["points0"])
    err_i.append(np.linalg.norm(a["points1"] - truth, axis=1))
    err_s.append(np.linalg.norm(r["points1"] - truth, axis=1))
  err_i, err_s = np.concatenate(err_i), np.concatenate(err_s)
  good = err_i < 2
  assert good.sum() > 1000
  assert np.median(err_s[good]) < 0.8 * np.median(err_i[good])
  # the database keeps the sub-pixel locations (means of what fell into a pixel) and still chains tracks
  db = sfm.build_database(toy_seq, kp, raw_s, tmp_path / "db" / "database.db")
  with h5py.File(tmp_path / "db" / "features.h5", "r") as f:
    k = f[names[1]]["keypoints"][()]
  assert np.mean(k != np.rint(k)) > 0.3
  assert max(tracks_from_db(db)) >= 4


def test_target_mask_margin_drops_matches_near_the_rim(toy_seq, tmp_path):
  """target_mask_margin=M keeps exactly the margin-0 matches whose target is >= M px inside the FOV."""
  _, kp, pairs, kw = _oracle_stage_inputs(toy_seq, tmp_path, method="grid", grid_step=3)
  raw_0 = sfm.match_dense(toy_seq, kp, pairs, tmp_path / "m0.h5", **kw)
  raw_m = sfm.match_dense(
    toy_seq, kp, pairs, tmp_path / "m8.h5", conf=MatchConf(target_mask_margin=8), **kw
  )
  # distance of every pixel to the nearest pixel outside the mask, brute force (independent of cv2.erode)
  mask = cv2.imread(str(toy_seq / "mask.png"), cv2.IMREAD_GRAYSCALE) > 127
  h, w = mask.shape
  out_p = np.pad(~mask, 1, constant_values=True)  # the frame's outside counts too
  in_p = ~out_p
  near_in = np.zeros_like(in_p)  # outside pixels next to an inside one
  for dy in (-1, 0, 1):
    for dx in (-1, 0, 1):
      near_in |= np.roll(np.roll(in_p, dy, 0), dx, 1)
  edge = np.argwhere(out_p & near_in) - 1  # (y, x); the nearest outside pixel is one of these
  inside = np.argwhere(mask)
  dist = np.zeros((h, w))
  dist[inside[:, 0], inside[:, 1]] = np.sqrt(
    np.min(((inside[:, None] - edge[None]) ** 2).sum(-1), axis=1)
  )
  full = {(r["name0"], r["name1"]): r for r in sfm.dense.read_raw_matches(raw_0)}
  dropped = kept = 0
  for r in sfm.dense.read_raw_matches(raw_m):
    a = full[(r["name0"], r["name1"])]
    d_a = dist[a["points1"][:, 1], a["points1"][:, 0]]
    d_m = dist[r["points1"][:, 1], r["points1"][:, 0]]
    assert np.all(d_m >= 8 - 1.5)  # nothing kept near the rim
    sub = {tuple(p) for p in np.concatenate([a["points0"], a["points1"]], 1)}
    got = {tuple(p) for p in np.concatenate([r["points0"], r["points1"]], 1)}
    assert got <= sub  # a subset of the margin-0 matches
    far = {
      tuple(p) for p, d in zip(np.concatenate([a["points0"], a["points1"]], 1), d_a) if d > 8 + 1.5
    }
    assert far <= got  # every match well inside is kept
    dropped += len(sub) - len(got)
    kept += len(got)
  assert dropped > 100 and kept > 1000
  with pytest.raises(ValueError, match="target_mask_margin"):
    sfm.match_dense(
      toy_seq, kp, pairs, tmp_path / "neg.h5", conf=MatchConf(target_mask_margin=-1), **kw
    )
  with pytest.raises(ValueError, match="target_mask_margin applies to the dense methods"):
    sfm.run_sfm(
      toy_seq, tmp_path / "sift", "sift", SfMConf(matching=MatchConf(target_mask_margin=8))
    )
  assert not (tmp_path / "sift").exists()


def test_merge_points_average():
  a = np.array([[2.0, 3.0], [6.0, 1.0]])
  b = np.array([[2.3, 3.2], [1.9, 2.7], [8.6, 8.9]])
  kps, (ia, ib) = sfm.database.merge_points([a, b], (10, 10), quantize=True, average=True)
  np.testing.assert_allclose(
    kps, [[6, 1], [(2 + 2.3 + 1.9) / 3, (3 + 3.2 + 2.7) / 3], [8.6, 8.9]], rtol=1e-6
  )
  assert ia.tolist() == [1, 0] and ib.tolist() == [1, 1, 2]


def test_bidirectional_pairs_merge_into_one_database_pair(toy_seq, tmp_path):
  names = list_images(toy_seq)
  fwd = sfm.pairs.read_pairs(sfm.make_pairs(names, tmp_path / "f.txt", PairConf(window=2)), names)
  both = sfm.pairs.read_pairs(
    sfm.make_pairs(names, tmp_path / "b.txt", PairConf(window=2, bidirectional=True)), names
  )
  assert sorted(both) == sorted(fwd + [(j, i) for i, j in fwd]) and len(fwd) == 13
  kp = sfm.extract_keypoints(
    toy_seq, tmp_path / "kp.h5", KeypointConf(method="dog", max_keypoints=300)
  )
  raw = sfm.match_dense(
    toy_seq,
    kp,
    tmp_path / "b.txt",
    tmp_path / "raw.h5",
    describe_fn=oracle_describe_fn(toy_seq),
    match_fn=numpy_dense_match,
    descriptor_tag="oracle",
  )
  assert len(sfm.dense.read_raw_matches(raw)) == 26
  db = sfm.build_database(toy_seq, kp, raw, tmp_path / "db" / "database.db")
  summary = sfm.database.database_summary(db)
  assert summary["matched_pairs"] == 13  # both directions of a pair: one COLMAP pair


def test_a_short_last_pair_batch_is_padded_to_the_next_power_of_two():
  from ddl_jax.sfm.dense import batch_bucket

  assert [batch_bucket(n, 4) for n in (1, 2, 3, 4)] == [1, 2, 4, 4]
  assert [batch_bucket(n, 6) for n in range(1, 7)] == [1, 2, 4, 4, 6, 6]
  assert batch_bucket(3, 3) == 3 and batch_bucket(1, 1) == 1
  for bad in (0, 5):
    with pytest.raises(ValueError, match="batch"):
      batch_bucket(bad, 4)
