"""Tests of the dense-matching-to-COLMAP SfM pipeline (ddl_jax.sfm) on a tiny known scene."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time

import cv2
import h5py
import numpy as np
import pycolmap
import pytest
from crash_helpers import script_mapper
from sfm_toy import numpy_dense_match, oracle_describe_fn, world_points, write_toy_sequence

from ddl_jax import colmap_child, describers, sfm
from ddl_jax.errors import ConfigError, SequenceError
from ddl_jax.sequences import list_images, load_ground_truth, load_image, load_mask
from ddl_jax.sfm import DatabaseConf, KeypointConf, MappingConf, MatchConf, PairConf, SfMConf
from ddl_jax.sfm import keypoints as kp_mod

os.environ.setdefault("DDL_SFM_NO_PROGRESS", "1")
THREADS = 2
#: the oracle runs' options: the paper's DoG keypoints (800 per frame), every pair <= 30 apart
ORACLE_CONF = SfMConf(keypoints=KeypointConf(method="dog", max_keypoints=800), num_threads=THREADS)


def _oracle_kw(seq) -> dict:
  """run_sfm's dense arguments with the oracle descriptors and the numpy matcher."""
  return dict(
    method="dense",
    describe_fn=oracle_describe_fn(seq),
    match_fn=numpy_dense_match,
    descriptor_tag="oracle",
  )


@pytest.fixture(scope="module")
def toy_seq(tmp_path_factory):
  """8 frames, 96x128, textured box interior with known poses/depth/K."""
  return write_toy_sequence(tmp_path_factory.mktemp("toy") / "seq", seed=0, frames=8)


@pytest.fixture(scope="module")
def oracle_run(toy_seq, tmp_path_factory):
  """Dense pipeline with ground-truth position-code descriptors and the numpy matcher."""
  out = tmp_path_factory.mktemp("oracle") / "out"
  t0 = time.perf_counter()
  stats = sfm.run_sfm(
    toy_seq,
    out,
    method="dense",
    conf=ORACLE_CONF,
    describe_fn=oracle_describe_fn(toy_seq),
    match_fn=numpy_dense_match,
    descriptor_tag="oracle",
  )
  stats["_wall"] = time.perf_counter() - t0
  return out, stats


def _tracks_from_db(db_path):
  """Union-find over (image_id, keypoint) nodes of a database's matches -> distinct images per track."""
  db = sfm.database.open_database(db_path)
  parent = {}

  def find(a):
    while parent.setdefault(a, a) != a:
      parent[a] = parent[parent[a]]
      a = parent[a]
    return a

  try:
    ids = sorted(im.image_id for im in db.read_all_images())
    for a in ids:
      for b in ids:
        if a < b and db.exists_matches(a, b):
          for k0, k1 in db.read_matches(a, b):
            ra, rb = find((a, int(k0))), find((b, int(k1)))
            if ra != rb:
              parent[ra] = rb
  finally:
    db.close()
  comps = {}
  for node in list(parent):
    comps.setdefault(find(node), set()).add(node[0])
  return [len(v) for v in comps.values()]


# ----------------------------------------------------------------------------- end to end


def test_oracle_dense_sfm_registers_all_frames(oracle_run):
  out, st = oracle_run
  assert st["registered"] == st["total"] == 8
  assert st["models"] == [8]  # one model holds every frame
  assert not list(out.glob("*.db-*"))  # no -wal/-shm files left beside the databases
  assert st["points"] > 500
  assert st["rotation_error_deg"] < 2.0
  assert st["rotation_error_deg_rotation_aligned"] < 0.5
  assert st["translation_error_relative"] < 0.02
  assert st["distinct_images_per_track"] > 3.0
  assert st["track_length"] >= st["distinct_images_per_track"]
  saved = json.loads((out / "stats.json").read_text())
  for key in (
    "registered",
    "total",
    "points",
    "track_length",
    "distinct_images_per_track",
    "rotation_error_deg",
    "translation_error",
  ):
    assert saved[key] == pytest.approx(st[key])
  assert len(sfm.evaluate.read_ply_xyz(out / "points.ply")) == st["points"]
  assert SfMConf(**saved["conf"]) == ORACLE_CONF  # the options, recorded by stage
  # COLMAP's pixel thresholds scaled to the 128 px frames (128 / 640 of the defaults)
  assert saved["params"]["threshold_scale"] == "auto"
  assert saved["params"]["mapper_options"]["mapper.abs_pose_max_error"] == pytest.approx(
    12.0 * 128 / 640
  )
  assert saved["params"]["verification_options"]["ransac.max_error"] == pytest.approx(
    4.0 * 128 / 640
  )
  overlay = cv2.imread(str(out / "reprojection.png"))
  assert overlay is not None and overlay.shape[0] >= 96
  top = cv2.imread(st["trajectory"])  # the camera path drawn in red through every centre
  rec = pycolmap.Reconstruction(out / "sparse")
  images = sorted((rec.image(i) for i in rec.reg_image_ids()), key=lambda im: im.name)
  centres = np.array([im.cam_from_world().inverse().translation for im in images])
  xyz = np.array([p.xyz for p in rec.points3D.values()])
  to_px, _ = sfm.evaluate._view_transform(xyz, centres, (800, 600))
  assert top.shape == (600, 800, 3)
  for x, y in np.rint(to_px(centres)).astype(int):
    b, g, r = top[y, x]
    assert r > 200 and g < 80 and b < 80, (x, y, top[y, x])
  print(f"oracle dense run: {st['_wall']:.1f}s, timings {st['timings']}")


def test_rerun_skips_finished_stages(oracle_run, toy_seq, monkeypatch):
  out, st = oracle_run
  files = [
    "keypoints.h5",
    "pairs.txt",
    "dense_matches.h5",
    "database.db",
    "features.h5",
    "matches.h5",
    "database.db.verified",
    "mapping.done",
  ]
  mtimes = {f: (out / f).stat().st_mtime_ns for f in files}

  def boom(*a, **k):
    raise AssertionError("stage was re-run")

  monkeypatch.setattr(sfm.mapping, "MAP_TARGET", "crash_helpers:stage_was_rerun")
  monkeypatch.setattr(pycolmap, "geometric_verification", boom)
  monkeypatch.setattr(kp_mod, "detect_dog", boom)
  st2 = sfm.run_sfm(
    toy_seq,
    out,
    method="dense",
    conf=ORACLE_CONF,
    describe_fn=boom,
    match_fn=boom,
    descriptor_tag="oracle",
  )
  assert {f: (out / f).stat().st_mtime_ns for f in files} == mtimes
  assert st2["registered"] == st["registered"] and st2["points"] == st["points"]


def test_changed_parameters_recompute(tmp_path):
  names = [f"{i:08d}.png" for i in range(6)]
  p = sfm.make_pairs(names, tmp_path / "pairs.txt", PairConf(window=2))
  assert len(sfm.pairs.read_pairs(p, names)) == 5 + 4
  sfm.make_pairs(names, tmp_path / "pairs.txt", PairConf(window=1))
  assert sfm.pairs.read_pairs(p, names) == [(i, i + 1) for i in range(5)]


# ----------------------------------------------------------------------------- keypoints


def test_dog_paper_parameters():
  s = sfm.keypoints.opencv_sift(**sfm.keypoints.DOG_PARAMS)
  assert s.getNOctaveLayers() == 8
  assert s.getContrastThreshold() == pytest.approx(5e-5 * 8)  # OpenCV divides by the layers
  assert s.getEdgeThreshold() == 100 and s.getSigma() == pytest.approx(1.1)


def test_dog_dedup_and_mask(toy_seq):
  img = load_image(toy_seq, "00000000.png")
  mask = load_mask(toy_seq, img.shape[:2], margin=3)
  assert mask.sum() < load_mask(toy_seq, img.shape[:2]).sum() < mask.size  # circular FOV, eroded
  raw = sfm.keypoints.opencv_sift().detect(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), None)
  raw_pts = np.array([k.pt for k in raw], np.float32)
  n_unique = len(np.unique(raw_pts, axis=0))
  assert n_unique < 0.95 * len(raw_pts)  # OpenCV repeats locations (one per orientation)
  feats = sfm.keypoints.detect_dog(img, mask)
  pts = feats["keypoints"]
  assert len(pts) > 200
  assert len(np.unique(pts, axis=0)) == len(pts)
  ix, iy = np.rint(pts).astype(int).T
  assert mask[iy, ix].all()
  assert len(pts) <= n_unique
  grid = sfm.keypoints.grid_keypoints(mask, step=4)
  gx, gy = grid.astype(int).T
  assert mask[gy, gx].all() and np.all(gx % 4 == 2) and np.all(gy % 4 == 2)


def test_keypoint_file_layout(oracle_run):
  out, _ = oracle_run
  with h5py.File(out / "keypoints.h5", "r") as f:
    assert f.attrs[sfm.common.FORMAT_KEY] == sfm.common.FORMAT_VERSION
    g = f["00000000.png"]
    assert g["keypoints"].shape[1] == 2 and g["keypoints"].dtype == np.float32
    assert len(g["keypoints"]) <= 800


# ----------------------------------------------------------------------------- database / tracks


def test_quantised_keypoints_chain_tracks(toy_seq, tmp_path):
  """With consecutive pairs only, tracks longer than 2 views need merged (de-duplicated) keypoints."""
  names = list_images(toy_seq)
  kp = sfm.extract_keypoints(
    toy_seq, tmp_path / "kp.h5", KeypointConf(method="dog", max_keypoints=600)
  )
  pairs = sfm.make_pairs(names, tmp_path / "pairs.txt", PairConf(window=1))
  raw = sfm.match_dense(
    toy_seq,
    kp,
    pairs,
    tmp_path / "raw.h5",
    describe_fn=oracle_describe_fn(toy_seq),
    match_fn=numpy_dense_match,
    descriptor_tag="oracle",
  )
  db_q = sfm.build_database(
    toy_seq, kp, raw, tmp_path / "q" / "database.db", conf=DatabaseConf(quantize=True)
  )
  db_f = sfm.build_database(
    toy_seq, kp, raw, tmp_path / "f" / "database.db", conf=DatabaseConf(merge=False)
  )
  spans_q, spans_f = _tracks_from_db(db_q), _tracks_from_db(db_f)
  assert max(spans_f) == 2  # without de-duplication a track is one pair's match
  assert max(spans_q) >= 4 and sum(s > 2 for s in spans_q) > 50
  with h5py.File(tmp_path / "q" / "features.h5", "r") as f:
    for n in names:
      k = f[n]["keypoints"][()]
      assert np.all(k == np.rint(k)) and len(np.unique(k, axis=0)) == len(k)


def test_merge_points_and_one_to_one():
  a = np.array([[1.2, 2.9], [5.0, 5.0]])
  b = np.array([[1.0, 3.0], [7.4, 0.2], [5.4, 4.6]])
  kps, (ia, ib) = sfm.database.merge_points([a, b], (10, 10), quantize=True)
  assert kps.tolist() == [[7, 0], [1, 3], [5, 5]]
  assert ia.tolist() == [1, 2] and ib.tolist() == [1, 0, 2]
  i0 = np.array([0, 1, 2, 3, 3])
  i1 = np.array([5, 5, 6, 7, 8])
  sc = np.array([0.5, 0.9, 0.1, 0.3, 0.4])
  keep = sfm.database.one_to_one(i0, i1, sc)
  assert keep.tolist() == [
    1,
    2,
    4,
  ]  # many-to-one on 5 -> best (idx 1); one-to-many on 3 -> best (4)


def test_database_many_to_one_removed(oracle_run):
  out, _ = oracle_run
  db = sfm.database.open_database(out / "database.db")
  try:
    ids = [im.image_id for im in db.read_all_images()]
    checked = 0
    for a in ids:
      for b in ids:
        if a < b and db.exists_matches(a, b):
          m = db.read_matches(a, b)
          assert len(np.unique(m[:, 0])) == len(m) and len(np.unique(m[:, 1])) == len(m)
          checked += 1
    assert checked == 28
  finally:
    db.close()
  meta = json.loads((out / "database.db.meta.json").read_text())
  assert meta["many_to_one_removed"] > 0


def test_hloc_layout(oracle_run):
  out, _ = oracle_run
  names = [f"{i:08d}.png" for i in range(8)]
  with h5py.File(out / "features.h5", "r") as ff, h5py.File(out / "matches.h5", "r") as mf:
    assert ff.attrs[sfm.common.FORMAT_KEY] == sfm.common.FORMAT_VERSION
    assert mf.attrs[sfm.common.FORMAT_KEY] == sfm.common.FORMAT_VERSION
    kps = {}
    for n in names:
      k = ff[n]["keypoints"]
      assert k.dtype == np.float32 and k.ndim == 2 and k.shape[1] == 2
      kps[n] = k[()]
    m = mf[f"{names[0]}/{names[3]}"]
    m0, s0 = m["matches0"][()], m["matching_scores0"][()]
    assert m0.shape == (len(kps[names[0]]),) and np.issubdtype(m0.dtype, np.integer)
    assert s0.shape == m0.shape and np.issubdtype(s0.dtype, np.floating)
    assert (m0 == -1).any() and (m0 >= 0).any() and m0.max() < len(kps[names[3]])
  db = sfm.database.open_database(out / "database.db")
  try:
    image = db.read_image_with_name(names[0])
    other = db.read_image_with_name(names[3])
    np.testing.assert_allclose(db.read_keypoints(image.image_id)[:, :2], kps[names[0]] + 0.5)
    dbm = db.read_matches(image.image_id, other.image_id)
    sel = np.nonzero(m0 >= 0)[0]
    assert sorted(map(tuple, dbm.tolist())) == sorted(zip(sel.tolist(), m0[sel].tolist()))
  finally:
    db.close()


# ----------------------------------------------------------------------------- errors


def test_corrupt_database_error_names_file(tmp_path):
  bad = tmp_path / "database.db"
  bad.write_bytes(b"this is not sqlite" * 10)
  with pytest.raises(SequenceError, match="database.db"):
    sfm.verify_database(bad)
  with pytest.raises(SequenceError, match="corrupt"):
    sfm.run_mapping(bad, tmp_path, tmp_path / "out")
  with pytest.raises(SequenceError, match="does not exist"):
    sfm.database.open_database(tmp_path / "missing.db")


def test_missing_frames_error_names_input(toy_seq, tmp_path):
  seq = tmp_path / "seq"
  shutil.copytree(toy_seq, seq)
  (seq / "images" / "00000003.png").unlink()
  with pytest.raises(SequenceError, match=r"00000003\.png") as err:
    list_images(seq)
  assert str(seq / "images") in str(err.value)
  with pytest.raises(SequenceError, match=r"00000003\.png"):
    sfm.run_sfm(seq, tmp_path / "out", method="sift")
  # accepting gaps still catches frames that ground_truth.npz lists
  with pytest.raises(SequenceError, match="ground_truth.npz"):
    list_images(seq, allow_gaps=True)
  (seq / "images" / "00000002.png").write_bytes(b"garbage")
  with pytest.raises(SequenceError, match=r"00000002\.png"):
    load_image(seq, "00000002.png")
  with pytest.raises(SequenceError, match="no images"):
    list_images(tmp_path / "nowhere")


# ----------------------------------------------------------------------------- matching pieces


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


# ----------------------------------------------------------------------------- baselines


def test_sift_baseline_registers(toy_seq, tmp_path):
  st = sfm.run_sfm(toy_seq, tmp_path / "sift", "sift", SfMConf(num_threads=THREADS), export=False)
  assert st["registered"] == 8 and st["points"] > 300
  assert st["rotation_error_deg_rotation_aligned"] < 1.0


def test_a_new_video_without_reconstruction_or_ground_truth(toy_seq, tmp_path):
  """A folder of frames only (a new video: no sparse/, no ground_truth.npz): the intrinsics
  are estimated, every frame registers, and no pose error is reported."""
  video = tmp_path / "video"
  shutil.copytree(os.path.join(toy_seq, "images"), video / "images")
  st = sfm.run_sfm(video, tmp_path / "out", "sift", SfMConf(num_threads=THREADS), export=False)
  assert st["registered"] == 8 and st["points"] > 300
  assert st.get("rotation_error_deg") is None and st.get("translation_error") is None


def test_colmap_sift_baseline_registers(toy_seq, tmp_path):
  st = sfm.run_sfm(
    toy_seq, tmp_path / "colmap", "colmap_sift", SfMConf(num_threads=THREADS), export=False
  )
  assert st["database"]["keypoints"] > 0
  assert st["registered"] >= 6 and st["points"] > 50


def test_mutual_nn_matches_a_brute_force_reference_with_ties():
  from ddl_jax.sfm.sift import _argmax_columns, mutual_nn

  rng = np.random.default_rng(3)
  d0 = rng.standard_normal((300, 16)).astype(np.float32)
  d1 = rng.standard_normal((280, 16)).astype(np.float32)
  d0[40] = d0[3]  # tied rows: a column's maximum twice, the first row wins
  d1[17] = d1[5]  # tied columns
  d1[100] = d0[7]  # an exact pair
  d1[50] = d0[3]  # column 50's maximum: rows 3 and 40
  d0[60] = d1[5]  # row 60's maximum: columns 5 and 17
  d0 /= np.linalg.norm(d0, axis=1, keepdims=True)
  d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
  sim = d0 @ d1.T
  ref01 = np.array([int(np.flatnonzero(r == r.max())[0]) for r in sim])
  ref10 = np.array([int(np.flatnonzero(c == c.max())[0]) for c in sim.T])
  assert ref10[50] == 3 and ref01[60] == 5
  np.testing.assert_array_equal(_argmax_columns(sim), ref10)
  mutual = [(i, ref01[i]) for i in range(len(d0)) if ref10[ref01[i]] == i]
  i0, i1, sc = mutual_nn(d0, d1)
  assert list(zip(i0.tolist(), i1.tolist())) == mutual and (7, 100) in mutual
  np.testing.assert_allclose(sc, sim[i0, i1])
  bad = sim.copy()
  bad[:, 9] = np.nan  # a NaN column falls back to numpy's rule
  np.testing.assert_array_equal(_argmax_columns(bad), np.argmax(bad, axis=0))


def test_dense_sift_descriptors():
  rng = np.random.default_rng(0)
  tex = cv2.GaussianBlur(rng.standard_normal((256, 330)).astype(np.float32), (0, 0), 2.0)
  tex = cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
  img_a = np.repeat(tex[:, :320, None], 3, 2)
  img_b = np.repeat(tex[:, 3:323, None], 3, 2)  # b(x) = a(x + 3)
  da = describers.dense_sift_descriptors(img_a)
  db = describers.dense_sift_descriptors(img_b)
  assert da.shape == (256, 320, 128) and da.dtype == np.float32
  np.testing.assert_allclose(np.linalg.norm(da, axis=-1), 1.0, atol=1e-4)
  pts = sfm.keypoints.grid_keypoints(np.pad(np.ones((216, 280), bool), 20), 10).astype(np.int32)
  res = numpy_dense_match(da, db, pts)
  ok = res["valid"] & np.all(res["points_b"] == pts - np.array([3, 0]), axis=1)
  assert ok.mean() > 0.8
  coarse = describers.dense_sift_descriptors(img_a, step=4)
  assert coarse.shape == (256, 320, 128)
  np.testing.assert_allclose(np.linalg.norm(coarse, axis=-1), 1.0, atol=1e-4)


# ----------------------------------------------------------------------------- evaluation


def test_umeyama_and_pose_errors(toy_seq):
  rng = np.random.default_rng(1)
  src = rng.standard_normal((10, 3))
  rot = cv2.Rodrigues(np.array([0.3, -0.2, 0.5]))[0]
  dst = 2.5 * src @ rot.T + np.array([1.0, -2.0, 0.5])
  s, r, t = sfm.evaluate.umeyama(src, dst)
  assert s == pytest.approx(2.5) and np.allclose(r, rot) and np.allclose(t, [1.0, -2.0, 0.5])
  gt = load_ground_truth(toy_seq)
  # a similarity-transformed copy of the ground truth has zero error
  est = {}
  for n, p in zip(gt["names"], gt["cam_from_world"]):
    # world' = s R world + t  =>  cam_from_world' = [R_c R^T, s t_c - R_c R^T t] (up to scale)
    rc, tc = p[:, :3], p[:, 3]
    est[n] = np.concatenate(
      [rc @ rot.T, (2.5 * tc - rc @ rot.T @ np.array([1.0, -2.0, 0.5]))[:, None]], 1
    )
  e = sfm.evaluate.pose_errors(est, gt["names"], gt["cam_from_world"])
  assert e["rotation_error_deg"] < 1e-6 and e["translation_error"] < 1e-6
  assert e["alignment_scale"] == pytest.approx(1 / 2.5)
  rec = pycolmap.Reconstruction(toy_seq / "sparse" / "0")
  st = sfm.reconstruction_stats(rec, 8, gt)
  assert st["registered"] == 8 and st["rotation_error_deg"] < 1e-4
  failed = sfm.reconstruction_stats(None, 8, gt)
  assert failed["registered"] == 0 and failed["rotation_error_deg"] is None


def test_known_camera_conventions(toy_seq):
  gt = load_ground_truth(toy_seq)
  cam = sfm.common.known_camera(toy_seq, (96, 128), "ground_truth")
  assert cam.principal_point_x == pytest.approx(gt["K"][0, 2] + 0.5)
  cam2 = sfm.common.known_camera(toy_seq, (96, 128), "sparse")
  np.testing.assert_allclose(cam.params, cam2.params)


def test_run_sfm_with_model_and_variables(toy_seq, tmp_path, request):
  """The 'dense' method through ddl_jax.describe + ddl_jax.dense_match_batched (smoke test)."""
  try:
    model, variables = request.getfixturevalue("tiny_model")
  except pytest.FixtureLookupError:
    pytest.skip("no tiny_model fixture")
  st = sfm.run_sfm(
    toy_seq,
    tmp_path / "model",
    method="dense",
    conf=SfMConf.from_flat(dict(keypoints="grid", grid_step=8, window=2, num_threads=THREADS)),
    describe_fn=describers.model_describe_fn(model, variables),
    export=False,
    descriptor_tag="tiny-random",
  )
  assert st["total"] == 8 and st["database"]["matched_pairs"] > 0
  with h5py.File(tmp_path / "model" / "dense_matches.h5", "r") as f:
    assert f.attrs["described_frames"] == 8  # each frame described once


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
  assert max(_tracks_from_db(db)) >= 4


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


def test_pixel_thresholds_scale_colmaps_defaults():
  ver, mapping = sfm.mapping.pixel_thresholds((1080, 1920))
  tv, inc = pycolmap.TwoViewGeometryOptions(), pycolmap.IncrementalPipelineOptions()

  def get(obj, key):
    for part in key.split("."):
      obj = getattr(obj, part)
    return obj

  for key, value in ver.items():  # from 640 px up: COLMAP's own defaults
    assert value == pytest.approx(get(tv, key))
  for key, value in mapping.items():
    assert value == pytest.approx(get(inc, key))
  ver, mapping = sfm.mapping.pixel_thresholds((128, 160))
  assert ver == {"ransac.max_error": pytest.approx(get(tv, "ransac.max_error") / 4)}
  assert mapping["mapper.abs_pose_max_error"] == pytest.approx(
    get(inc, "mapper.abs_pose_max_error") / 4
  )
  assert sfm.mapping.pixel_thresholds((128, 160), "colmap") == ({}, {})
  assert sfm.mapping.pixel_thresholds((128, 160), 0.5)[0]["ransac.max_error"] == pytest.approx(
    get(tv, "ransac.max_error") / 2
  )
  with pytest.raises(ValueError, match="scale"):
    sfm.mapping.pixel_thresholds((128, 160), -1)
  # every override names a real option
  sfm.mapping.mapper_options(overrides=mapping)
  colmap_child.two_view_options(overrides=ver)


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


def test_global_pixel_thresholds_are_glomaps_defaults_scaled():
  glob = pycolmap.GlobalPipelineOptions()

  def get(obj, key):
    for part in key.split("."):
      obj = getattr(obj, part)
    return obj

  ver, mapping = sfm.mapping.pixel_thresholds((1080, 1920), mapper="global")
  assert (
    ver == sfm.mapping.pixel_thresholds((1080, 1920))[0]
  )  # verification does not depend on the mapper
  assert mapping and all(value == pytest.approx(get(glob, key)) for key, value in mapping.items())
  _, small = sfm.mapping.pixel_thresholds((128, 160), mapper="global")
  assert small["mapper.retriangulation.merge_max_reproj_error"] == pytest.approx(
    get(glob, "mapper.retriangulation.merge_max_reproj_error") / 4
  )
  opts = sfm.mapping.global_mapper_options(
    seed=3, num_threads=2, fix_intrinsics=True, overrides=small
  )
  assert opts.mapper.retriangulation.complete_max_reproj_error == pytest.approx(
    get(glob, "mapper.retriangulation.complete_max_reproj_error") / 4
  )
  assert not opts.mapper.bundle_adjustment.refine_focal_length and opts.mapper.random_seed == 3
  assert not opts.mapper.global_positioning.use_gpu
  with pytest.raises(ValueError, match="no option"):
    sfm.mapping.global_mapper_options(
      overrides={"mapper.init_max_error": 1.0}
    )  # an incremental-only key
  with pytest.raises(ValueError, match="mapper"):
    sfm.mapping.pixel_thresholds((128, 160), mapper="hierarchical")


def test_global_mapper_reuses_matches_and_recovers_poses(
  oracle_run, toy_seq, tmp_path, monkeypatch
):
  src, st = oracle_run
  out = tmp_path / "out"
  shutil.copytree(src, out)

  def boom(*a, **k):
    raise AssertionError("stage was re-run")

  monkeypatch.setattr(pycolmap, "geometric_verification", boom)
  monkeypatch.setattr(kp_mod, "detect_dog", boom)
  kw = dict(method="dense", descriptor_tag="oracle", describe_fn=boom, match_fn=boom)
  glob = ORACLE_CONF.replace(mapping=dict(mapper="global"))
  with pytest.raises(ValueError, match="mapper"):
    sfm.run_sfm(toy_seq, out, conf=ORACLE_CONF.replace(mapping=dict(mapper="glomap")), **kw)
  # only the mapping stage reruns (matching, database and verification are stamped on disk)
  g = sfm.run_sfm(toy_seq, out, conf=glob, **kw)
  assert g["registered"] == g["total"] == 8
  assert g["points"] > 0.5 * st["points"]
  assert g["rotation_error_deg_rotation_aligned"] < 0.5
  assert g["translation_error_relative"] < 0.02
  saved = json.loads((out / "stats.json").read_text())
  assert saved["params"]["mapper"] == "global"
  assert saved["params"]["mapper_options"][
    "mapper.retriangulation.merge_max_reproj_error"
  ] == pytest.approx(15.0 * 128 / 640)
  done = (out / "mapping.done").stat().st_mtime_ns
  g2 = sfm.run_sfm(toy_seq, out, conf=glob, **kw)  # skipped
  assert (out / "mapping.done").stat().st_mtime_ns == done and g2["points"] == g["points"]
  monkeypatch.undo()
  inc = sfm.run_sfm(toy_seq, out, conf=ORACLE_CONF, **kw)  # back to incremental: remaps
  assert (out / "mapping.done").stat().st_mtime_ns != done
  # COLMAP's mapper runs on THREADS threads, so the point count may differ by a few tracks
  assert inc["registered"] == 8 and inc["points"] == pytest.approx(st["points"], rel=0.05)
  assert inc["rotation_error_deg_rotation_aligned"] < 0.5


def test_mapper_is_retried_with_the_next_seed_only_when_it_makes_no_model(
  oracle_run, toy_seq, tmp_path, monkeypatch
):
  """No model at seed s -> rerun at s+1, ... (at most `mapping_retries` times); the first model is kept."""
  src, st = oracle_run
  assert (
    st["mapping_attempts"] == 1 and st["mapping_seed"] == 0
  )  # a model at the first seed: no retry
  calls = script_mapper(monkeypatch, tmp_path, fail_first=1)
  kw = _oracle_kw(toy_seq)

  def conf(seed, retries, **mapping):
    return ORACLE_CONF.replace(seed=seed, mapping=dict(retries=retries, **mapping))

  out = tmp_path / "out"
  shutil.copytree(src, out)
  r = sfm.run_sfm(toy_seq, out, conf=conf(3, 2), **kw)
  assert [c[:2] for c in calls(clear=True, fail_first=99)] == [[3, 3], [4, 4]]
  assert r["registered"] == 8 and r["mapping_seed"] == 4 and r["mapping_attempts"] == 2
  info = sfm.mapping.mapping_info(out)
  assert info["seed_used"] == 4 and info["attempts"] == 2 and info["registered"] == 8
  assert "crashes" not in info
  assert json.loads((out / "stats.json").read_text())["params"]["mapping_retries"] == 2

  # never a model: seeds 3, 4, 5, then no model (and no stale sparse/ left behind)
  r = sfm.run_sfm(
    toy_seq, out, conf=conf(3, 2, mapper_options={"min_model_size": 3}), overwrite=False, **kw
  )
  assert [c[0] for c in calls(clear=True)] == [3, 4, 5]
  assert r["registered"] == 0 and r["mapping_attempts"] == 3 and not (out / "sparse").exists()

  sfm.run_sfm(toy_seq, out, conf=conf(3, 0), **kw)  # retries=0: one run, as COLMAP alone
  assert [c[0] for c in calls()] == [3]
  with pytest.raises(ValueError, match="retries"):
    sfm.run_mapping(out / "database.db", toy_seq / "images", out, retries=-1)


def test_a_mapper_crash_is_an_attempt_without_a_model(oracle_run, toy_seq, tmp_path, monkeypatch):
  """The mapper runs in a child process: a crash (here SIGABRT, as a failed COLMAP check) is
  retried with the next seed like an attempt without a model and recorded in the stamp; a
  crash in every attempt is a SequenceError naming the database, with no model left."""
  src, _ = oracle_run
  out = tmp_path / "out"
  shutil.copytree(src, out)
  db, images = out / "database.db", toy_seq / "images"
  calls = script_mapper(monkeypatch, tmp_path, crash_first=1)
  kw = _oracle_kw(toy_seq)
  st = sfm.run_sfm(toy_seq, out, conf=ORACLE_CONF.replace(seed=3, mapping=dict(retries=1)), **kw)
  info = sfm.mapping.mapping_info(out)
  assert [c[0] for c in calls(clear=True, crash_first=99)] == [3, 4]
  assert info["crashes"] == ["SIGABRT"] and info["seed_used"] == 4 and info["registered"] == 8
  assert st["mapping_crashes"] == ["SIGABRT"] and st["registered"] == 8
  assert (out / "sparse").is_dir()
  with pytest.raises(SequenceError, match=r"mapper crashed \(SIGABRT\) on .*database.db"):
    sfm.run_mapping(db, images, out, seed=3, retries=1, overwrite=True, progress=False)
  assert len(calls()) == 2
  assert not any((out / d).exists() for d in ("sparse", "models", "models.attempt", "mapping.done"))


def test_mapper_is_retried_when_its_model_registers_too_few_images(
  oracle_run, toy_seq, tmp_path, monkeypatch
):
  """A model of fewer than `retry_below` of the images counts as a failed attempt: the mapper
  runs again (next seed, relaxed initial pair), and the best attempt is kept."""
  src, _ = oracle_run
  names = sorted(p.name for p in (toy_seq / "images").iterdir())
  calls = script_mapper(monkeypatch, tmp_path, names=names)
  kw = _oracle_kw(toy_seq)
  out = tmp_path / "out"
  shutil.copytree(src, out)

  def run(limit_list, **mapping):  # attempt k maps only the first limits[k] images
    calls(clear=True, limits=limit_list)
    (out / "mapping.done").unlink(missing_ok=True)  # map again, whatever the stamp
    conf = ORACLE_CONF.replace(seed=3, mapping=dict(retries=2, **mapping))
    return sfm.run_sfm(toy_seq, out, conf=conf, **kw)

  def seeds():
    return [c[0] for c in calls()]

  r = run([3])  # 3 of 8 < half: retried, and the second attempt maps them all
  assert seeds() == [3, 4] and r["registered"] == 8
  assert r["mapping_seed"] == 4 and r["mapping_attempts"] == 2
  assert r["mapping_init"]["mapper.init_min_tri_angle"] == 8.0
  r = run([2, 3, 2])  # never enough: every attempt runs, the best (the one with 3) is kept
  assert seeds() == [3, 4, 5] and r["registered"] == 3
  assert r["mapping_seed"] == 4 and r["mapping_attempts"] == 3
  assert not (out / "models.attempt").exists()
  assert sum(1 for _ in (out / "models").iterdir()) == 1  # the kept attempt's models only
  r = run([3], retry_below=0.0)  # any model will do: COLMAP's first answer
  assert seeds() == [3] and r["registered"] == 3 and r["mapping_attempts"] == 1
  with pytest.raises(ConfigError, match="retry_below"):
    MappingConf(retry_below=1.5)


def test_a_short_last_pair_batch_is_padded_to_the_next_power_of_two():
  from ddl_jax.sfm.dense import batch_bucket

  assert [batch_bucket(n, 4) for n in (1, 2, 3, 4)] == [1, 2, 4, 4]
  assert [batch_bucket(n, 6) for n in range(1, 7)] == [1, 2, 4, 4, 6, 6]
  assert batch_bucket(3, 3) == 3 and batch_bucket(1, 1) == 1
  for bad in (0, 5):
    with pytest.raises(ValueError, match="batch"):
      batch_bucket(bad, 4)


def test_colmap_output_goes_to_the_log_unless_verbose(oracle_run, toy_seq, tmp_path, capfd):
  """COLMAP's own (glog) lines land in OUT/colmap.log, not on the terminal; verbose shows them."""
  src, _ = oracle_run
  out = tmp_path / "out"
  shutil.copytree(src, out)
  db, images = out / "database.db", toy_seq / "images"
  log = out / "colmap.log"
  before = log.read_text() if log.exists() else ""
  capfd.readouterr()
  sfm.run_mapping(db, images, out, num_threads=THREADS, overwrite=True)
  quiet = capfd.readouterr()
  added = log.read_text()[len(before) :]
  assert "--- incremental mapping, seed 0" in added
  assert any(line[:1] in "IWE" and ".cc:" in line for line in added.splitlines())
  assert ".cc:" not in quiet.err + quiet.out
  size = log.stat().st_size
  sfm.run_mapping(db, images, out, num_threads=THREADS, overwrite=True, verbose=True)
  loud = capfd.readouterr()
  assert ".cc:" in loud.err and log.stat().st_size == size


def test_mapper_progress_counts_the_images_of_the_model_being_built():
  """The bar shows the current model's registered images: never above the frame count, and a
  second model (after one was given up) starts again at its initial pair."""
  import io

  from tqdm import tqdm

  from ddl_jax.sfm.mapping import _ModelProgress

  bar = tqdm(total=15, file=io.StringIO(), disable=False)
  shown = _ModelProgress(bar)
  shown.initial_pair()
  for _ in range(9):
    shown.next_image()
  assert bar.n == 11
  shown.initial_pair()  # the first model was discarded: a new one starts
  for _ in range(20):
    shown.next_image()
  assert bar.n == 15 and shown.models == 2
  bar.close()


def test_confs_are_frozen_replaceable_and_checked():
  from ddl_jax import ops
  from ddl_jax.sfm import conf as conf_module

  assert conf_module.PRECISIONS == ops.PRECISIONS  # one list, kept importable without jax
  assert SfMConf.from_flat({"matcher": "exhaustive"}).matching.matcher == "exhaustive"
  conf = SfMConf.named("video")
  assert conf == sfm.CONFS["video"] and conf.keypoints.method == "grid"
  assert (conf.pairs.window, conf.pairs.bidirectional, conf.keypoints.grid_step) == (10, True, 2)
  assert conf.matching.window_falloff == 0.6 and SfMConf.paper().matching.window_falloff == 0
  sift = SfMConf.named("video", "sift")
  assert sift.pairs.window == 4 and sift.keypoints.method == "dog" and not sift.pairs.bidirectional
  assert SfMConf.named("paper") == SfMConf.paper() and SfMConf.paper().pairs.window == 30
  with pytest.raises(dataclasses.FrozenInstanceError):
    conf.seed = 1
  c2 = conf.replace(seed=3, pairs=dict(window=5))
  assert c2.seed == 3 and c2.pairs == PairConf(window=5, bidirectional=True)
  assert SfMConf.from_flat({"window": 5, "bidirectional": True, "keypoints": "grid"}) == (
    SfMConf(keypoints=KeypointConf(method="grid"), pairs=PairConf(5, True))
  )
  assert SfMConf.from_flat(conf.flat()) == conf
  assert SfMConf(**conf.to_dict()) == conf  # the stats.json record rebuilds it
  for bad, match in (
    (dict(window=0), "pairs.window"),
    (dict(keypoints="sift"), "keypoints.method"),
    (dict(mapper="glomap"), "mapper"),
    (dict(windw=3), "unknown SfM option"),
    (dict(matcher="approximate"), "matching.matcher"),
    (dict(precision="float16"), "matching.precision"),
  ):
    with pytest.raises(ConfigError, match=match):
      SfMConf.from_flat(bad)
  with pytest.raises(ConfigError, match="SfM conf 'fast'"):
    SfMConf.named("fast")
