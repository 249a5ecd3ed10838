"""`ddl_jax.colmap_child.initial_pair_search`: COLMAP's initial-pair test made before mapping,
and `run_mapping` ending a hopeless attempt without running COLMAP's mapper."""

from __future__ import annotations

import json
import os

import pycolmap
import pytest

from ddl_jax import sfm
from ddl_jax.colmap_child import initial_pair_search, last_init_thresholds, mapper_options
from ddl_jax.sfm.mapping import load_model, mapping_info

os.environ.setdefault("DDL_SFM_NO_PROGRESS", "1")


def _run_options(run) -> dict:
  return json.loads((run / "mapping.done.meta.json").read_text())["params"]


def test_last_thresholds_are_colmaps_relaxation():
  opts = mapper_options(0, 1, True, {"mapper.init_min_num_inliers": 101})
  assert last_init_thresholds(opts) == (4.0, 25)  # 16 / 2 / 2; 101 // 2 // 2
  assert last_init_thresholds(mapper_options(0, 1, True, {})) == (4.0, 25)


def test_the_search_makes_colmaps_decision_at_the_largest_angle(oracle_run, toy_seq, tmp_path):
  """COLMAP's last relaxed angle just above the largest triangulation angle any pair
  reaches (either direction): the search finds no pair and COLMAP's mapper makes no model;
  a little below it: both find one."""
  run, _ = oracle_run
  db, params = run / "database.db", _run_options(run)

  def options(last_angle):  # start thresholds whose last relaxation is last_angle
    return {**params["options"], "mapper.init_min_tri_angle": 4 * last_angle}

  every = initial_pair_search(str(db), mapper_options(0, 1, True, options(180.0)), 1)
  handle = pycolmap.Database.open(str(db))
  pairs = sum(len(g.inlier_matches) >= 25 for g in handle.read_two_view_geometries()[1])
  handle.close()
  assert pairs > 10
  assert not every["possible"] and every["tests"] == 2 * pairs  # each pair, both directions
  top = every["max_tri_angle"]
  assert 1.0 < top < 180.0
  for factor, possible in ((1.001, False), (0.97, True)):
    opts = options(top * factor)
    found = initial_pair_search(str(db), mapper_options(0, 1, True, opts), 1)
    assert found["possible"] is possible, (factor, found)
    assert found["tests"] < every["tests"] or not possible  # stops at the first that passes
    out = tmp_path / f"colmap{factor}"
    sparse = sfm.run_mapping(
      db, toy_seq / "images", out, 0, 1, True, opts, progress=False, skip_hopeless=False
    )
    assert (load_model(sparse) is not None) is possible, factor
    assert "hopeless_attempts" not in mapping_info(out)


def test_a_hopeless_attempt_ends_without_the_mapper(oracle_run, toy_seq, tmp_path, caplog):
  """No pair can start the mapper: the attempt ends at once, without a model, says so in the
  log and the stamp; where a pair can, the model is the mapper's own (one thread: the same)."""
  run, _ = oracle_run
  db, params = run / "database.db", _run_options(run)
  hopeless = {**params["options"], "mapper.init_min_tri_angle": 4 * 179.0}
  out = tmp_path / "hopeless"
  sparse = sfm.run_mapping(db, toy_seq / "images", out, 0, 1, True, hopeless, progress=False)
  assert load_model(sparse) is None
  info = mapping_info(out)
  assert info["hopeless_attempts"] == [0] and info["attempts"] == 1
  log = (out / "colmap.log").read_text()
  assert "mapper not run" in log and "Finding good initial image pair" not in log
  # retried: each attempt keeps the caller's angle, so each is hopeless
  out = tmp_path / "retried"
  sfm.run_mapping(db, toy_seq / "images", out, 0, 1, True, hopeless, retries=1, progress=False)
  assert mapping_info(out)["hopeless_attempts"] == [0, 1]
  assert "seed 0 produced no initial pair (none passes COLMAP's test at 179 deg" in caplog.text

  models = []
  for skip in (True, False):
    out = tmp_path / f"skip{skip}"
    sparse = sfm.run_mapping(
      db, toy_seq / "images", out, 0, 1, True, params["options"], skip_hopeless=skip
    )
    assert "hopeless_attempts" not in mapping_info(out)
    models.append(load_model(sparse))
  a, b = models
  assert a.num_reg_images() == b.num_reg_images() == 8
  assert a.num_points3D() == b.num_points3D()
  for image_id, image in a.images.items():
    assert (image.cam_from_world().matrix() == b.images[image_id].cam_from_world().matrix()).all()


def test_init_search_benchmark_maps_with_and_without(oracle_run, tmp_path):
  """benchmarks/init_search.py maps a run's database without and with the search (and with
  it again) as the run did, and compares the models."""
  import importlib.util
  import sys
  from pathlib import Path

  bench_dir = Path(__file__).resolve().parents[1] / "benchmarks"
  sys.path.insert(0, str(bench_dir))
  try:
    spec = importlib.util.spec_from_file_location("init_search", bench_dir / "init_search.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
  finally:
    sys.path.remove(str(bench_dir))
  run, st = oracle_run
  res = tmp_path / "init.json"
  assert bench.main([str(run), "--out", str(res)]) == 0
  (r,) = json.loads(res.read_text())["results"]
  for k in ("without", "with", "again"):
    assert r[k]["registered"] == st["registered"] and r[k]["seconds"] > 0
    assert r[k]["attempts"] == 1 and r[k]["hopeless_attempts"] == []
  assert r["without_vs_with"]["same_images"] and r["without_vs_with"]["max_rotation_deg"] < 0.5
  with pytest.raises(SystemExit, match="no mapping stamp"):
    bench.main([str(tmp_path), "--out", str(res)])


def test_a_failing_test_leaves_the_decision_to_the_mapper(
  oracle_run, toy_seq, tmp_path, monkeypatch, capfd
):
  """The initial-pair test raising (not expected) is reported and the mapper runs."""
  from ddl_jax import colmap_child

  def broken(*args, **kwargs):
    raise ValueError("broken")

  monkeypatch.setattr(colmap_child, "initial_pair_search", broken)
  run, _ = oracle_run
  models = tmp_path / "models"
  models.mkdir()
  options = _run_options(run)["options"]
  db, images = str(run / "database.db"), str(toy_seq / "images")
  colmap_child.map_worker(
    "incremental", db, images, str(models), 0, 1, True, options, skip_hopeless=True
  )
  assert (models / "0" / "points3D.bin").exists()
  assert "initial-pair test failed (ValueError: broken); mapping" in capfd.readouterr().out
