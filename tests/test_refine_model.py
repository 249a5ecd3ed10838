"""Keypoint adjustment of a COLMAP model's tracks after mapping (`ddl_jax.sfm.refine_model`)."""

import numpy as np
import pycolmap
import pytest
from test_refine import H, W, smooth_maps

from ddl_jax.sfm.refine_model import adjust_model, track_graph

F, DEPTH = 40.0, 10.0
CENTRES = np.array([(0.0, 0.0), (0.1, -0.07), (-0.12, 0.09)])  # camera centres (x, y), z = 0


def _plane_model():
  """Three cameras translated parallel to the plane z = DEPTH, looking at it: image k is image 0
  shifted by -F c_k / DEPTH px, so `smooth_maps(F c / DEPTH)` are its consistent maps. The
  observations are the true projections rounded to pixel centres. -> (rec, truth per image
  (K, 2) COLMAP coordinates, in points2D order)."""
  rec = pycolmap.Reconstruction()
  rec.add_camera_with_trivial_rig(
    pycolmap.Camera(camera_id=1, model="PINHOLE", width=W, height=H, params=[F, F, W / 2, H / 2])
  )
  gx, gy = np.meshgrid(np.linspace(-1.3, 1.3, 7), np.linspace(-0.9, 0.9, 5))
  xyz = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, DEPTH)], 1)
  truth = [F * (xyz[:, :2] - c) / DEPTH + [W / 2, H / 2] for c in CENTRES]
  for k, (c, t) in enumerate(zip(CENTRES, truth)):
    obs = np.floor(t) + 0.5  # the pixel centre the true projection falls in
    img = pycolmap.Image(name=f"{k:02d}.png", keypoints=obs, camera_id=1, image_id=k + 1)
    pose = np.hstack([np.eye(3), -np.array([[c[0]], [c[1]], [0.0]])])
    rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(pose))
  for p in range(len(xyz)):
    track = pycolmap.Track([pycolmap.TrackElement(k + 1, p) for k in range(len(CENTRES))])
    rec.add_point3D(xyz[p], track)
  return rec, truth


def test_track_graph_joins_the_observations_of_each_point():
  rec, truth = _plane_model()
  order, kps, rows, where = track_graph(rec)
  assert order == ["00.png", "01.png", "02.png"] and [len(k) for k in kps] == [35, 35, 35]
  # each point: 0-1, 0-2, 1-2 (the next two in frame order)
  assert len(rows) == 3 * 35 and set(map(tuple, rows[:, [0, 2]])) == {(0, 1), (0, 2), (1, 2)}
  assert (rows[:, 1] == rows[:, 3]).all()  # the same point: the same index here
  np.testing.assert_array_equal(kps[1], np.floor(truth[1]))  # pixel-centre integers
  np.testing.assert_array_equal(where[2], np.arange(35))


def test_adjusted_observations_agree_with_the_true_displacements(tmp_path):
  rec, truth = _plane_model()
  maps = smooth_maps(F * CENTRES / DEPTH).astype(np.float32)
  calls = []

  def features(name):
    calls.append(name)
    return maps[int(name[:2])]

  stats = adjust_model(rec, features, max_reproj_error=4.0, log_path=tmp_path / "colmap.log")
  assert "Bundle adjustment report" in (tmp_path / "colmap.log").read_text()
  assert sorted(calls) == ["00.png", "01.png", "02.png"]
  obs = [np.array([p.xy for p in rec.images[k + 1].points2D]) for k in range(3)]
  for k in (1, 2):  # displacements against image 0 (each track's root stays where it was)
    before = np.abs((np.floor(truth[k]) - np.floor(truth[0])) - (truth[k] - truth[0])).max()
    after = np.abs((obs[k] - obs[0]) - (truth[k] - truth[0])).max()
    assert before > 0.3 and after < 0.05, (k, before, after)
  assert stats["observations"] == 105 and stats["edges"] == 105
  assert stats["reprojection_after"] < 0.5 * stats["reprojection_before"]
  assert stats["points_after"] == stats["points_before"] == 35
  assert 0 < stats["mean_shift"] <= stats["max_shift"] <= 2.0 + 1e-5
  # the bundle adjustment kept the translation-only motion (rotations stay the identity)
  for k in range(3):
    r = rec.images[k + 1].cam_from_world().rotation.matrix()
    assert np.abs(r - np.eye(3)).max() < 1e-2


def test_an_empty_model_is_a_clear_error():
  rec = pycolmap.Reconstruction()
  with pytest.raises(ValueError, match="0 registered images and 0 points: nothing to adjust"):
    adjust_model(rec, lambda n: None)
  with pytest.raises(ValueError, match="conf must be a RefineConf"):
    adjust_model(_plane_model()[0], lambda n: None, conf={"max_shift": 1})
