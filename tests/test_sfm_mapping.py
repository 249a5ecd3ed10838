"""Baselines, evaluation and the mapping stage of `ddl_jax.sfm`: thresholds, mappers, retries."""

from __future__ import annotations

import json
import os
import shutil
from types import SimpleNamespace

import cv2
import h5py
import numpy as np
import pycolmap
import pytest
from crash_helpers import script_mapper
from sfm_oracle import ORACLE_CONF, THREADS, oracle_kw
from sfm_toy import numpy_dense_match

from ddl_jax import colmap_child, describers, sfm
from ddl_jax.errors import ConfigError, SequenceError
from ddl_jax.sequences import load_ground_truth
from ddl_jax.sfm import MappingConf, SfMConf
from ddl_jax.sfm import keypoints as kp_mod

os.environ.setdefault("DDL_SFM_NO_PROGRESS", "1")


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
  kw = oracle_kw(toy_seq)

  def conf(seed, retries, **mapping):
    return ORACLE_CONF.replace(seed=seed, mapping=dict(retries=retries, **mapping))

  out = tmp_path / "out"
  shutil.copytree(src, out)
  r = sfm.run_sfm(toy_seq, out, conf=conf(3, 2), **kw)
  assert [c[:2] for c in calls(clear=True, fail_first=99)] == [[3, 3], [4, 4]]
  assert r["registered"] == 8 and r["mapping_seed"] == 4 and r["mapping_attempts"] == 2
  # no model: the retry resumes below where COLMAP's own relaxation (to 4 deg, 25) stopped
  assert r["mapping_init"] == {"mapper.init_min_tri_angle": 2.0, "mapper.init_min_num_inliers": 25}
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


def test_a_model_without_3d_points_is_no_model(oracle_run, toy_seq, tmp_path, monkeypatch):
  """COLMAP may keep a model whose cameras are posed but whose points were all filtered out:
  it counts as no model, so the mapper is retried, and it is never the kept model."""
  src, _ = oracle_run
  out = tmp_path / "out"
  shutil.copytree(src, out)
  calls = script_mapper(monkeypatch, tmp_path, pointless_first=1)
  kw = oracle_kw(toy_seq)
  st = sfm.run_sfm(toy_seq, out, conf=ORACLE_CONF.replace(seed=3, mapping=dict(retries=1)), **kw)
  assert [c[0] for c in calls(clear=True, pointless_first=99)] == [3, 4]
  assert st["registered"] == 8 and st["points"] > 0 and st["mapping_seed"] == 4
  (out / "mapping.done").unlink()
  st = sfm.run_sfm(toy_seq, out, conf=ORACLE_CONF.replace(seed=3, mapping=dict(retries=1)), **kw)
  assert [c[0] for c in calls()] == [3, 4]
  assert st["registered"] == 0 and not (out / "sparse").exists()
  assert not list((out / "models").iterdir())


def test_a_mapper_crash_is_an_attempt_without_a_model(oracle_run, toy_seq, tmp_path, monkeypatch):
  """The mapper runs in a child process: a crash (here SIGABRT, as a failed COLMAP check) is
  retried with the next seed like an attempt without a model and recorded in the stamp; a
  crash in every attempt is a SequenceError naming the database, with no model left."""
  src, _ = oracle_run
  out = tmp_path / "out"
  shutil.copytree(src, out)
  db, images = out / "database.db", toy_seq / "images"
  calls = script_mapper(monkeypatch, tmp_path, crash_first=1)
  kw = oracle_kw(toy_seq)
  st = sfm.run_sfm(toy_seq, out, conf=ORACLE_CONF.replace(seed=3, mapping=dict(retries=1)), **kw)
  info = sfm.mapping.mapping_info(out)
  assert [c[0] for c in calls(clear=True, crash_first=99)] == [3, 4]
  assert info["crashes"] == ["SIGABRT"] and info["seed_used"] == 4 and info["registered"] == 8
  assert st["mapping_crashes"] == ["SIGABRT"] and st["registered"] == 8
  # a crash may come before COLMAP's own relaxation: the retry halves the thresholds once
  assert st["mapping_init"] == {"mapper.init_min_tri_angle": 8.0, "mapper.init_min_num_inliers": 50}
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
  kw = oracle_kw(toy_seq)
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


def test_mapping_retry_benchmark_maps_both_starts_and_compares(oracle_run, toy_seq, tmp_path):
  """benchmarks/mapping_retry.py maps a run's database with the former and the current
  retry start (and the current one again) and compares the models frame-free."""
  import importlib.util

  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  spec = importlib.util.spec_from_file_location(
    "mapping_retry", os.path.join(root, "benchmarks", "mapping_retry.py")
  )
  bench = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(bench)
  run, st = oracle_run
  model = pycolmap.Reconstruction(str(run / "sparse"))
  assert bench.compare(model, model) == {"same_images": True, "max_rotation_deg": 0.0}  # exactly
  assert bench.compare(None, model) == {"same_images": False}

  def fake(*angles):  # a model of cameras turned by `angles` (rad) about z
    def image(i, a):
      rot = pycolmap.Rotation3d(np.array([0.0, 0.0, a]))
      pose = SimpleNamespace(rotation=rot)
      return SimpleNamespace(name=f"{i}.png", has_pose=True, cam_from_world=lambda: pose)

    return SimpleNamespace(images={i: image(i, a) for i, a in enumerate(angles)})

  # a relative rotation 0.3 -> 0.32 rad: 0.02 rad apart, whatever frame each model is in
  assert abs(bench.compare(fake(0.0, 0.3), fake(1.0, 1.32))["max_rotation_deg"] - 1.14592) < 1e-4
  assert bench.compare(fake(0.0, 0.3), fake(0.0))["same_images"] is False

  # a run whose first attempt made no model (a scripted mapper), then the real mapper's two
  # starts on its database
  out = tmp_path / "run"
  shutil.copytree(run, out)
  (out / "mapping.done").unlink()
  with pytest.MonkeyPatch.context() as mp:
    script_mapper(mp, tmp_path / "script", fail_first=1)
    conf = ORACLE_CONF.replace(seed=3, mapping=dict(retries=1))
    assert sfm.run_sfm(toy_seq, out, conf=conf, **oracle_kw(toy_seq))["mapping_attempts"] == 2
  res = tmp_path / "retry.json"
  assert bench.main([str(run), str(out), "--out", str(res)]) == 0
  data = json.loads(res.read_text())
  assert data["current"] == {"mapper.init_min_tri_angle": 2.0, "mapper.init_min_num_inliers": 25}
  assert data["skipped"] == [str(run)]  # mapped at its first attempt
  (r,) = data["results"]
  for k in ("former", "current", "again"):
    assert r[k]["registered"] == st["registered"] and r[k]["seconds"] > 0
  assert r["former_vs_current"]["same_images"] and r["again_vs_current"]["same_images"]
  assert r["former_vs_current"]["max_rotation_deg"] < 0.5
  with pytest.raises(SystemExit, match="no mapping stamp"):
    bench.main([str(tmp_path), "--out", str(res)])
