"""The top view of a reconstruction (ddl_jax.sfm.evaluate.save_trajectory_view)."""

from __future__ import annotations

import numpy as np
import pytest

from ddl_jax.sfm.evaluate import _view_transform, top_view_axes


def _scene(seed=0):
  """Points on the plane z = 0 (x spread 10, y spread 3) and cameras moving along -x above it."""
  rng = np.random.default_rng(seed)
  pts = np.stack(
    [rng.uniform(-10, 10, 4000), rng.uniform(-3, 3, 4000), rng.normal(0, 0.01, 4000)], 1
  )
  pts[:20] = rng.normal(0, 1e4, (20, 3))  # a few far outliers
  centres = np.stack([np.linspace(6, -6, 12), np.full(12, 0.5), np.full(12, 0.2)], 1)
  return pts, centres


def test_the_top_view_looks_down_on_the_plane_along_the_camera_path():
  pts, centres = _scene()
  origin, axes = top_view_axes(pts, centres)
  np.testing.assert_allclose(axes @ axes.T, np.eye(2), atol=1e-9)
  assert abs(axes[0] @ [1.0, 0, 0]) > 0.999 and abs(axes[1] @ [0, 1.0, 0]) > 0.999
  assert axes[0] @ (centres[-1] - centres[0]) > 0  # the path runs left to right
  assert np.linalg.norm(origin[:2]) < 0.5


def test_the_view_fits_the_points_and_cameras_into_the_picture():
  pts, centres = _scene(1)
  to_px, axes = _view_transform(pts, centres, (800, 600))
  c = to_px(centres)
  assert np.all((c >= 0) & (c < [800, 600]))
  assert c[0, 0] < c[-1, 0] and np.all(np.diff(c[:, 0]) > 0)
  core = to_px(pts[20:])
  inside = np.all((core >= 0) & (core < [800, 600]), axis=1).mean()
  assert inside > 0.97
  # same scale along both axes (a top view, not a stretched one): 1 unit in x and in y
  p0 = to_px(np.zeros((1, 3)))
  dx = to_px(np.array([[1.0, 0, 0]])) - p0
  dy = to_px(np.array([[0, 1.0, 0]])) - p0
  assert np.linalg.norm(dx) == pytest.approx(np.linalg.norm(dy), rel=1e-2)


def test_a_model_of_two_cameras_and_no_points_still_has_a_view():
  centres = np.array([[0.0, 0, 0], [1.0, 0.5, 0]])
  origin, axes = top_view_axes(np.zeros((0, 3)), centres)
  assert axes.shape == (2, 3) and np.allclose(axes @ axes.T, np.eye(2))
  c = _view_transform(np.zeros((0, 3)), centres, (800, 600))[0](centres)
  assert np.all(np.isfinite(c)) and np.all((c >= 0) & (c <= [800, 600]))
  origin, axes = top_view_axes(np.zeros((0, 3)), centres[:1])  # one camera
  assert axes.shape == (2, 3)
