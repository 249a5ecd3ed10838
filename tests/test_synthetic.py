"""Tests for the synthetic endoscopy sequence generator (tiny sizes, a few seconds)."""

import json
import pathlib
import subprocess
import sys

import cv2
import numpy as np
import pycolmap
import pytest

from ddl_jax.data import synthetic as syn
from ddl_jax.geometry import backproject, project
from ddl_jax.sequences import load_ground_truth

H, W, N = 64, 80, 5
REPO = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
  return syn.generate_sequence(
    tmp_path_factory.mktemp("syn") / "seq", seed=3, frames=N, height=H, width=W, num_points=300
  )


def _model(seq_dir):
  """(reconstruction, xyz (P, 3), ids (P,), vis (P, N) bool, obs (P, N, 2) COLMAP xy)."""
  rec = pycolmap.Reconstruction(str(seq_dir / "sparse" / "0"))
  ids = np.array(sorted(rec.points3D))
  xyz = np.array([rec.points3D[i].xyz for i in ids])
  vis = np.zeros((len(ids), N), bool)
  obs = np.full((len(ids), N, 2), np.nan)
  for k, i in enumerate(ids):
    for e in rec.points3D[i].track.elements:
      vis[k, e.image_id - 1] = True
      obs[k, e.image_id - 1] = rec.image(e.image_id).points2D[e.point2D_idx].xy
  return rec, xyz, ids, vis, obs


def _bilinear2(field, xy):
  """Bilinear lookup of field (H, W, C) at xy (2,) inside [0, W-1] x [0, H-1]."""
  x0 = min(int(np.floor(xy[0])), field.shape[1] - 2)
  y0 = min(int(np.floor(xy[1])), field.shape[0] - 2)
  fx, fy = xy[0] - x0, xy[1] - y0
  q = field[y0 : y0 + 2, x0 : x0 + 2].astype(np.float64)
  return (q[0, 0] * (1 - fx) + q[0, 1] * fx) * (1 - fy) + (q[1, 0] * (1 - fx) + q[1, 1] * fx) * fy


def test_layout(seq):
  names = [f"{k:08d}.png" for k in range(N)]
  assert sorted(p.name for p in (seq / "images").iterdir()) == names
  assert sorted(p.name for p in (seq / "depth").iterdir()) == [n[:-4] + ".npy" for n in names]
  img = cv2.imread(str(seq / "images" / names[0]), cv2.IMREAD_UNCHANGED)
  assert img.shape == (H, W, 3) and img.dtype == np.uint8
  mask = cv2.imread(str(seq / "mask.png"), cv2.IMREAD_UNCHANGED)
  assert mask.shape == (H, W) and set(np.unique(mask)) == {0, 255}
  assert mask[H // 2, W // 2] == 255 and mask[0, 0] == 0
  assert np.all(img[mask == 0] == 0)
  d = np.load(seq / "depth" / "00000000.npy")
  assert d.dtype == np.float32 and d.shape == (H, W)
  assert np.all(d[mask == 0] == 0) and (d[mask > 0] > 0).mean() > 0.99
  gt = load_ground_truth(seq)
  assert (
    gt["K"].shape == (3, 3) and gt["cam_from_world"].shape == (N, 3, 4) and gt["names"] == names
  )
  r = gt["cam_from_world"][:, :, :3]
  assert np.allclose(r @ r.transpose(0, 2, 1), np.eye(3), atol=1e-9)
  meta = json.loads((seq / "meta.json").read_text())
  assert meta["format_version"] == syn.FORMAT_VERSION and meta["seed"] == 3
  assert meta["num_points"] == 300
  assert not list(seq.parent.glob(".seq.tmp-*"))


def test_looks_like_endoscopy(seq):
  """Reddish, smooth, dark far lumen and bright near wall inside the FOV."""
  img = cv2.cvtColor(cv2.imread(str(seq / "images" / "00000002.png")), cv2.COLOR_BGR2RGB).astype(
    float
  )
  inside = cv2.imread(str(seq / "mask.png"), 0) > 0
  mean = img[inside].mean(0)
  assert mean[0] > mean[1] * 1.2 and mean[0] > mean[2] * 1.2
  lum = img[inside].mean(1)
  assert np.percentile(lum, 95) - np.percentile(lum, 5) > 60


def test_colmap_model_matches_ground_truth(seq):
  rec, xyz, ids, vis, obs = _model(seq)
  gt = load_ground_truth(seq)
  K, poses = gt["K"], gt["cam_from_world"]
  cam = rec.cameras[1]
  assert cam.model == pycolmap.CameraModelId.PINHOLE and (cam.width, cam.height) == (W, H)
  assert np.allclose(cam.params, [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5])
  assert rec.num_images() == N and len(ids) == 300
  for f in range(N):
    image = rec.image(f + 1)
    assert image.name == gt["names"][f]
    assert np.allclose(image.cam_from_world().matrix(), poses[f], atol=1e-9)
  assert vis.sum(1).min() >= 2
  for f in range(N):
    rows = np.flatnonzero(vis[:, f])
    ours, z = project(K, poses[f], xyz[rows])
    assert np.all(z > 0)
    np.testing.assert_allclose(obs[rows, f], ours + 0.5, atol=1e-6)  # COLMAP xy = ours + 0.5
    # pycolmap's own projection agrees with the stored observations
    image = rec.image(f + 1)
    col = np.array([image.project_point(p) for p in xyz[rows[:20]]])
    np.testing.assert_allclose(col, obs[rows[:20], f], atol=1e-6)
    # and observations are attached to the image with the right 3D ids
    attached = {p.point3D_id for p in image.points2D if p.has_point3D()}
    assert attached == set(ids[rows].tolist())


def test_model_correspondences_match_dense(seq):
  _, xyz, _, vis, obs = _model(seq)
  checked = 0
  for i in range(N):
    for j in range(N):
      if i == j:
        continue
      pts, valid = syn.dense_correspondences(seq, i, j)
      assert pts.shape == (H, W, 2) and pts.dtype == np.float32 and valid.dtype == bool
      both = np.flatnonzero(vis[:, i] & vis[:, j])
      n_valid = 0
      for k in both:
        a, b = obs[k, i] - 0.5, obs[k, j] - 0.5
        x0, y0 = np.minimum(np.floor(a).astype(int), [W - 2, H - 2])
        if not valid[y0 : y0 + 2, x0 : x0 + 2].all():
          continue
        n_valid += 1
        assert np.abs(_bilinear2(pts, a) - b).max() < 0.5
      checked += n_valid
      assert n_valid >= 0.7 * len(both)
  assert checked > 500


def test_dense_correspondences_identity_and_depth(seq):
  pts, valid = syn.dense_correspondences(seq, 2, 2)
  depth = np.load(seq / "depth" / "00000002.npy")
  assert np.array_equal(valid, depth > 0)
  ys, xs = np.nonzero(valid)
  np.testing.assert_allclose(pts[ys, xs], np.stack([xs, ys], 1), atol=1e-3)
  assert np.all(pts[~valid] == -1)
  # i -> j: the reprojected z agrees with frame j's depth where valid
  gt = load_ground_truth(seq)
  pts, valid = syn.dense_correspondences(seq, 0, 3, occlusion_tol=0.01)
  d0 = np.load(seq / "depth" / "00000000.npy").astype(np.float64)
  d3 = np.load(seq / "depth" / "00000003.npy").astype(np.float64)
  ys, xs = np.nonzero(valid)
  X = backproject(gt["K"], gt["cam_from_world"][0], np.stack([xs, ys], 1).astype(float), d0[ys, xs])
  xy, z = project(gt["K"], gt["cam_from_world"][3], X)
  np.testing.assert_allclose(xy, pts[ys, xs], atol=1e-3)
  near = np.rint(xy).astype(int)
  assert np.median(np.abs(d3[near[:, 1], near[:, 0]] - z) / z) < 0.01
  with pytest.raises(IndexError):
    syn.dense_correspondences(seq, 0, N)


def _ray_cast_ratio(scene, pose, u_cam, xyz):
  """First wall hit along the ray camera -> point, as a fraction of the point's distance (N,)."""
  centre = -pose[:, :3].T @ pose[:, 3]
  ray = xyz - centre
  dist = np.linalg.norm(ray, axis=1)
  t_hit, _ = syn.march(scene, centre, ray / dist[:, None], float(u_cam), step_scale=0.3)
  return t_hit / dist


def _in_fov(K, pose, mask, xyz):
  """Projections (N, 2), z (N,), and in-front-and-inside-image-and-mask flags (N,)."""
  xy, z = project(K, pose, xyz)
  inb = (z > 0) & np.all((xy >= -1e-6) & (xy <= [W - 1 + 1e-6, H - 1 + 1e-6]), 1)
  ix, iy = np.clip(np.rint(np.nan_to_num(xy)), 0, [W - 1, H - 1]).astype(int).T
  return xy, z, inb & (mask[iy, ix] > 0)


def _neighbour_depths(depth, xy):
  """Depths (N, 4) of the 4 pixels around each xy (N, 2) inside the image."""
  x0, y0 = np.minimum(np.floor(xy).astype(int), [W - 2, H - 2]).T
  return np.stack([depth[y0, x0], depth[y0 + 1, x0], depth[y0, x0 + 1], depth[y0 + 1, x0 + 1]], 1)


def _clearly_hidden(ratio, depth, xy, z):
  """Ray blocked well before the point and all 4 neighbouring depths well in front of it."""
  return (ratio < 0.97) & np.all(_neighbour_depths(depth, xy) < 0.97 * z[:, None], 1)


def test_tracks_are_occlusion_correct(seq):
  """Model tracks checked against an independent ray cast from each camera to each point."""
  meta = json.loads((seq / "meta.json").read_text())
  scene, poses, u_cam = syn.build_scene(meta["seed"], N, meta["texture_scarcity"], meta["speed"])
  gt = load_ground_truth(seq)
  np.testing.assert_allclose(poses, gt["cam_from_world"])
  _, xyz, _, vis, obs = _model(seq)
  mask = cv2.imread(str(seq / "mask.png"), 0)
  for f in range(N):
    depth = np.load(seq / "depth" / f"{f:08d}.npy").astype(np.float64)
    xy, z, inb = _in_fov(gt["K"], poses[f], mask, xyz)
    rows = np.flatnonzero(inb)
    ratio = _ray_cast_ratio(scene, poses[f], u_cam[f], xyz[rows])
    assert not np.any(vis[rows[ratio < 0.97], f]), "a point hidden behind the wall is in a track"
    assert np.all(np.abs(ratio[vis[rows, f]] - 1) < 1e-4)
    # every observation is in the image and mask and agrees with the depth map
    obs_rows = np.flatnonzero(vis[:, f])
    assert set(obs_rows) <= set(rows)
    d, ok = syn.sample_bilinear(depth, obs[obs_rows, f] - 0.5)
    assert ok.all() and np.all(np.abs(d - z[obs_rows]) <= 0.01 * z[obs_rows])
    # unoccluded and on a smooth depth patch -> in the track
    nb = _neighbour_depths(depth, xy[rows])
    smooth = np.all(np.abs(nb - z[rows, None]) < 0.003 * z[rows, None], 1)
    assert np.all(vis[rows[(np.abs(ratio - 1) < 1e-4) & smooth], f])


def test_visibility_handles_points_behind_folds(seq):
  """Dense probe: surface seen by the last frame, tested for visibility in the first one.

  Some of it is hidden behind folds / the bending wall from frame 0; those points
  project inside frame 0 and in front of it, so only the depth test removes them.
  """
  meta = json.loads((seq / "meta.json").read_text())
  scene, poses, u_cam = syn.build_scene(meta["seed"], N, meta["texture_scarcity"], meta["speed"])
  K, mask = syn.intrinsics(H, W), cv2.imread(str(seq / "mask.png"), 0)
  d_src = np.load(seq / "depth" / f"{N - 1:08d}.npy").astype(np.float64)
  d_0 = np.load(seq / "depth" / "00000000.npy").astype(np.float64)
  ys, xs = np.nonzero(d_src > 0)
  xyz = backproject(K, poses[N - 1], np.stack([xs, ys], 1).astype(float), d_src[ys, xs])
  xy, z, inb = _in_fov(K, poses[0], mask, xyz)
  xy, z, xyz = xy[inb], z[inb], xyz[inb]
  _, vis = syn.visible_in(K, poses[0], d_0, mask, xyz)
  ratio = _ray_cast_ratio(scene, poses[0], u_cam[0], xyz)
  hidden = _clearly_hidden(ratio, d_0, xy, z)
  assert hidden.sum() >= 5, (
    "no occluded probe point: the test could not catch a missing occlusion test"
  )
  assert not np.any(vis & hidden)
  assert not np.any(vis & (ratio < 0.97))
  assert vis[np.abs(ratio - 1) < 1e-4].mean() > 0.8


def test_visible_in_rejects_occluded_point():
  K = syn.intrinsics(40, 50)
  pose = np.concatenate([np.eye(3), np.zeros((3, 1))], 1)
  mask = np.full((40, 50), 255, np.uint8)
  point = backproject(K, pose, np.array([[20.0, 15.0]]), np.array([2.0]))
  _, ok = syn.visible_in(K, pose, np.full((40, 50), 2.0, np.float32), mask, point)
  assert ok.all()
  _, ok = syn.visible_in(K, pose, np.full((40, 50), 1.0, np.float32), mask, point)  # fold in front
  assert not ok.any()
  mask[15, 20] = 0
  _, ok = syn.visible_in(K, pose, np.full((40, 50), 2.0, np.float32), mask, point)
  assert not ok.any()


def _files(root):
  return {
    p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
  }


def test_deterministic(tmp_path):
  kw = dict(frames=3, height=40, width=48, num_points=60)
  a = _files(syn.generate_sequence(tmp_path / "a", 7, **kw))
  b = _files(syn.generate_sequence(tmp_path / "b", 7, **kw))
  assert a.keys() == b.keys() and "sparse/0/points3D.bin" in a
  assert all(a[k] == b[k] for k in a), [k for k in a if a[k] != b[k]]
  c = _files(syn.generate_sequence(tmp_path / "c", 8, **kw))
  assert c["images/00000000.png"] != a["images/00000000.png"]
  assert c["depth/00000001.npy"] != a["depth/00000001.npy"]


def test_texture_scarcity_controls_contrast():
  scene_rich, _, _ = syn.build_scene(3, 5, texture_scarcity=0.0)
  scene_poor, _, _ = syn.build_scene(3, 5, texture_scarcity=1.0)
  p = np.random.default_rng(0).uniform(-2, 2, size=(4000, 3))
  rich, _ = syn.tissue_albedo(scene_rich, p)
  poor, _ = syn.tissue_albedo(scene_poor, p)
  assert rich.std(0).mean() > 3 * poor.std(0).mean() > 0
  assert np.array_equal(syn.tissue_albedo(scene_rich, p)[0], rich)  # function of the 3D point only


def test_sfm_noise(tmp_path):
  seq = syn.generate_sequence(
    tmp_path / "n", 2, frames=4, height=40, width=48, num_points=100, sfm_noise=True
  )
  meta = json.loads((seq / "meta.json").read_text())
  rec = pycolmap.Reconstruction(str(seq / "sparse" / "0"))
  gt = load_ground_truth(seq)
  outliers = meta["outlier_point3D_ids"]
  assert meta["sfm_noise"] and len(outliers) >= 1 and rec.num_points3D() == 100 + len(outliers)
  for f in range(4):
    m = rec.image(f + 1).cam_from_world().matrix()
    dr = m[:, :3] @ gt["cam_from_world"][f, :, :3].T
    angle = np.degrees(np.arccos(np.clip((np.trace(dr) - 1) / 2, -1, 1)))
    assert 0 < angle < 2.0
  errors = {}
  for pid, pt in rec.points3D.items():
    e = pt.track.elements[0]
    im = rec.image(e.image_id)
    errors[pid] = np.linalg.norm(im.project_point(pt.xyz) - im.points2D[e.point2D_idx].xy)
  inl = [v for k, v in errors.items() if k not in outliers]
  assert 0 < np.median(inl) < 5 and np.median([errors[k] for k in outliers]) > 3 * np.median(inl)


def test_bad_arguments(tmp_path):
  for kw in (
    dict(frames=1),
    dict(height=16),
    dict(width=31),
    dict(texture_scarcity=1.5),
    dict(num_points=-1),
    dict(seed=-3),
    dict(frames=2.5),
  ):
    args = dict(seed=0, frames=3, height=40, width=48, num_points=10) | kw
    with pytest.raises(ValueError, match=next(iter(kw)).split("_")[0]):
      syn.generate_sequence(tmp_path / "x", **args)
  assert not (tmp_path / "x").exists()
  busy = tmp_path / "busy"
  busy.mkdir()
  (busy / "keep.txt").write_text("x")
  with pytest.raises(FileExistsError, match="not empty"):
    syn.generate_sequence(busy, 0, frames=2, height=32, width=32, num_points=5)
  syn.generate_sequence(busy, 0, frames=2, height=32, width=32, num_points=5, overwrite=True)
  assert not (busy / "keep.txt").exists() and (busy / "meta.json").exists()


def test_crash_leaves_no_partial_sequence(tmp_path, monkeypatch):
  calls = []

  def broken(*args, **kwargs):
    calls.append(1)
    if len(calls) > 1:
      raise RuntimeError("boom")
    return real(*args, **kwargs)

  real = syn.render_frame
  monkeypatch.setattr(syn.sequence, "render_frame", broken)  # as generate_sequence calls it
  with pytest.raises(RuntimeError, match="boom"):
    syn.generate_sequence(tmp_path / "crash", 0, frames=3, height=32, width=40, num_points=5)
  assert list(tmp_path.iterdir()) == []


def test_cli_and_preview(tmp_path, capsys):
  out, png = tmp_path / "cli", tmp_path / "pair.png"
  args = [
    "--out",
    str(out),
    "--seed",
    "4",
    "--frames",
    "3",
    "--height",
    "40",
    "--width",
    "48",
    "--num-points",
    "40",
    "--preview",
    str(png),
  ]
  r = subprocess.run(
    [sys.executable, "-m", "ddl_jax.data.synthetic"] + args,
    cwd=REPO,
    capture_output=True,
    text=True,
    timeout=120,
  )
  assert r.returncode == 0, r.stderr
  img = cv2.imread(str(png))
  assert img is not None and img.shape == (80, 192, 3)
  with pytest.raises(SystemExit) as e:
    syn.main(args)
  assert e.value.code == 2 and "not empty" in capsys.readouterr().err
  with pytest.raises(SystemExit) as e:
    syn.main(["--out", str(tmp_path / "b"), "--seed", "0", "--frames", "1"])
  assert e.value.code == 2 and "frames must be" in capsys.readouterr().err
  assert not (tmp_path / "b").exists()
