"""Tests for the textured-planes sequence renderer (tiny sizes, a few seconds)."""

import json
import pathlib

import cv2
import numpy as np
import pycolmap
import pytest

from ddl_jax.data.synthetic import dense_correspondences, intrinsics
from ddl_jax.data.synthetic import planes as P
from ddl_jax.data.synthetic import planes_textures as T

H, W, N = 48, 64, 6


def _gen(path, seed=3, preset="slow", frames=N, textures="procedural", **kw):
  kw = dict(height=H, width=W, num_points=200) | kw
  return P.generate_planes_sequence(path, seed, preset, frames, textures=textures, **kw)


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
  return _gen(tmp_path_factory.mktemp("planes") / "seq")


def _gt(seq_dir):
  with np.load(seq_dir / "ground_truth.npz") as z:
    return z["K"], z["cam_from_world"], [str(n) for n in z["names"]]


def _image(seq_dir, k):
  return cv2.cvtColor(cv2.imread(str(seq_dir / "images" / f"{k:08d}.png")), cv2.COLOR_BGR2RGB)


def _files(root):
  return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _textured(rng, size=160):
  """A textured, non-periodic test photo (size, size, 3) uint8."""
  return T.procedural_texture(rng, size)


def test_layout(seq):
  names = [f"{k:08d}.png" for k in range(N)]
  assert sorted(p.name for p in (seq / "images").iterdir()) == names
  assert sorted(p.name for p in (seq / "depth").iterdir()) == [n[:-4] + ".npy" for n in names]
  assert not (seq / "mask.png").exists()
  img = cv2.imread(str(seq / "images" / names[0]), cv2.IMREAD_UNCHANGED)
  assert img.shape == (H, W, 3) and img.dtype == np.uint8 and img.std() > 10
  d = np.load(seq / "depth" / "00000000.npy")
  assert d.dtype == np.float32 and d.shape == (H, W) and np.all(d > 0.5) and np.all(d < 30)
  K, poses, gt_names = _gt(seq)
  assert K.shape == (3, 3) and poses.shape == (N, 3, 4) and gt_names == names
  r = poses[:, :, :3]
  assert np.allclose(r @ r.transpose(0, 2, 1), np.eye(3), atol=1e-9)
  meta = json.loads((seq / "meta.json").read_text())
  assert meta["format_version"] == P.FORMAT_VERSION and meta["seed"] == 3
  assert meta["preset"] == "slow" and meta["textures"]["source"] == "procedural"
  assert meta["num_points"] == 200
  rec = pycolmap.Reconstruction(str(seq / "sparse" / "0"))
  assert rec.num_images() == N and rec.num_points3D() == 200
  cam = rec.cameras[1]
  assert np.allclose(cam.params, [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5])
  assert not list(seq.parent.glob(".seq.tmp-*"))


def test_deterministic(seq, tmp_path):
  again = _gen(tmp_path / "again")
  assert _files(again) == _files(seq)
  other = _gen(tmp_path / "other", seed=4)
  assert not np.array_equal(_image(other, 0), _image(seq, 0))


def test_true_points_project_to_observations(seq):
  K, poses, _ = _gt(seq)
  rec = pycolmap.Reconstruction(str(seq / "sparse" / "0"))
  errs, depth_errs = [], []
  for p in rec.points3D.values():
    assert p.track.length() >= 2
    for e in p.track.elements:
      xy = rec.image(e.image_id).points2D[e.point2D_idx].xy - 0.5
      pose = poses[e.image_id - 1]
      cam = pose[:, :3] @ p.xyz + pose[:, 3]
      errs.append(np.abs(K[:2, :2] @ (cam[:2] / cam[2]) + K[:2, 2] - xy).max())
      depth = np.load(seq / "depth" / f"{e.image_id - 1:08d}.npy")
      ix, iy = np.rint(xy).astype(int)
      depth_errs.append(abs(depth[iy, ix] - cam[2]) / cam[2])
  assert max(errs) < 1e-6
  assert np.median(depth_errs) < 0.01  # every observation lies on the surface seen there


def test_dense_correspondences_match_geometry(seq):
  """dense_correspondences (depth-based) == independent ray casting into the true scene."""
  K, poses, _ = _gt(seq)
  scene, scene_poses, _ = P.build_planes_scene(3, "slow", N, "procedural")
  assert np.array_equal(scene_poses, poses)
  i, j = 0, N - 1
  pts, valid = dense_correspondences(seq, i, j)
  assert valid.mean() > 0.6
  ys, xs = np.nonzero(valid)
  pix = np.stack([xs, ys], 1).astype(float)
  origin, dirs = P._rays(K, poses[i], pix)
  t, q = P.cast_rays(scene, origin, dirs)
  xyz = origin + t[:, None] * dirs
  cam = xyz @ poses[j][:, :3].T + poses[j][:, 3]
  proj = cam[:, :2] / cam[:, 2:] * K[[0, 1], [0, 1]] + K[:2, 2]
  assert np.abs(proj - pts[ys, xs]).max() < 1e-3
  # the point is what camera j sees there (not hidden behind another face)
  cj, dj = P._rays(K, poses[j], proj)
  tj, qj = P.cast_rays(scene, cj, dj)
  assert np.mean(np.abs(tj - cam[:, 2]) < 1e-3 * cam[:, 2]) > 0.99
  # the rendered appearance follows the surface: colours agree at corresponding pixels
  a, b = _image(seq, i).astype(np.float32), _image(seq, j).astype(np.float32)
  at = cv2.remap(b, pts[..., 0], pts[..., 1], cv2.INTER_LINEAR)
  same = np.abs(a - at)[valid].mean()
  shifted = np.abs(a - np.roll(at, 5, axis=1))[valid].mean()
  assert same < 12 and same < 0.6 * shifted


def test_presets_motion(tmp_path):
  def centres(preset, frames=40):
    poses = P.build_planes_scene(5, preset, frames, "procedural")[1]
    return np.stack([-p[:, :3].T @ p[:, 3] for p in poses]), poses

  c, _ = centres("slow")
  step = np.linalg.norm(np.diff(c, axis=0), axis=1)
  assert 0.015 < step.mean() < 0.04 and step.min() > 0.005
  c, poses = centres("pause")
  step = np.linalg.norm(np.diff(c, axis=0), axis=1)
  still = np.flatnonzero(step == 0)
  assert len(still) >= 5 and np.all(np.diff(still) == 1)  # one pause of >= 6 identical poses
  assert np.array_equal(poses[still[0]], poses[still[-1] + 1])
  assert step[: still[0] - 2].min() > 0.005 and step[still[-1] + 3 :].min() > 0.005
  scene, poses, _ = P.build_planes_scene(5, "planar", 10, "procedural")
  K = intrinsics(H, W, 60.0)
  _, depth = P.render_planes_frame(scene, K, poses[0], H, W)
  wall = scene.origin[0, 2]
  assert np.mean(np.abs(depth - wall) < 0.3 * wall) > 0.7 and np.median(depth) > 6.0
  # paused frames are nearly identical images; moving frames are not identical
  seq = _gen(tmp_path / "pause", preset="pause", frames=10, num_points=50)
  c = np.stack([-p[:, :3].T @ p[:, 3] for p in _gt(seq)[1]])
  k = int(np.flatnonzero(np.linalg.norm(np.diff(c, axis=0), axis=1) == 0)[0])
  a, b = _image(seq, k).astype(np.float32), _image(seq, k + 1).astype(np.float32)
  smooth = np.abs(cv2.GaussianBlur(a, (0, 0), 2.0) - cv2.GaussianBlur(b, (0, 0), 2.0))
  assert np.abs(a - b).mean() > 0 and smooth.mean() < 2.5  # noise and exposure only


def test_reserved_photos_never_used(tmp_path):
  rng = np.random.default_rng(0)
  folder = tmp_path / "photos"
  folder.mkdir()
  reserved = ["graf1.png", "Graf3.PNG", "aloeL.jpg", "leuvenA.jpg", "building.jpg"]
  reserved += ["fruits.jpg", "motorcycle_left.png", "MOTORCYCLE_right.png"]
  for name in reserved + ["ok_a.png", "ok_b.jpg"]:
    cv2.imwrite(str(folder / name), _textured(rng))
  (folder / "H1to3p.xml").write_text("<opencv_storage/>\n")
  assert all(T.is_reserved_texture(folder / n) for n in reserved + ["H1to3p.xml", "graf1.png.gz"])
  assert not T.is_reserved_texture(folder / "ok_a.png")
  assert [p.name for p in T.list_texture_photos([folder])] == ["ok_a.png", "ok_b.jpg"]
  seq = _gen(tmp_path / "seq", frames=2, textures=folder, num_points=20)
  info = json.loads((seq / "meta.json").read_text())["textures"]
  assert info["source"] == "photos" and set(info["files"]) == {"ok_a.png", "ok_b.jpg"}
  only_reserved = tmp_path / "reserved"
  only_reserved.mkdir()
  for name in reserved:
    cv2.imwrite(str(only_reserved / name), _textured(rng))
  with pytest.raises(ValueError, match="no usable"):
    _gen(tmp_path / "bad", frames=2, textures=only_reserved)
  # whatever folders are found on this machine, no reserved file is listed
  assert not any(T.is_reserved_texture(p) for p in T.list_texture_photos(T.default_photo_folders()))


def test_flat_or_periodic_photos_rejected():
  flat = np.full((200, 200, 3), 120, np.uint8)
  board = np.kron((np.indices((10, 10)).sum(0) % 2) * 255, np.ones((20, 20)))
  board = np.repeat(board[..., None], 3, 2).astype(np.uint8)
  assert not T.texture_quality_ok(flat) and not T.texture_quality_ok(board)
  assert T.texture_quality_ok(_textured(np.random.default_rng(1), 200))


def test_bad_arguments(tmp_path):
  with pytest.raises(ValueError, match="preset"):
    _gen(tmp_path / "a", preset="fast")
  with pytest.raises(ValueError, match="frames"):
    _gen(tmp_path / "b", preset="pause", frames=4)
  with pytest.raises(ValueError, match="textures"):
    _gen(tmp_path / "c", textures=tmp_path / "missing")
  (tmp_path / "full").mkdir()
  (tmp_path / "full" / "x").write_text("x")
  with pytest.raises(FileExistsError):
    _gen(tmp_path / "full")
  with pytest.raises(SystemExit) as e:
    P.main([str(tmp_path / "d"), "--seed", "0", "--height", "8"])
  assert e.value.code == 2 and not (tmp_path / "d").exists()
  assert not list(tmp_path.glob(".*.tmp-*"))


def test_cli(tmp_path, capsys):
  out = tmp_path / "cli"
  argv = [str(out), "--seed", "1", "--preset", "planar", "--frames", "2", "--height", "32"]
  assert P.main(argv + ["--width", "40", "--textures", "procedural", "--num-points", "10"]) == 0
  assert "wrote" in capsys.readouterr().out
  assert json.loads((out / "meta.json").read_text())["preset"] == "planar"
  assert pathlib.Path(out / "sparse" / "0" / "points3D.bin").is_file()


@pytest.mark.parametrize("preset, seed", [("slow", 0), ("planar", 0), ("pause", 1)])
def test_video_conf_registers_every_frame(preset, seed, tmp_path):
  """SfMConf.named("video") on each geometry of the test bed: every frame registered, with
  the true rotations (oracle descriptor: ground-truth matches, so the pairs and the mapper's
  initialisation are what is tested). The former video conf (2-px grid, pairs at most 3
  apart) made no model on the slow preset at this size (seed 1, 14 frames)."""
  from sfm_toy import oracle_describe_fn

  from ddl_jax.sfm import SfMConf, run_sfm

  frames = 16
  seq = _gen(tmp_path / "seq", seed=seed, preset=preset, frames=frames, height=60, width=80)
  # one COLMAP thread: deterministic; a 4-px grid on frames this small (the pairs are the default's)
  conf = SfMConf.named("video").replace(num_threads=1, keypoints=dict(grid_step=4))
  st = run_sfm(
    seq,
    tmp_path / "out",
    "dense",
    conf,
    oracle_describe_fn(seq),
    descriptor_tag="oracle",
    export=False,
    progress=False,
  )
  assert st["registered"] == frames, st["mapping_init"]
  assert st["rotation_error_deg_rotation_aligned"] < 2.0
