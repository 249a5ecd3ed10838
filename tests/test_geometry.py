"""ddl_jax.geometry: frame transforms, cameras and projection in the pixel-centre convention."""

import numpy as np
import pycolmap
import pytest

from ddl_jax.errors import SequenceError
from ddl_jax.geometry import (
  CameraSpec,
  FrameTransform,
  backproject,
  compute_frame_transform,
  project,
  visible_projections,
)


def test_frame_transform_maps_points_and_pixels():
  t = FrameTransform((128, 192), (64, 96), (3, 5, 32, 64))
  # ours x -> (x + 0.5) / 2 - 0.5 - x0
  np.testing.assert_allclose(
    t.apply_points(np.array([[1.0, 1.0], [-0.5, -0.5]])),
    [[0.25 - 5, 0.25 - 3], [-0.5 - 5, -0.5 - 3]],
  )
  img = np.zeros((128, 192, 3), np.uint8)
  img[2 * 13 : 2 * 13 + 2, 2 * 17 : 2 * 17 + 2] = 255  # original pixels (34..35, 26..27)
  out = t.apply_image(img)
  assert out.shape == (32, 64, 3)
  assert np.argwhere(out[..., 0] == 255).tolist() == [[13 - 3, 17 - 5]]
  # the centre of that 2x2 block, ours (34.5, 26.5), maps to the processed pixel centre
  np.testing.assert_allclose(t.apply_points(np.array([34.5, 26.5])), [17 - 5, 13 - 3])


def test_crop_size_rules():
  m = np.zeros((100, 150), np.uint8)
  m[10:90, 5:140] = 1
  t = compute_frame_transform((100, 150), m, stride=32)
  assert t.crop[2:] == (96, 128)  # ceil(80/32)*32 = 96 fits; ceil(135/32)*32 = 160 > 150 -> 128
  t = compute_frame_transform((100, 150), None, stride=None)
  assert t.crop == (0, 0, 100, 150)
  t = compute_frame_transform((100, 150), m, target_size=(64, 64))
  assert t.crop[2:] == (64, 64)
  with pytest.raises(SequenceError, match="target size"):
    compute_frame_transform((100, 150), m, target_size=(128, 64))


def test_camera_from_k_round_trip_and_projection():
  K = np.array([[80.0, 0.0, 47.5], [0.0, 82.0, 31.5], [0.0, 0.0, 1.0]])
  cam = CameraSpec.from_k(K, 64, 96)
  assert cam.model == "PINHOLE" and (cam.width, cam.height) == (96, 64)
  np.testing.assert_allclose(cam.params, [80.0, 82.0, 48.0, 32.0])  # COLMAP: ours + 0.5
  np.testing.assert_allclose(cam.k_matrix(), K)
  back = CameraSpec.from_pycolmap(cam.to_pycolmap())
  assert back.model == cam.model and (back.width, back.height) == (96, 64)
  np.testing.assert_allclose(back.params, cam.params)
  rng = np.random.default_rng(0)
  xyz = np.stack([rng.uniform(-1, 1, 20), rng.uniform(-1, 1, 20), rng.uniform(2, 5, 20)], 1)
  pose = np.concatenate([np.eye(3), [[0.1], [-0.2], [0.3]]], 1)
  xy, z = project(K, pose, xyz)
  np.testing.assert_allclose(z, xyz[:, 2] + 0.3)
  np.testing.assert_allclose(cam.project(xyz + pose[:, 3]), xy, atol=1e-12)
  np.testing.assert_allclose(backproject(K, pose, xy, z), xyz, atol=1e-12)


def test_distorted_camera_projects_like_pycolmap():
  cam = CameraSpec("SIMPLE_RADIAL", 96, 64, np.array([70.0, 48.0, 32.0, 0.05]))
  pc = np.array([[0.3, -0.2, 2.0], [-0.5, 0.4, 3.0]])
  colmap = np.asarray(cam.to_pycolmap().img_from_cam(pc), np.float64)
  np.testing.assert_allclose(cam.project(pc), colmap - 0.5, atol=1e-9)
  pinhole = pycolmap.Camera(model="PINHOLE", width=96, height=64, params=[70.0, 70.0, 48.0, 32.0])
  assert not np.allclose(cam.project(pc), np.asarray(pinhole.img_from_cam(pc)) - 0.5)


def test_visible_projections_keep_rules():
  K = np.array([[50.0, 0.0, 47.5], [0.0, 50.0, 31.5], [0.0, 0.0, 1.0]])
  cam = CameraSpec.from_k(K, 64, 96)
  pose = np.eye(3, 4)
  mask = np.ones((64, 96), np.uint8)
  mask[:, :10] = 0
  # ours x = 50 X / Z + 47.5: pixel 60 (kept), 5 (outside mask), 95.6 (rounds to 96: outside)
  xs = np.array([60.0, 5.0, 95.6, 60.0])
  z = np.array([4.0, 4.0, 4.0, -4.0])  # the last one is behind the camera
  xyz = np.stack([(xs - 47.5) * np.abs(z) / 50.0, np.zeros(4), z], 1)
  keep, xy, depth = visible_projections(cam, pose, xyz, mask, 1e-6)
  assert keep.tolist() == [True, False, False, False]
  np.testing.assert_allclose(xy[:3, 0], xs[:3])
  assert np.isnan(xy[3]).all() and depth.tolist() == z.tolist()


def test_frame_transform_size_checks():
  t = FrameTransform((128, 192), (64, 96), (0, 0, 64, 96))
  with pytest.raises(SequenceError, match="does not match"):
    t.apply_image(np.zeros((100, 192, 3), np.uint8))
  with pytest.raises(SequenceError, match="does not match"):
    t.apply_mask(np.zeros((128, 100), np.uint8))
  with pytest.raises(SequenceError, match="too large"):
    compute_frame_transform((10, 10), None, downsample=20)
  with pytest.raises(SequenceError, match="mask is empty"):
    compute_frame_transform((64, 64), np.zeros((64, 64), np.uint8), downsample=2)
