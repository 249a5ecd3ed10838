"""`python -m ddl_jax.reconstruct`: a video in, a COLMAP model out; resume; errors naming the input."""

import json
import re

import cv2
import pycolmap
import pytest

from ddl_jax import reconstruct


@pytest.fixture(scope="module")
def synth_video(tmp_path_factory):
  """A development synthetic endoscopy sequence (never an evaluation seed) as an MJPG video."""
  from ddl_jax.data import synthetic

  root = tmp_path_factory.mktemp("rec")
  seq = synthetic.generate_sequence(
    root / "seq", seed=6002, frames=8, height=96, width=128, num_points=200
  )
  frames = sorted((seq / "images").iterdir())
  vw = cv2.VideoWriter(str(root / "video.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (128, 96))
  for f in frames:
    vw.write(cv2.imread(str(f)))
  vw.release()
  return root / "video.avi"


def _lines(text):
  """The lines a terminal keeps: what is left of each line after its carriage-return redraws
  (progress bars that close with `leave=False` leave nothing)."""
  return [ln.split("\r")[-1] for ln in text.split("\n") if ln.split("\r")[-1].strip()]


def _registered_names(sparse):
  rec = pycolmap.Reconstruction(str(sparse))
  return [rec.images[i].name for i in rec.reg_image_ids()]


def test_video_to_model_and_resume(synth_video, tmp_path, capfd):
  out = tmp_path / "out"
  argv = [str(synth_video), str(out), "--grid-step", "4"]
  assert reconstruct.main(argv) == 0
  captured = capfd.readouterr()
  summary = json.loads((out / "summary.json").read_text())
  assert summary["frames"] == 8 and summary["size"] == [96, 128]
  # all but at most one frame: on this 8-frame 96x128 video the mapper may leave the first one
  # out, depending on the last bits of the descriptors (XLA's optimisation level changes it)
  assert summary["registered"] >= summary["frames"] - 1, summary
  assert summary["points"] > 100 and summary["track_length"] > 2
  assert len(summary["model_digest"]) == 16
  assert summary["stationary_filtered"] is False and summary["mapping_crashes"] == []
  assert summary["models"][0] == summary["registered"]  # the largest model is the one kept
  assert len(summary["unregistered"]) == 8 - summary["registered"]
  for name in ("cameras.bin", "images.bin", "points3D.bin"):
    assert (out / "sparse" / "0" / name).is_file()
  assert (out / "points.ply").read_bytes().startswith(b"ply")
  assert cv2.imread(str(out / "reprojection.png")) is not None
  assert cv2.imread(str(out / "trajectory.png")).shape == (600, 800, 3)
  assert (out / "frames" / "mask.png").is_file()  # the synthetic endoscope's field of view
  assert (out / "colmap.log").is_file()
  # quiet: COLMAP's solver messages are in the log, not on the terminal; the paths come last
  assert "Linear solver" not in captured.err and "Discarding" not in captured.err
  lines = _lines(captured.out)
  assert len(_lines(captured.out + captured.err)) <= 40
  assert re.match(rf"registered {summary['registered']}/8 frames", lines[0])
  assert lines[-1].endswith(str(out / "summary.json"))
  assert any(str(out / "sparse" / "0") in ln for ln in lines)
  # rerun: every stage is skipped (the stage files are not rewritten), same result
  stage_files = [out / "sfm" / "dense_matches.h5", out / "frames" / "images" / "00000000.png"]
  mtimes = [p.stat().st_mtime_ns for p in stage_files]
  assert reconstruct.main(argv) == 0
  assert [p.stat().st_mtime_ns for p in stage_files] == mtimes
  again = json.loads((out / "summary.json").read_text())
  assert (again["registered"], again["points"]) == (summary["registered"], summary["points"])
  assert again["camera"]["source"] == "estimated" and not again["camera"]["fixed"]
  assert again["camera"]["model"] == "SIMPLE_RADIAL" and 0 < again["camera"]["fov_deg"] < 180
  # the true camera (COLMAP's text form): the frames and matches are kept, the camera is fixed
  import numpy as np

  K = np.load(synth_video.parent / "seq" / "ground_truth.npz")["K"]
  fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5
  assert reconstruct.main(argv + ["--camera", f"PINHOLE 128 96 {fx} {fy} {cx} {cy}"]) == 0
  assert [p.stat().st_mtime_ns for p in stage_files] == mtimes
  cam = json.loads((out / "summary.json").read_text())["camera"]
  assert cam["source"] == "--camera" and cam["fixed"] and cam["model"] == "PINHOLE"
  np.testing.assert_allclose(cam["params"], [fx, fy, cx, cy], rtol=1e-9)
  rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
  np.testing.assert_allclose(rec.cameras[1].params, [fx, fy, cx, cy], rtol=1e-9)
  assert len(_registered_names(out / "sparse" / "0")) >= 7


def test_errors_are_one_line_naming_the_input(synth_video, tmp_path, capfd):
  bad_model = tmp_path / "broken.msgpack"
  bad_model.write_bytes(b"\x85\xa6params")
  (tmp_path / "broken.json").write_text('{"format_version": 1, "model": {}}')
  cases = [
    ([str(tmp_path / "none.mp4"), str(tmp_path / "o1")], r"none\.mp4: no such video file"),
    ([str(synth_video), str(tmp_path / "o2"), "--size", "100x64"], r"--size 100x64"),
    ([str(synth_video), str(tmp_path / "o3"), "--model", str(bad_model)], r"broken\.msgpack"),
    ([str(synth_video), str(tmp_path / "o4"), "--every", "0"], r"--every must be >= 1"),
    (
      [str(synth_video), str(tmp_path / "o9"), "--camera", "PINHOLE 128 96 100 100 64"],
      r"--camera 'PINHOLE 128 96 100 100 64': PINHOLE takes 4 parameters, got 3",
    ),
    (
      [str(synth_video), str(tmp_path / "o10"), "--camera", "PINHOLE 160 96 1 1 1 1"],
      r"calibrated at 160x96, the input is 128x96",
    ),
    ([str(synth_video), str(tmp_path / "o11"), "--fov", "180"], r"--fov 180.0: .* \(0, 180\)"),
    (
      [str(synth_video), str(tmp_path / "o12"), "--fov", "90", "--camera", "x.yml"],
      r"--camera and --fov: give one",
    ),
  ]
  # folders that fail while their frames are read, after OUT was made: no empty OUT is left
  frame = cv2.VideoCapture(str(synth_video)).read()[1]
  for name, images in (
    ("one", [frame]),
    ("sizes", [frame, frame, cv2.resize(frame, (96, 96))]),
    ("corrupt", [frame, b"not a png"]),
  ):
    (tmp_path / name).mkdir()
    for k, im in enumerate(images):
      f = tmp_path / name / f"{k:03d}.png"
      f.write_bytes(im) if isinstance(im, bytes) else cv2.imwrite(str(f), im)
  cases += [
    ([str(tmp_path / "one"), str(tmp_path / "o5")], r"one: 1 frame\(s\) taken"),
    ([str(tmp_path / "sizes"), str(tmp_path / "o6")], r"sizes: 002\.png is 96x96"),
    ([str(tmp_path / "corrupt"), str(tmp_path / "o7")], r"corrupt/001\.png \(corrupt"),
    ([str(synth_video), str(tmp_path / "o8"), "--mask", "none.png"], r"mask none\.png \(no such"),
    ([str(synth_video), str(tmp_path / "afile")], r"afile: exists and is not a folder"),
  ]
  (tmp_path / "afile").write_text("keep")
  for argv, pattern in cases:
    assert reconstruct.main(argv) == 2
    err = _lines(capfd.readouterr().err)
    assert len(err) == 1 and err[0].startswith("error: ") and re.search(pattern, err[0]), err
  assert not any((tmp_path / f"o{k}").exists() for k in range(1, 13))  # nothing written
  assert (tmp_path / "afile").read_text() == "keep"


def test_a_static_camera_is_an_error_before_matching(synth_video, tmp_path, capfd):
  """Every frame the same view, with sensor noise: exit 2 with one line, no model, and none of
  an earlier run's outputs left to be mistaken for this one's."""
  import numpy as np

  cap = cv2.VideoCapture(str(synth_video))
  ok, first = cap.read()
  cap.release()
  assert ok
  rng = np.random.default_rng(0)
  video = tmp_path / "static.avi"
  vw = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (128, 96))
  for _ in range(8):
    vw.write(
      np.clip(first.astype(np.int16) + rng.integers(-2, 3, first.shape), 0, 255).astype("u1")
    )
  vw.release()
  out = tmp_path / "out"
  (out / "sparse" / "0").mkdir(parents=True)
  for stale in ("summary.json", "points.ply", "trajectory.png", "sparse/0/points3D.bin"):
    (out / stale).write_text("from an earlier run")
  capfd.readouterr()
  assert reconstruct.main([str(video), str(out), "--grid-step", "4"]) == 2
  err = _lines(capfd.readouterr().err)
  assert re.match(r"error: .*out/frames: the camera does not move: .* probed", err[-1]), err
  for stale in ("summary.json", "points.ply", "trajectory.png", "sparse"):
    assert not (out / stale).exists(), stale
  assert not (out / "sfm" / "dense_matches.h5").exists()  # stopped before matching
  assert (out / "sfm" / "motion_probe.json").is_file()  # finished stages stay: reruns resume


def test_the_summary_names_the_models_not_kept(tmp_path):
  s = dict(registered=12, frames=20, size=[128, 160], points=900, track_length=4.0)
  s.update(mean_reprojection_error=0.5, total_seconds=10.0, paths=dict(frames=str(tmp_path / "f")))
  lines = reconstruct.format_summary({**s, "models": [12, 5, 3]}).splitlines()
  extra = [ln for ln in lines if "more model" in ln]
  assert len(extra) == 1 and "2 more model(s) of 5, 3 frames" in extra[0]
  assert extra[0].endswith(str(tmp_path / "sfm" / "models"))
  assert not any(
    "more model" in ln for ln in reconstruct.format_summary({**s, "models": [12]}).splitlines()
  )
  names = [f"{k:08d}.png" for k in (0, 3, 4, 5, 9, 11, 12)]
  assert reconstruct._ranges(names) == "0, 3-5, 9, 11-12" and reconstruct._ranges([]) == ""
  lines = reconstruct.format_summary({**s, "models": [12], "unregistered": names}).splitlines()
  assert [ln for ln in lines if "unregistered" in ln] == [
    f"  unregistered:  frame(s) 0, 3-5, 9, 11-12 of {tmp_path / 'f' / 'images'}"
  ]
  assert not any("unregistered" in ln for ln in reconstruct.format_summary(s).splitlines())
  cam = dict(model="SIMPLE_RADIAL", fov_deg=47.25, source="estimated", fixed=False)
  lines = reconstruct.format_summary({**s, "camera": cam, "unregistered": names}).splitlines()
  assert "  camera:        SIMPLE_RADIAL, 47.2 deg across (estimated by COLMAP); known? " in (
    "\n".join(lines)
  )
  fixed = dict(cam, model="PINHOLE", fov_deg=100.0, source="--camera", fixed=True)
  assert "  camera:        PINHOLE, 100.0 deg across (--camera, fixed)" in (
    reconstruct.format_summary({**s, "camera": fixed, "unregistered": names}).splitlines()
  )


def test_a_video_with_a_cut_gives_two_models_and_says_so(tmp_path, capfd):
  """Two development sequences one after the other (a cut): each part its own model; the
  smaller is reported, not dropped."""
  from ddl_jax.data import synthetic

  vw = cv2.VideoWriter(str(tmp_path / "cut.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (128, 96))
  for seed in (6004, 6005):
    seq = synthetic.generate_sequence(
      tmp_path / f"seq{seed}", seed=seed, frames=8, height=96, width=128, num_points=200
    )
    for f in sorted((seq / "images").iterdir()):
      vw.write(cv2.imread(str(f)))
  vw.release()
  out = tmp_path / "out"
  capfd.readouterr()
  assert reconstruct.main([str(tmp_path / "cut.avi"), str(out), "--grid-step", "4"]) == 0
  summary = json.loads((out / "summary.json").read_text())
  models = summary["models"]
  assert len(models) >= 2 and models[0] == summary["registered"] and models[1] >= 6, models
  line = [ln for ln in _lines(capfd.readouterr().out) if "more model" in ln]
  assert len(line) == 1 and line[0].endswith(str(out / "sfm" / "models")), line
  dirs = [d for d in (out / "sfm" / "models").iterdir() if d.is_dir()]
  assert len(dirs) == len(models)
  shots = [
    {int(im.name[:8]) < 8 for im in pycolmap.Reconstruction(str(d)).images.values()} for d in dirs
  ]
  assert all(len(s) == 1 for s in shots), shots  # no model holds frames of both shots
  first_shot = int(_registered_names(out / "sparse" / "0")[0][:8]) < 8  # the kept model's shot
  assert len(summary["unregistered"]) == 16 - summary["registered"]
  assert any((int(n[:8]) < 8) != first_shot for n in summary["unregistered"])  # the other shot
