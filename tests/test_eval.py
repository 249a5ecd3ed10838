"""Evaluation tasks end to end on a tiny synthetic sequence, with an oracle descriptor."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from sfm_toy import oracle_describe_fn

from ddl_jax import evaluation as E
from ddl_jax.data import synthetic

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
  return synthetic.generate_sequence(
    tmp_path_factory.mktemp("eval") / "s",
    seed=7,
    frames=6,
    height=64,
    width=80,
    texture_scarcity=0.5,
    num_points=400,
  )


def test_pck_of_an_oracle_is_one(seq, tmp_path):
  res = E.pck_task(
    [seq], methods=["ddl"], model_spec=oracle_describe_fn(seq), workdir=tmp_path, interval=3
  )
  assert res["ddl"]["correspondences"] > 100
  assert res["ddl"]["pck@5"] == 1.0 and res["ddl"]["pck@20"] == 1.0
  assert (tmp_path / "heatmaps.png").is_file()


def test_pck_of_random_descriptors_is_low_and_sift_runs(seq, tmp_path):
  rng = np.random.default_rng(0)

  def noise(images):
    d = rng.standard_normal((*np.asarray(images).shape[:3], 8)).astype(np.float32)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)

  res = E.pck_task([seq], methods=["ddl", "sift"], model_spec=noise, workdir=None, interval=3)
  assert res["ddl"]["pck@5"] < 0.2
  assert (
    0.0 <= res["sift"]["pck@5"] <= 1.0
    and res["sift"]["correspondences"] == res["ddl"]["correspondences"]
  )


def test_flow_task_with_oracle(seq, tmp_path):
  res = E.flow_task(
    [seq],
    methods=["ddl"],
    model_spec=oracle_describe_fn(seq),
    workdir=tmp_path,
    gaps=(1, 2),
    num_sources=2,
    step=2,
  )
  m = res["ddl"]
  assert m["features"] > 500
  assert m["precision"] > 0.98 and m["putative_match_ratio"] > 0.8
  assert abs(m["matching_score"] - m["precision"] * m["putative_match_ratio"]) < 1e-9
  assert (tmp_path / "flow.png").is_file()


def test_flow_task_names_a_resized_frame(seq, tmp_path):
  import shutil

  import cv2

  from ddl_jax.errors import SequenceError

  bad = tmp_path / "s"
  shutil.copytree(seq, bad)
  last = sorted((bad / "images").iterdir())[-1]
  cv2.imwrite(str(last), np.zeros((32, 40, 3), np.uint8))
  with pytest.raises(SequenceError, match=f"{last.name} is 40x32 pixels"):
    E.flow_task([bad], methods=["ddl"], model_spec=oracle_describe_fn(seq), gaps=(1,))


def test_sfm_task_registers_all_frames_with_oracle(seq, tmp_path):
  res = E.sfm_task(
    [seq], methods=["ddl"], model_spec=oracle_describe_fn(seq), workdir=tmp_path, window=5
  )
  r = res["ddl"]
  assert r["registered"] == r["total"] == 6
  assert r["points"] > 50 and r["distinct_images_per_track"] > 2
  assert r["rotation_error_deg"] < 2.0 and np.isfinite(r["rotation_error_deg_centre_aligned"])
  path = E.write_results(tmp_path, "sfm", res)
  payload = json.loads(path.read_text())
  assert payload["task"] == "sfm" and set(payload["methods"]["ddl"]) >= {
    "registered",
    "total",
    "points",
    "track_length",
    "distinct_images_per_track",
    "rotation_error_deg",
  }
  assert "Registered views" in (tmp_path / "results.md").read_text()


def test_eval_cli_bad_input_is_a_clear_error(tmp_path):
  r = subprocess.run(
    [
      sys.executable,
      str(ROOT / "eval.py"),
      f"--config={ROOT / 'configs' / 'eval.py'}",
      "--config.task=pck",
      f"--config.sequences={tmp_path / 'missing'}",
      "--config.methods=sift",
      f"--workdir={tmp_path / 'out'}",
    ],
    capture_output=True,
    text=True,
    timeout=300,
  )
  assert r.returncode == 2 and "missing" in r.stderr and "error:" in r.stderr
  assert not (tmp_path / "out" / "results.json").exists()
  r = subprocess.run(
    [
      sys.executable,
      str(ROOT / "eval.py"),
      f"--config={ROOT / 'configs' / 'eval.py'}",
      "--config.task=flow",
      "--config.methods=sift",
      f"--config.sequences={tmp_path}",
      f"--workdir={tmp_path / 'out'}",
    ],
    capture_output=True,
    text=True,
    timeout=300,
  )
  assert r.returncode == 2 and "do not apply to task 'flow'" in r.stderr


def _eval_cli(*args, timeout=300):
  return subprocess.run(
    [sys.executable, str(ROOT / "eval.py"), f"--config={ROOT / 'configs' / 'eval.py'}", *args],
    capture_output=True,
    text=True,
    timeout=timeout,
  )


def test_pck_on_frames_only_says_it_needs_a_reconstruction(seq, tmp_path):
  """A folder of frames (no sparse/0, no ground truth): one line naming what PCK needs."""
  import shutil

  frames = tmp_path / "frames"
  shutil.copytree(seq / "images", frames / "images")
  r = _eval_cli(
    "--config.task=pck",
    f"--config.sequences={frames}",
    "--config.methods=sift",
    f"--workdir={tmp_path / 'out'}",
  )
  assert r.returncode == 2, r.stderr[-2000:]
  err = [line for line in r.stderr.splitlines() if line.strip()]
  assert len(err) == 1 and err[0].startswith("error: "), r.stderr[-2000:]
  assert "PCK needs a reconstruction (sparse/0) or ground truth" in err[0] and str(frames) in err[0]
  assert not (tmp_path / "out" / "results.json").exists()


def test_eval_cli_bad_variant_or_key_is_one_line(tmp_path):
  for args, text in (
    (["--config=" + str(ROOT / "configs" / "eval.py") + ":sfm,fast"], "variant 'fast'"),
    (["--config.sfm.windw=3"], 'Did you mean "window"'),
  ):
    r = _eval_cli(*args, f"--workdir={tmp_path / 'out'}")
    err = [line for line in r.stderr.splitlines() if line.strip()]
    assert r.returncode == 2 and len(err) == 1 and err[0].startswith("error: "), r.stderr[-2000:]
    assert text in err[0]


def test_evaluate_is_the_cli_as_a_library_call(seq, tmp_path, capsys):
  """evaluate(config, workdir) writes results.json and returns what it holds; its config comes
  from the package (configs/eval.py is a thin copy) and names the SfM settings by conf."""
  import importlib.util

  from ddl_jax.errors import ConfigError
  from ddl_jax.sfm import SfMConf

  spec = importlib.util.spec_from_file_location("eval_cfg", ROOT / "configs" / "eval.py")
  cfg_file = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(cfg_file)
  assert cfg_file.get_config("flow").to_dict() == E.get_config("flow").to_dict()
  c = E.get_config("pck")
  c.sequences, c.methods = str(seq), "sift"
  c.pck.interval, c.pck.max_pairs, c.pck.max_points = 2, 3, 50
  res = E.evaluate(c, tmp_path / "out")
  assert res == json.loads((tmp_path / "out" / "results.json").read_text())
  assert res["task"] == "pck" and res["sequences"] == [str(seq)]
  assert 0.0 <= res["methods"]["sift"]["pck@5"] <= 1.0
  bad = E.get_config("pck")
  bad.task, bad.sequences = "nope", str(seq)
  with pytest.raises(E.EvalError, match="config.task='nope'"):
    E.evaluate(bad, tmp_path / "bad")
  assert not (tmp_path / "bad").exists()
  # the video conf is the default, as in the demo and reconstruct; "paper" the paper protocol
  paper, video = E.get_config("sfm,paper").sfm, E.get_config("sfm").sfm
  assert video.to_dict() == E.get_config("sfm,video").sfm.to_dict() == E.sfm_options()
  assert paper.window == 30 and paper.keypoints == "dog" and paper.ddl_window == 0
  assert (video.window, video.ddl_window, video.keypoints, video.grid_step) == (4, 19, "grid", 2)
  assert video.bidirectional and not paper.bidirectional
  assert (video.window_falloff, paper.window_falloff) == (0.6, 0.0)
  assert E.method_conf(dict(video), "ddl") == SfMConf.named("video", "dense")
  assert E.method_conf(dict(video), "sift") == SfMConf.named("video", "sift")
  assert E.method_conf(dict(paper), "ddl") == SfMConf.named("paper", "dense")
  with pytest.raises(ConfigError, match="variant 'nope'"):
    E.get_config("sfm,nope")
  # the demo's SfM is the video conf; --refine adds the keypoint adjustment, nothing else
  from ddl_jax import demo

  plain = demo.task_config("sfm", tmp_path, "pretrained")
  refined = demo.task_config("sfm", tmp_path, "pretrained", extra={"refine": True})
  assert not plain.sfm.refine and refined.sfm.refine
  # --window: ddl's pair window alone
  windowed = demo.task_config("sfm", tmp_path, "pretrained", extra={"ddl_window": 10})
  assert E.method_conf(dict(windowed.sfm), "ddl").pairs.window == 10
  assert E.method_conf(dict(windowed.sfm), "sift") == SfMConf.named("video", "sift")
  with pytest.raises(SystemExit):
    demo.main(["--window", "0", "--out", str(tmp_path / "w0")])
  assert "--window must be >= 1, got 0" in capsys.readouterr().err
  assert not (tmp_path / "w0").exists()
  refined.sfm.refine = False
  assert (
    refined.to_dict() == plain.to_dict()
    and plain.sfm.to_dict() == E.get_config("sfm,video").sfm.to_dict()
  )


def test_descriptor_tag_follows_the_weights_behind_a_name(tmp_path):
  """Re-running SfM after the weights behind a model name changed must not reuse old matches:
  the stage stamps name the model by spec + a digest of its variables."""
  from conftest import TINY

  import ddl_jax

  model = ddl_jax.FCDenseNet(**TINY)
  v1, v2 = ddl_jax.init_variables(model, seed=1), ddl_jax.init_variables(model, seed=2)
  assert E.weights_digest(v1) == E.weights_digest(ddl_jax.init_variables(model, seed=1))
  assert E.weights_digest(v1) != E.weights_digest(v2)
  tags = []
  import shutil

  for v in (v1, v2, v1):
    shutil.rmtree(tmp_path / "m", ignore_errors=True)
    ddl_jax.save_model(tmp_path / "m", model, v)  # the same path, other weights
    fn = E.describe_fns(["ddl"], str(tmp_path / "m"))["ddl"]
    tags.append(fn.descriptor_tag)
  assert tags[0] != tags[1] and tags[0] == tags[2]
  assert tags[0] == f"{tmp_path / 'm'}#{E.weights_digest(v1)}"


def test_shift_average_describe_fn_is_tagged_and_averaged(tmp_path):
  """shift_average=True: ddl_jax.describe's shift average, its own descriptor tag (so SfM stages
  rerun), and a clear error for a describe_fn callable, which it cannot wrap."""
  from conftest import TINY

  import ddl_jax

  model = ddl_jax.FCDenseNet(**TINY)
  variables = ddl_jax.init_variables(model, seed=1)
  ddl_jax.save_model(tmp_path / "m", model, variables)
  plain = E.describe_fns(["ddl"], str(tmp_path / "m"))["ddl"]
  avg = E.describe_fns(["ddl"], str(tmp_path / "m"), shift_average=True)["ddl"]
  assert avg.descriptor_tag == plain.descriptor_tag + "+shift_average"
  img = np.random.default_rng(0).integers(0, 256, size=(1, 12, 16, 3), dtype=np.uint8)
  np.testing.assert_allclose(
    np.asarray(avg(img)),
    np.asarray(ddl_jax.describe(model, variables, img, shift_average=True)),
    atol=1e-6,
  )
  with pytest.raises(E.EvalError, match="shift_average"):
    E.describe_fns(["ddl"], plain, shift_average=True)


def test_sfm_task_ddl_window_is_ddl_only(seq, tmp_path):
  """ddl_window and bidirectional apply to the learned descriptor; the others keep `window`."""
  E.sfm_task(
    [seq],
    methods=["ddl", "sift"],
    model_spec=oracle_describe_fn(seq),
    workdir=tmp_path,
    window=2,
    ddl_window=3,
    bidirectional=True,
    matcher="exhaustive",
  )
  params = {
    m: json.loads((tmp_path / "sfm" / Path(seq).name / m / "stats.json").read_text())["params"]
    for m in ("ddl", "sift")
  }
  assert params["ddl"]["window"] == 3 and params["sift"]["window"] == 2
  assert params["ddl"]["matcher"] == "exhaustive"
  pairs = (tmp_path / "sfm" / Path(seq).name / "ddl" / "pairs.txt").read_text().splitlines()
  n_fwd = sum(min(3, 5 - i) for i in range(5))  # 6 frames, every pair <= 3 apart
  assert len(pairs) == 2 * n_fwd  # bidirectional: each pair both ways (ddl only)
  assert len(
    (tmp_path / "sfm" / Path(seq).name / "sift" / "pairs.txt").read_text().splitlines()
  ) == sum(min(2, 5 - i) for i in range(5))
  with pytest.raises(E.EvalError, match="ddl_window"):
    E.sfm_task(
      [seq], methods=["ddl"], model_spec=oracle_describe_fn(seq), workdir=tmp_path, ddl_window=-1
    )
  with pytest.raises(E.EvalError, match="matching.matcher"):
    E.sfm_task(
      [seq], methods=["ddl"], model_spec=oracle_describe_fn(seq), workdir=tmp_path, matcher="knn"
    )


def test_sfm_task_runs_colmap_sift_as_colmap_does(seq, tmp_path):
  """COLMAP's own baseline keeps COLMAP's pixel thresholds and at least its sequential overlap."""
  res = E.sfm_task([seq], methods=["colmap_sift", "sift"], workdir=tmp_path, window=3)
  from ddl_jax.sfm.mapping import mapping_info

  for m in ("colmap_sift", "sift"):  # mapper runs as recorded (> 1: no model at seed 0, retried)
    info = mapping_info(tmp_path / "sfm" / Path(seq).name / m)
    assert res[m]["mapping_attempts"] == info["attempts"] == info["seed_used"] + 1 <= 3
  assert "Mapper runs" in E.markdown_table("sfm", res)
  p_colmap = json.loads(
    (tmp_path / "sfm" / Path(seq).name / "colmap_sift" / "stats.json").read_text()
  )["params"]
  p_sift = json.loads((tmp_path / "sfm" / Path(seq).name / "sift" / "stats.json").read_text())[
    "params"
  ]
  assert p_colmap["window"] == E.COLMAP_SEQUENTIAL_OVERLAP == 10
  assert p_colmap["threshold_scale"] == "colmap" and p_colmap["verification_options"] is None
  assert p_sift["window"] == 3 and p_sift["threshold_scale"] == "auto"
  assert p_sift["verification_options"]["ransac.max_error"] == pytest.approx(4.0 * 80 / 640)
  assert (
    p_colmap["mapping_retries"] == p_sift["mapping_retries"] == 2
  )  # retried alike when no model
  with pytest.raises(E.EvalError, match="mapping_retries"):
    E.sfm_task([seq], methods=["sift"], workdir=tmp_path, mapping_retries=-1)


def test_ensemble_describe_fn_concatenates_scaled_unit_descriptors(tmp_path):
  """'A+B': the two models' descriptors side by side / sqrt(2), so a response (dot product) is the
  mean of the two models' responses; tagged with both models; empty parts are an error."""
  from conftest import TINY

  import ddl_jax

  model = ddl_jax.FCDenseNet(**TINY)
  va, vb = ddl_jax.init_variables(model, seed=1), ddl_jax.init_variables(model, seed=2)
  ddl_jax.save_model(tmp_path / "a", model, va)
  ddl_jax.save_model(tmp_path / "b", model, vb)
  a, b = (E.describe_fns(["ddl"], str(tmp_path / n))["ddl"] for n in "ab")
  ens = E.describe_fns(["ddl"], f"{tmp_path / 'a'}+{tmp_path / 'b'}")["ddl"]
  assert ens.descriptor_tag == f"{a.descriptor_tag}+{b.descriptor_tag}"
  img = np.random.default_rng(0).integers(0, 256, size=(2, 12, 16, 3), dtype=np.uint8)
  da = np.asarray(ddl_jax.describe(model, va, img), np.float64)
  db = np.asarray(ddl_jax.describe(model, vb, img), np.float64)
  de = np.asarray(ens(img), np.float64)
  assert de.shape == da.shape[:-1] + (da.shape[-1] + db.shape[-1],)
  np.testing.assert_allclose(np.linalg.norm(de, axis=-1), 1.0, atol=1e-5)

  def resp(d):  # frame 1's responses to one pixel of frame 0
    return np.einsum("hwc,c->hw", d[1], d[0, 5, 7])

  np.testing.assert_allclose(resp(de), 0.5 * (resp(da) + resp(db)), atol=1e-5)
  with pytest.raises(E.EvalError, match="empty part"):
    E.describe_fns(["ddl"], f"{tmp_path / 'a'}+")
