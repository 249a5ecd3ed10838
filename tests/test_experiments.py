"""Numerical helpers of the experiment scripts (experiments/ is not a package)."""

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import acceptance_table  # noqa: E402
import full_fov  # noqa: E402
import plot_dev_rotation as pdr  # noqa: E402
from match_lag import _rim_accumulate, fit_bias  # noqa: E402


def test_fit_bias_recovers_a_lag_a_radial_pull_and_an_offset():
  rng = np.random.default_rng(0)
  h, w = 128, 160
  pts = rng.uniform([0, 0], [w, h], size=(4000, 2))
  flow = rng.normal(size=(4000, 2)) * 6.0
  unit = flow / np.linalg.norm(flow, axis=1, keepdims=True)
  err = (
    -0.2 * unit - 0.003 * (pts - [w / 2, h / 2]) + [0.05, -0.04] + rng.normal(size=(4000, 2)) * 0.5
  )
  f = fit_bias(err, flow, pts, (h, w))
  assert f["n"] == 4000
  np.testing.assert_allclose(
    [f["lag"], f["radial"], f["cx"], f["cy"]],
    [-0.2, -0.003, 0.05, -0.04],
    atol=4 * max(f["lag_se"], 0.01),
  )
  assert 4 * f["lag_se"] < 0.1 and f["radial_se"] < 0.001
  # independent errors: no lag, no pull
  g = fit_bias(rng.normal(size=(4000, 2)) * 0.5, flow, pts, (h, w))
  assert abs(g["lag"]) < 4 * g["lag_se"] and abs(g["radial"]) < 4 * g["radial_se"]


def test_rim_bins_sum_each_match_into_one_bin():
  rng = np.random.default_rng(1)
  dist = rng.uniform(0, 80, 500)
  along = rng.normal(size=500)
  ok = rng.uniform(size=500) < 0.7
  acc = {}
  edges = [0.0, 6.0, 20.0]
  _rim_accumulate(acc, edges, dist, along, ok)
  _rim_accumulate(acc, edges, dist[:100], along[:100], ok[:100])  # a second pair adds to the sums
  d2, a2, ok2 = np.r_[dist, dist[:100]], np.r_[along, along[:100]], np.r_[ok, ok[:100]]
  for lo, hi in [(0, 6), (6, 20), (20, np.inf)]:  # the last bin is open
    inb = (d2 >= lo) & (d2 < hi)
    n, s1, s2, n_all, n_bad = acc[float(lo)]
    assert (n, n_all, n_bad) == ((inb & ok2).sum(), inb.sum(), (inb & ~ok2).sum())
    np.testing.assert_allclose([s1, s2], [a2[inb & ok2].sum(), (a2[inb & ok2] ** 2).sum()])
  assert sum(v[3] for v in acc.values()) == 600


def test_plot_dev_rotation_reads_runs_and_places_dots_on_log_axes(tmp_path):
  import json

  assert pdr.parse_seeds("6000-6002,6010") == [6000, 6001, 6002, 6010]
  # two roots for one run: the first pattern with a stats.json wins; a None error is skipped
  for root, seed, err in [("a", 1, 2.0), ("b", 1, 9.0), ("b", 2, 0.5), ("a", 3, None)]:
    d = tmp_path / root / f"sfm{seed}" / "run"
    d.mkdir(parents=True)
    (d / "stats.json").write_text(json.dumps({"rotation_error_deg_rotation_aligned": err}))
  pats = [str(tmp_path / r / "sfm{seed}" / "run") for r in ("a", "b")]
  assert pdr.read_errors(pats, [1, 2, 3, 4]) == {1: 2.0, 2: 0.5}
  # log axis: ends at lo / hi, a decade per equal distance, clipped outside
  np.testing.assert_array_equal(
    pdr.log_position([0.1, 1.0, 10.0, 100.0, 0.01], 0.1, 10.0, 0, 200), [0, 100, 200, 200, 0]
  )
  # off-tick values, so that no grid line passes through the checked pixels
  img = pdr.draw({"ref": {1: 3.0, 2: 0.7}, "base": {1: 1.5, 2: 1.5}}, [1, 2])
  h, w = img.shape[:2]
  top, bottom, lx0 = 40, h - 80, 60
  lx1 = lx0 + (bottom - top)
  x = pdr.log_position(1.5, pdr.LO, pdr.HI, lx0, lx1)
  y = pdr.log_position(3.0, pdr.LO, pdr.HI, bottom, top)
  assert (img[y, x] == 0).all()  # the reference's dot for seed 1, black
  assert (img[y, x + 12] == 255).all()  # and nothing next to it
  y2 = pdr.log_position(0.7, pdr.LO, pdr.HI, bottom, top)
  assert (img[y2, x] == 0).all()  # seed 2's dot, below the diagonal
  assert (img[y2, x - 12] == 255).all()


def test_full_fov_folders_differ_only_outside_the_usual_view(tmp_path):
  import cv2

  from ddl_jax.data.synthetic import camera, render

  h, w = 32, 40
  full = tmp_path / "fullfov_seed1"
  (full / "images").mkdir(parents=True)
  (full / "meta.json").write_text("{}")
  rng = np.random.default_rng(0)
  frames = [rng.integers(1, 256, (h, w, 3), dtype=np.uint8) for _ in range(2)]
  for k, f in enumerate(frames):
    cv2.imwrite(str(full / "images" / f"{k:08d}.png"), f)
  mask = camera.fov_mask(h, w)
  context, cut = full_fov.make_pair_of_folders(full, tmp_path, 1, mask)
  for d in (context, cut):
    np.testing.assert_array_equal(cv2.imread(str(d / "mask.png"), cv2.IMREAD_GRAYSCALE), mask)
  for k, f in enumerate(frames):
    a = cv2.imread(str(context / "images" / f"{k:08d}.png"))
    b = cv2.imread(str(cut / "images" / f"{k:08d}.png"))
    np.testing.assert_array_equal(a, f)
    np.testing.assert_array_equal(b[mask > 0], f[mask > 0])
    assert (b[mask == 0] == 0).all() and (f[mask == 0] > 0).all()
  # the vignetting keeps the renderer's fall-off away from the rim and continues it beyond
  v, ref = full_fov._vignette_without_rim(h, w), render.vignette(h, w)
  yy, xx = np.mgrid[:h, :w]
  r = np.hypot(xx - (w - 1) / 2, yy - (h - 1) / 2) / (0.525 * np.sqrt(h * w))
  np.testing.assert_allclose(v[r < 0.94], ref[r < 0.94], atol=1e-6)
  assert (v[r > 1.0] >= 0.05).all() and (ref[r > 1.0] == 0).all()


def _rot(axis, deg):
  c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
  i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
  r = np.eye(3)
  r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
  return r


def test_relative_rotation_errors_against_known_rotations():
  from relative_rotations import relative_rotation_errors

  names = ["a", "b", "c"]
  # true camera rotations: 10 deg, then 20 deg more about z; the estimate turns 8 deg about z, then 5 about x
  gt = {"a": np.eye(3), "b": _rot("z", 10), "c": _rot("z", 30)}
  est = {"a": np.eye(3), "b": _rot("z", 8), "c": _rot("z", 8) @ _rot("x", 5)}
  errs, short = relative_rotation_errors(names, est, gt)
  np.testing.assert_allclose(short, [8 - 10, 5 - 20], atol=1e-9)
  # second pair: the error Rz(8) Rx(5) Rz(-8) Rz(-20) is conjugate to Rx(5) Rz(-20); angle from its trace
  ref = np.degrees(np.arccos((np.trace(_rot("x", 5) @ _rot("z", -20)) - 1) / 2))
  np.testing.assert_allclose(errs, [2.0, ref], atol=1e-9)


def test_lag_corrected_refine_moves_targets_along_the_motion_and_rounds():
  from sfm_options import lag_corrected_refine

  sub = np.array([[10.3, 20.0], [50.0, 40.4], [0.2, 0.1]], np.float32)
  src = np.array([[5, 20], [50, 45], [3, 4]])
  corrected = lag_corrected_refine(lambda *a: sub, lag=-0.6, radial=0.0)(
    None, np.zeros((64, 80, 1)), src, None
  )
  # +0.6 px along (sub - source): (10.9, 20) -> (11, 20); (50, 39.8) -> (50, 40); the third is clipped at 0
  np.testing.assert_array_equal(corrected, [[11, 20], [50, 40], [0, 0]])
  assert corrected.dtype == np.float32
  # a radial term only, radial = -0.02: + 0.02 * (sub - centre (40, 32)):
  # (10.3, 20) -> (9.706, 19.76) -> (10, 20); (50, 40.4) -> (50.2, 40.568) -> (50, 41)
  radial = lag_corrected_refine(lambda *a: sub, lag=0.0, radial=-0.02)(
    None, np.zeros((64, 80, 1)), src, None
  )
  np.testing.assert_array_equal(radial[:2], [[10, 20], [50, 41]])


def test_acceptance_table_judges_each_criterion_per_seed(tmp_path):
  """Two fake demo runs: the table's cells, its met / not-met marks and counts follow the criteria."""
  import json

  import pytest

  def write(seed, pck, ms, views, pts, rot, attempts=1):
    d = tmp_path / f"seed{seed}"
    res = {
      "pck": {"ddl": {"pck@5": pck[0]}, "sift": {"pck@5": pck[1]}, "dense_sift": {"pck@5": 0.3}},
      "flow": {"ddl": {"matching_score": ms[0]}, "dense_sift": {"matching_score": ms[1]}},
      "sfm": {
        "ddl": {
          "registered": views[0],
          "points": pts[0],
          "rotation_error_deg": rot[0],
          "mapping_attempts": attempts,
        },
        "sift": {"registered": 20, "points": 2000, "rotation_error_deg": rot[1]},
        "colmap_sift": {"registered": views[1], "points": pts[1]},
      },
    }
    for task, methods in res.items():
      (d / task).mkdir(parents=True)
      (d / task / "results.json").write_text(json.dumps({"task": task, "methods": methods}))

  write(
    1, (0.45, 0.30), (0.7, 0.6), (20, 14), (1000, 200), (0.5, 1.0), attempts=2
  )  # met, but PCK exactly 1.5x
  write(2, (0.40, 0.30), (0.6, 0.7), (0, 14), (0, 300), (None, 1.0))  # no model
  t = acceptance_table.table(tmp_path, [1, 2])
  rows = {r.split(" | ")[0].lstrip("| "): r for r in t.splitlines()[2:]}
  assert "seed 1 (mapper retried)" in t.splitlines()[0] and "seed 2 |" in t.splitlines()[0]
  assert rows["PCK@5 >= 1.5x DoG+SIFT+MNN on the same pairs"].endswith("| 1 of 2 |")
  assert "45.0 vs 30.0 % (1.5x) |" in t and "40.0 vs 30.0 % (1.3x) **x**" in t
  assert rows["matching score (flow) above dense SIFT"].endswith("| 1 of 2 |")
  assert rows["registers >= as many views as COLMAP SIFT"].endswith("| 1 of 2 |")
  assert rows[">= 5x COLMAP SIFT's sparse points"].endswith("| 1 of 2 |")  # 1000 = 5 x 200: met
  rot = rows["rotation error no worse than SIFT's (deg)"]
  assert (
    "0.50 vs 1.00 (COLMAP SIFT: 14 views)" in rot
    and "no model vs 1.00" in rot
    and rot.endswith("| 1 of 2 |")
  )
  with pytest.raises(SystemExit, match="seed3"):
    acceptance_table.table(tmp_path, [1, 3])
  # the rotation summary: seed 2 has no ddl model, so no mean for ddl over [1, 2]
  assert "ddl" not in acceptance_table.rotation_summary(tmp_path, [1, 2]).split(": ")[1]
  write(4, (0.5, 0.3), (0.7, 0.6), (20, 20), (900, 100), (2.0, 1.5))
  write(5, (0.5, 0.3), (0.7, 0.6), (20, 20), (900, 100), (0.2, 0.4))
  line = acceptance_table.rotation_summary(tmp_path, [1, 4, 5])
  assert line == (
    "rotation error (deg) over 3 seeds, mean / median: ddl 0.90 / 0.50, sift 0.97 / 1.00; "
    "ddl no worse than SIFT on 2 of 3\n"
  )
  (tmp_path / "only" / "seed4" / "sfm").mkdir(parents=True)  # sfm runs of ddl alone
  sfm = json.loads((tmp_path / "seed4" / "sfm" / "results.json").read_text())
  del sfm["methods"]["sift"]
  (tmp_path / "only" / "seed4" / "sfm" / "results.json").write_text(json.dumps(sfm))
  assert acceptance_table.rotation_summary(tmp_path / "only", [4]).endswith(": ddl 2.00 / 2.00\n")


def test_ship_model_exports_the_chosen_checkpoint_as_a_loadable_model(tmp_path):
  """A 4-step :quick run, shipped with experiments/ship_model.py --out_dir: the .msgpack loads to
  that checkpoint's variables and the .json carries the training config and validation curve."""
  import json

  import jax
  import ship_model

  sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "configs"))
  import default as default_config

  from ddl_jax import train as T
  from ddl_jax.checkpoints import load_checkpoint_variables
  from ddl_jax.pretrained import load_pretrained

  c = default_config.get_config("quick")
  c.progress = False
  c.num_steps = 4
  c.data.synthetic.out_dir = str(tmp_path / "data")
  wd, out = tmp_path / "run", tmp_path / "out"
  T.train_and_evaluate(c, wd)
  ship_model.main([str(wd), "--name", "tiny", "--step", "4", "--out_dir", str(out), "--note", "n"])
  model, v = load_pretrained("tiny", out)
  ref_model, ref = load_checkpoint_variables(wd, step=4)
  assert model.feature_length == ref_model.feature_length == 16
  got, want = jax.tree_util.tree_leaves_with_path(v), jax.tree_util.tree_leaves_with_path(ref)
  assert [k for k, _ in got] == [k for k, _ in want]
  for (k, a), (_, b) in zip(got, want):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=str(k))
  meta = json.loads((out / "tiny.json").read_text())
  assert meta["training_config"]["num_steps"] == 4 and meta["note"] == "n"
  assert [m["step"] for m in meta["validation"]] == [4] and "val/pck@5" in meta["validation"][0]
  assert meta["machine"]


def test_video_defects_change_only_their_frames(tmp_path):
  import cv2
  import video_defects as vd

  def seq(name, value):
    s = tmp_path / name
    (s / "images").mkdir(parents=True)
    rng = np.random.default_rng(value)
    for k in range(6):
      cv2.imwrite(str(s / "images" / f"{k:08d}.png"), rng.integers(0, 255, (16, 16, 3), np.uint8))
    np.savez(s / "ground_truth.npz", poses=np.zeros(3))
    return s

  a, b = seq("a", 0), seq("b", 1)
  frames = lambda s: [cv2.imread(str(p)) for p in sorted((s / "images").iterdir())]  # noqa: E731
  base = frames(a)
  cases = [("clean", []), ("dark", [3]), ("blur", [2, 3, 4]), ("cut", [3, 4, 5])]
  cases += [("flicker", list(range(6))), ("glare", [3])]
  for defect, changed in cases:
    out = vd.with_defect(a, b, defect, tmp_path / defect)
    got = frames(out)
    assert [k for k in range(6) if not np.array_equal(got[k], base[k])] == changed, defect
    assert (out / "ground_truth.npz").exists() == (defect != "cut")
  assert np.array_equal(frames(tmp_path / "cut")[3], frames(b)[0])
  assert not frames(tmp_path / "dark")[3].any()
  glare = frames(tmp_path / "glare")[3].astype(int)
  assert np.array_equal(glare, np.minimum(255, 3 * base[3].astype(int)))
