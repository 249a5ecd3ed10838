"""COLMAP in a child process (`ddl_jax.colmap_child`): crashes become errors, results stay the same."""

import json
import os
from pathlib import Path

import numpy as np
import pytest

from ddl_jax import sfm
from ddl_jax.colmap_child import ChildCrash, run_isolated, verify_isolated, without_stationary
from ddl_jax.sfm.common import default_camera, stamp_path
from ddl_jax.sfm.database import _write_colmap_db, database_summary

DATA = Path(__file__).parent / "data"


def test_run_isolated_returns_raises_and_reports_a_crash(tmp_path):
  src, dst = tmp_path / "a.txt", tmp_path / "b.txt"
  src.write_text("done")
  run_isolated("shutil:copyfile", dict(src=str(src), dst=str(dst)))
  assert dst.read_text() == "done"
  with pytest.raises(RuntimeError, match="FileNotFoundError"):
    run_isolated("os:remove", dict(path=str(tmp_path / "missing")))
  with pytest.raises(ChildCrash, match="SIGABRT") as crash:
    run_isolated("os:abort")
  assert crash.value.returncode < 0 and crash.value.signal_name == "SIGABRT"


def test_run_isolated_passes_the_child_s_events_to_the_parent(monkeypatch):
  """A child's lines on its events pipe reach `events` in order, also when it then crashes;
  an exception in `events` ends the child and reaches the caller."""
  monkeypatch.setenv("PYTHONPATH", str(Path(__file__).parent), prepend=os.pathsep)
  seen = []
  run_isolated("crash_helpers:report", dict(lines=["initial", "next", "next"]), seen.append)
  assert seen == ["initial", "next", "next"]
  seen.clear()
  with pytest.raises(ChildCrash, match="SIGABRT"):
    run_isolated("crash_helpers:report", dict(lines=["a", "b"], crash=True), seen.append)
  assert seen == ["a", "b"]

  def refuse(line):
    raise KeyError(line)

  with pytest.raises(KeyError, match="a"):
    run_isolated("crash_helpers:report", dict(lines=["a"] * 100), refuse)


def _static_pair_database(path):
  """Two frames of a static camera: 3628 dense matches, 74 % of them exactly stationary."""
  d = np.load(DATA / "static_pair.npz")
  p0, p1 = d["points0"].astype(np.float32), d["points1"].astype(np.float32)
  m = np.stack([np.arange(len(p0))] * 2, 1)
  names = ["a.png", "b.png"]
  _write_colmap_db(
    path, names, default_camera(tuple(d["shape"])), dict(zip(names, (p0, p1))), {tuple(names): m}
  )
  return p0, p1


def test_verification_survives_the_static_pair_that_crashes_colmap(tmp_path):
  """On this pair PoseLib's shared-focal solver crashes pycolmap 4.2's verification (SIGSEGV):
  verify_database must still finish, in this process, and say which verification ran."""
  db = tmp_path / "database.db"
  p0, p1 = _static_pair_database(db)
  assert np.mean(np.all(p0 == p1, axis=1)) > 0.7
  marker = sfm.verify_database(db, num_threads=1, progress=False)
  stamp = json.loads(stamp_path(marker).read_text())
  summary = database_summary(db)
  assert summary["matched_pairs"] == 1 and stamp["verified_pairs"] == summary["verified_pairs"]
  if stamp["stationary_filtered"]:  # the crash happened: no geometry without the still matches
    assert summary["verified_pairs"] == 0


def test_verification_in_a_child_gives_the_same_geometry(tmp_path):
  """The moving pair (targets shifted by 1-4 px with a rotation) verifies with every match an
  inlier, exactly as before the child process."""
  db = tmp_path / "database.db"
  rng = np.random.default_rng(0)
  p0 = rng.uniform([0, 0], [160, 96], (400, 2)).astype(np.float32)
  a = np.deg2rad(2.0)
  rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
  p1 = ((p0 - [80, 48]) @ rot.T + [80 + 3.0, 48 + 1.0]).astype(np.float32)
  names = ["a.png", "b.png"]
  m = np.stack([np.arange(len(p0))] * 2, 1)
  _write_colmap_db(
    db, names, default_camera((96, 160)), dict(zip(names, (p0, p1))), {tuple(names): m}
  )
  marker = sfm.verify_database(db, num_threads=1, progress=False)
  stamp = json.loads(stamp_path(marker).read_text())
  assert not stamp["stationary_filtered"]
  assert stamp["verified_pairs"] == 1 and stamp["inlier_matches"] >= 390


def test_a_crash_is_retried_once_without_stationary_matches(tmp_path, monkeypatch):
  monkeypatch.setenv("PYTHONPATH", str(Path(__file__).parent), prepend=os.pathsep)
  resets = []
  marker = tmp_path / "options.json"
  first = verify_isolated(
    "crash_helpers:crash_unless_stationary_filtered",
    dict(marker=str(marker)),
    {"ransac.max_error": 1.0},
    lambda: resets.append(1),
  )
  assert first == "SIGABRT" and resets == [1]
  assert json.loads(marker.read_text()) == {
    "ransac.max_error": 1.0,
    "filter_stationary_matches": True,
    "stationary_matches_max_error": 1.0,
  }
  with pytest.raises(ChildCrash):
    verify_isolated("crash_helpers:always_crash", dict(marker=str(marker)), None, lambda: None)
  assert without_stationary(None)["stationary_matches_max_error"] == 4.0  # COLMAP's default
