"""The keypoint-adjustment stage of the SfM pipeline (`ddl_jax.sfm.refine_stage`) on a tiny
known scene: refined keypoints into the database, closer to the true epipolar geometry, reruns
skip, options and errors."""

from __future__ import annotations

import argparse
import json
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pycolmap
import pytest
from crash_helpers import script_mapper
from sfm_toy import numpy_dense_match, oracle_describe_fn, write_toy_sequence

from ddl_jax import reconstruct, sfm
from ddl_jax.errors import ConfigError, SequenceError
from ddl_jax.evaluation.sfm import method_conf, sfm_options
from ddl_jax.sequences import list_images
from ddl_jax.sfm import KeypointConf, PairConf, SfMConf
from ddl_jax.sfm.database import database_summary
from ddl_jax.sfm.refine import RefineConf
from ddl_jax.sfm.refine_stage import refine_matches, refined_database

os.environ.setdefault("DDL_SFM_NO_PROGRESS", "1")
REFINE = RefineConf(enabled=True, max_shift=1.5, chunk_nodes=512, chunk_edges=1024)


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
  """5 frames, 64x80, textured box interior with known poses and K."""
  return write_toy_sequence(
    tmp_path_factory.mktemp("toy") / "seq", seed=1, frames=5, height=64, width=80, focal=60.0
  )


@pytest.fixture(scope="module")
def stages(seq, tmp_path_factory):
  """Keypoints (grid), pairs (window 2), oracle dense matches, refined keypoints, database."""
  out = tmp_path_factory.mktemp("stages")
  names = list_images(seq)
  kp = sfm.extract_keypoints(seq, out / "kp.h5", KeypointConf(method="grid", grid_step=3))
  pairs = sfm.make_pairs(names, out / "pairs.txt", PairConf(window=2))
  describe = oracle_describe_fn(seq)
  kw = dict(describe_fn=describe, match_fn=numpy_dense_match, descriptor_tag="oracle")
  raw = sfm.match_dense(seq, kp, pairs, out / "raw.h5", **kw)
  refined = refine_matches(seq, kp, raw, out / "refined.h5", describe, REFINE, descriptor_tag="o")
  db = sfm.build_database(seq, kp, raw, out / "database.db", refined_path=refined)
  db0 = sfm.build_database(seq, kp, raw, out / "int" / "database.db")
  return names, db, db0, refined


def _db_keypoints(db_path):
  db = pycolmap.Database.open(db_path)
  try:
    ims = {im.name: im.image_id for im in db.read_all_images()}
    kps = {n: db.read_keypoints(i)[:, :2] - 0.5 for n, i in ims.items()}  # ours: + 0.5 off
    matches = {}
    for a in ims:
      for b in ims:
        if ims[a] < ims[b] and db.exists_matches(ims[a], ims[b]):
          matches[(a, b)] = db.read_matches(ims[a], ims[b])
  finally:
    db.close()
  return kps, matches


def _sampson(seq, names, a, b, pa, pb):
  """Sampson distances (px) of matches pa (M, 2) in a, pb (M, 2) in b to the true geometry."""
  gt = np.load(os.path.join(seq, "ground_truth.npz"))
  ia, ib = names.index(a), names.index(b)
  pa_, pb_ = gt["cam_from_world"][ia], gt["cam_from_world"][ib]
  rel = pb_[:, :3] @ pa_[:, :3].T
  t = pb_[:, 3] - rel @ pa_[:, 3]
  tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
  k_inv = np.linalg.inv(gt["K"])
  f = k_inv.T @ tx @ rel @ k_inv
  xa = np.c_[pa, np.ones(len(pa))]
  xb = np.c_[pb, np.ones(len(pb))]
  fa, fb = xa @ f.T, xb @ f
  num = np.sum(xb * fa, 1) ** 2
  return np.sqrt(num / (fa[:, 0] ** 2 + fa[:, 1] ** 2 + fb[:, 0] ** 2 + fb[:, 1] ** 2))


def test_refined_keypoints_go_into_the_database_and_fit_the_true_geometry(seq, stages):
  names, db, db0, refined = stages
  kps, matches = _db_keypoints(db)
  kps0, matches0 = _db_keypoints(db0)
  assert matches.keys() == matches0.keys() and len(matches) >= 5
  moved = []
  for n in names:
    assert kps[n].shape == kps0[n].shape
    np.testing.assert_array_equal(kps0[n], np.rint(kps0[n]))  # the integer keypoints
    d = np.linalg.norm(kps[n] - kps0[n], axis=1)
    assert d.max() <= REFINE.max_shift + 1e-4
    moved.append(d)
  moved = np.concatenate(moved)
  assert (moved > 0.05).mean() > 0.3  # most matched keypoints left their pixel centre
  with h5py.File(refined, "r") as f:
    np.testing.assert_allclose(f[names[1]]["refined"][()], kps[names[1]], atol=1e-4)
  err0, err1 = [], []
  for (a, b), m in matches.items():
    np.testing.assert_array_equal(m, matches0[(a, b)])  # the same matches
    err0.append(_sampson(seq, names, a, b, kps0[a][m[:, 0]], kps0[b][m[:, 1]]))
    err1.append(_sampson(seq, names, a, b, kps[a][m[:, 0]], kps[b][m[:, 1]]))
  err0, err1 = np.concatenate(err0), np.concatenate(err1)
  assert len(err0) > 500
  assert np.median(err1) < 0.5 * np.median(err0), (np.median(err0), np.median(err1))
  meta = json.loads((refined.parent / (refined.name + ".meta.json")).read_text())
  assert meta["stats"]["nodes"] > 0 and meta["stats"]["max_shift"] <= REFINE.max_shift + 1e-4


def test_run_sfm_refines_records_its_time_and_a_rerun_skips(seq, tmp_path, monkeypatch):
  conf = SfMConf(
    keypoints=KeypointConf(method="grid", grid_step=4),
    pairs=PairConf(window=2),
    refine=REFINE,
    num_threads=2,
  )
  kw = dict(method="dense", conf=conf, match_fn=numpy_dense_match, descriptor_tag="oracle")
  st = sfm.run_sfm(seq, tmp_path, describe_fn=oracle_describe_fn(seq), export=False, **kw)
  assert st["params"]["refine"] is True and "refine" in st["timings"]
  assert st["refine"]["nodes"] > 0 and st["refine"]["seconds"] > 0
  assert json.loads((tmp_path / "stats.json").read_text())["refine"] == st["refine"]
  files = ["refined_keypoints.h5", "database.db", "database_refined.db", "mapping.done"]
  mtimes = {f: (tmp_path / f).stat().st_mtime_ns for f in files}

  def boom(*a, **k):
    raise AssertionError("stage was re-run")

  monkeypatch.setattr(sfm.refine_stage, "adjust_keypoints", boom)
  st2 = sfm.run_sfm(seq, tmp_path, describe_fn=boom, export=False, **kw)
  assert {f: (tmp_path / f).stat().st_mtime_ns for f in files} == mtimes
  assert st2["points"] == st["points"]
  # other refine options: the refinement and the mapper's database are recomputed; the verified
  # database (of the unrefined keypoints) stays
  monkeypatch.undo()
  kw["conf"] = conf.replace(refine=dict(max_shift=1.0))
  sfm.run_sfm(seq, tmp_path, describe_fn=oracle_describe_fn(seq), export=False, **kw)
  new = {f: (tmp_path / f).stat().st_mtime_ns for f in files}
  assert new["refined_keypoints.h5"] > mtimes["refined_keypoints.h5"]
  assert new["database_refined.db"] > mtimes["database_refined.db"]
  assert new["database.db"] == mtimes["database.db"]
  # verify="refined": the verification sees the refined keypoints (no mapper's copy)
  kw["conf"] = conf.replace(refine=dict(verify="refined"))
  out = tmp_path / "verify_refined"
  st3 = sfm.run_sfm(seq, out, describe_fn=oracle_describe_fn(seq), export=False, **kw)
  assert st3["registered"] >= 2 and not (out / "database_refined.db").exists()
  kps, _ = _db_keypoints(out / "database.db")
  with h5py.File(out / "refined_keypoints.h5", "r") as f:
    for n, k in kps.items():
      np.testing.assert_allclose(f[n]["refined"][()], k, atol=1e-4)


def test_refined_database_keeps_the_verified_geometry_and_moves_the_keypoints(stages, tmp_path):
  names, db_refined, db0, refined = stages
  db = Path(shutil.copy(db0, tmp_path / "database.db"))
  with pytest.raises(FileNotFoundError, match="not verified"):
    refined_database(db, refined, tmp_path / "mapping.db")
  sfm.verify_database(db, num_threads=1)
  out = refined_database(db, refined, tmp_path / "mapping.db")
  kps, matches = _db_keypoints(out)
  want, matches0 = _db_keypoints(db_refined)
  assert matches.keys() == matches0.keys()
  for n in names:
    np.testing.assert_allclose(kps[n], want[n], atol=1e-4)
  assert database_summary(out)["verified_pairs"] == database_summary(db)["verified_pairs"]
  geoms = []
  for path in (db, out):
    d = pycolmap.Database.open(path)
    try:
      ims = {im.name: im.image_id for im in d.read_all_images()}
      g = d.read_two_view_geometry(ims[names[0]], ims[names[1]])
      geoms.append((int(g.config), np.asarray(g.inlier_matches).copy()))
    finally:
      d.close()
  assert geoms[0][0] == geoms[1][0] and len(geoms[0][1]) > 0
  np.testing.assert_array_equal(geoms[0][1], geoms[1][1])
  mtime = out.stat().st_mtime_ns
  assert refined_database(db, refined, out) == out and out.stat().st_mtime_ns == mtime  # skips
  # refined keypoints of other keypoints: a clear error, nothing written
  other = tmp_path / "other.h5"
  with h5py.File(refined, "r") as src, h5py.File(other, "w") as dst:
    for n in src:
      dst.create_dataset(f"{n}/keypoints", data=src[n]["keypoints"][()] + 1)
      dst.create_dataset(f"{n}/refined", data=src[n]["refined"][()])
  with pytest.raises(SequenceError, match="do not match image"):
    refined_database(db, other, tmp_path / "bad.db")
  assert not (tmp_path / "bad.db").exists() and not (tmp_path / "bad.db.tmp").exists()


def test_refine_options_by_flat_name_eval_and_command_line():
  conf = SfMConf.from_flat(dict(refine=True, refine_max_shift=1.5, refine_iterations=3))
  assert conf.refine.enabled and conf.refine.max_shift == 1.5 and conf.refine.iterations == 3
  assert not SfMConf().refine.enabled and SfMConf().flat()["refine"] is False
  for bad, text in (
    (dict(refine="yes"), "refine.enabled"),
    (dict(refine_max_shift=-1.0), "refine.max_shift"),
    (dict(refine_loss="l1"), "refine.loss"),
  ):
    with pytest.raises(ConfigError, match=text) as e:
      SfMConf.from_flat(bad)
    assert "\n" not in str(e.value)
  options = dict(sfm_options(), refine=True)
  assert method_conf(options, "ddl").refine.enabled
  assert not method_conf(options, "sift").refine.enabled
  args = argparse.Namespace(
    grid_step=None, window=None, refine=True, min_motion=None, saturation=None
  )
  assert reconstruct._sfm_conf(args).refine.enabled
  args.refine = False
  assert not reconstruct._sfm_conf(args).refine.enabled


def test_refine_is_for_the_dense_methods(seq, tmp_path):
  conf = SfMConf(refine=RefineConf(enabled=True))
  for method in ("sift", "colmap_sift"):
    with pytest.raises(ValueError, match="refine applies to the dense methods") as e:
      sfm.run_sfm(seq, tmp_path, method=method, conf=conf)
    assert "\n" not in str(e.value)
  with pytest.raises(ValueError, match="describe_fn"):
    refine_matches(seq, tmp_path / "k.h5", tmp_path / "m.h5", tmp_path / "r.h5", None)


def test_refined_keypoints_that_map_too_few_frames_fall_back_to_the_unrefined(
  seq, tmp_path, monkeypatch
):
  """When the mapper makes no model of the refined database, run_sfm maps the unrefined one
  too and keeps it (stats.json: refine_fallback); when the refined one maps, no fallback."""
  conf = SfMConf(
    keypoints=KeypointConf(method="grid", grid_step=4),
    pairs=PairConf(window=2),
    refine=REFINE,
    num_threads=2,
    mapping=dict(retries=0),
  )
  kw = dict(method="dense", conf=conf, match_fn=numpy_dense_match, descriptor_tag="oracle")
  calls = script_mapper(monkeypatch, tmp_path / "script", fail_db=["database_refined.db"])
  st = sfm.run_sfm(seq, tmp_path, describe_fn=oracle_describe_fn(seq), export=False, **kw)
  assert [c[2] for c in calls()] == ["database_refined.db", "database.db"]
  unrefined = sfm.mapping.mapping_info(tmp_path / "unrefined")["registered"]
  assert st["refine_fallback"] is True and st["registered"] == unrefined >= 2
  assert (tmp_path / "unrefined" / "sparse").is_dir() and (tmp_path / "sparse").is_dir()
  monkeypatch.undo()
  ok = sfm.run_sfm(seq, tmp_path / "ok", describe_fn=oracle_describe_fn(seq), export=False, **kw)
  assert ok["refine_fallback"] is False and not (tmp_path / "ok" / "unrefined").exists()
