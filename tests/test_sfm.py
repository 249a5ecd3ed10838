"""`ddl_jax.sfm` end to end (the oracle run), keypoints, the database, errors, confs."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil

import cv2
import h5py
import numpy as np
import pycolmap
import pytest
from sfm_oracle import ORACLE_CONF, tracks_from_db
from sfm_toy import numpy_dense_match, oracle_describe_fn

from ddl_jax import sfm
from ddl_jax.errors import ConfigError, SequenceError
from ddl_jax.sequences import list_images, load_image, load_mask
from ddl_jax.sfm import DatabaseConf, KeypointConf, PairConf, SfMConf
from ddl_jax.sfm import keypoints as kp_mod

os.environ.setdefault("DDL_SFM_NO_PROGRESS", "1")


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
  spans_q, spans_f = tracks_from_db(db_q), tracks_from_db(db_f)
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


@pytest.mark.parametrize("defect", ["corrupt", "resized"])
def test_a_bad_frame_stops_run_sfm_before_it_writes(toy_seq, tmp_path, defect):
  import cv2

  seq = tmp_path / "seq"
  shutil.copytree(toy_seq, seq)
  last = seq / "images" / "00000007.png"  # the last frame: no stage reads it first
  if defect == "corrupt":
    last.write_bytes(b"garbage")
  else:
    cv2.imwrite(str(last), np.zeros((48, 64, 3), np.uint8))
  out = tmp_path / "out"
  with pytest.raises(SequenceError, match=r"00000007\.png") as err:
    sfm.run_sfm(seq, out, method="sift")
  assert ("corrupt" if defect == "corrupt" else "64x48 pixels") in str(err.value)
  assert not out.exists()  # nothing half-written


def test_confs_are_frozen_replaceable_and_checked():
  from ddl_jax import ops
  from ddl_jax.sfm import conf as conf_module

  assert conf_module.PRECISIONS == ops.PRECISIONS  # one list, kept importable without jax
  assert SfMConf.from_flat({"matcher": "exhaustive"}).matching.matcher == "exhaustive"
  conf = SfMConf.named("video")
  assert conf == sfm.CONFS["video"] and conf.keypoints.method == "grid"
  assert (conf.pairs.window, conf.pairs.bidirectional, conf.keypoints.grid_step) == (19, True, 2)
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


def test_rotation_angle_matches_axis_angle_at_every_size():
  """`rotation_angle_deg` against the angle a rotation was built from (OpenCV's Rodrigues),
  including exactly 0, tiny angles (where arccos of the trace loses them) and 180 deg."""
  from ddl_jax.sfm.evaluate import rotation_angle_deg

  rng = np.random.default_rng(0)
  angles = np.array([0.0, 1e-7, 1e-3, 0.5, 30.0, 90.0, 150.0, 179.999, 180.0])
  axes = rng.normal(size=(len(angles), 3))
  axes /= np.linalg.norm(axes, axis=1, keepdims=True)
  rots = np.stack([cv2.Rodrigues(a * np.radians(t))[0] for a, t in zip(axes, angles)])
  np.testing.assert_allclose(rotation_angle_deg(rots), angles, rtol=1e-9, atol=1e-9)
  assert rotation_angle_deg(np.eye(3)) == 0.0
