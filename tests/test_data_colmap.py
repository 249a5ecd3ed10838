"""Training sequences from COLMAP folders: exact correspondences, pixel-centre convention,
downsample/crop, outlier pruning and clear errors on bad input."""

import shutil

import cv2
import numpy as np
import pycolmap
import pytest
from data_helpers import expected_observations, make_sequence

from ddl_jax.data.colmap import ProcessingConfig, load_sequence, load_sequences
from ddl_jax.data.pairs import common_points
from ddl_jax.errors import ConfigError, SequenceError


def observed(seq):
  """{(frame, colmap point id): (x, y)} of a loaded sequence."""
  out = {}
  for k in range(seq.num_frames):
    pidx, xy, _ = seq.observations(k)
    for p, q in zip(pidx, xy):
      out[(k, int(seq.point_ids[p]))] = tuple(q)
  return out


def assert_same_observations(got, exp):
  assert set(got) == set(exp)
  for key in exp:
    np.testing.assert_allclose(got[key], exp[key], rtol=0, atol=1e-9)


@pytest.mark.parametrize(
  "fmt,legacy", [("bin", False), ("txt", False), ("bin", True), ("txt", True)]
)
def test_roundtrip_exact_correspondences(tmp_path, fmt, legacy):
  gt = make_sequence(tmp_path, fmt=fmt, legacy=legacy)
  seq = load_sequence(gt["dir"])
  assert seq.num_frames == 5 and (seq.height, seq.width) == (64, 96)
  assert list(seq.names) == gt["names"]
  np.testing.assert_array_equal(seq.frame_numbers, np.arange(5))
  np.testing.assert_allclose(seq.cam_from_world, gt["poses"], atol=1e-12)
  np.testing.assert_array_equal(seq.mask, gt["mask"])
  exp = expected_observations(gt, 64, 96, gt["mask"])
  got = observed(seq)
  assert_same_observations(got, exp)
  # Sanity of the fixture: some track points are excluded for each reason.
  pid_behind = int(gt["point_ids"][0])
  assert all((k, pid_behind) not in got for k in range(5))
  assert all((k, int(gt["point_ids"][1])) in got for k in range(5))
  outside_mask = set(expected_observations(gt, 64, 96, None)) - set(exp)
  assert len(outside_mask) >= 5 and not outside_mask & set(got)
  n_track = sum(len(t) for t in gt["tracks"].values())
  assert 0 < len(got) < n_track - 5
  # Depths are camera-frame z.
  for k in range(5):
    pidx, _, depth = seq.observations(k)
    pc = seq.points3d[pidx] @ gt["poses"][k][:, :3].T + gt["poses"][k][:, 3]
    np.testing.assert_allclose(depth, pc[:, 2], atol=1e-12)
  # Pair correspondences = points in both tracks, both projections valid.
  xy0, xy3, pidx = common_points(seq, 0, 3)
  ids = [int(seq.point_ids[p]) for p in pidx]
  assert set(ids) == {pid for (k, pid) in exp if k == 0} & {pid for (k, pid) in exp if k == 3}
  for q0, q3, pid in zip(xy0, xy3, ids):
    np.testing.assert_allclose(q0, exp[(0, pid)], atol=1e-9)
    np.testing.assert_allclose(q3, exp[(3, pid)], atol=1e-9)


def test_pixel_centre_convention(tmp_path):
  """COLMAP's (10.5, 20.5) (centre of pixel (10, 20) in corner coordinates) is our (10, 20)."""
  fx, fy, cx, cy = 50.0, 50.0, 48.0, 32.0
  targets = {
    "a": (10.5, 20.5),
    "b": (0.2, 5.5),
    "c": (-0.1, 5.5),
    "d": (95.9, 63.9),
    "e": (96.05, 10.0),
  }
  z = 4.0
  pts = np.array([[(u - cx) * z / fx, (v - cy) * z / fy, z] for u, v in targets.values()])
  poses = np.repeat(np.eye(3, 4)[None], 2, axis=0)
  gt = make_sequence(
    tmp_path,
    n_frames=2,
    params=(fx, fy, cx, cy),
    points=pts,
    poses=poses,
    mask=None,
    track_prob=1.0,
  )
  seq = load_sequence(gt["dir"])
  got = observed(seq)
  pid = dict(zip(targets, (int(p) for p in gt["point_ids"])))
  np.testing.assert_allclose(got[(0, pid["a"])], (10.0, 20.0), atol=1e-9)
  np.testing.assert_allclose(
    got[(0, pid["b"])], (-0.3, 5.0), atol=1e-9
  )  # pixel 0 covers [-0.5, 0.5)
  np.testing.assert_allclose(got[(0, pid["d"])], (95.4, 63.4), atol=1e-9)  # last pixel
  assert (0, pid["c"]) not in got and (0, pid["e"]) not in got  # left / right of the image
  np.testing.assert_allclose(seq.K[0], [[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1]])


def test_downsample_and_crop_adjust_intrinsics(tmp_path):
  """Downsample by 2 and crop to stride 32 around the mask: projections, K and pixels agree."""
  h0, w0, f = 160, 256, 2
  fx, fy, cx, cy = 150.0, 155.0, 130.0, 78.0
  mask = np.zeros((h0, w0), np.uint8)
  mask[20:140, 30:200] = 1  # bbox 60x85 after /2 -> crop 64x96
  rng = np.random.default_rng(1)
  # 3D points that project (COLMAP, original frame) to the centre of 2x2 blocks (2p+1, 2q+1).
  blocks = [(40, 30), (60, 45), (80, 20), (25, 60)]  # processed pixel (col p, row q)
  z = rng.uniform(3, 5, len(blocks))
  pts = np.array(
    [[(2 * p + 1 - cx) * zz / fx, (2 * q + 1 - cy) * zz / fy, zz] for (p, q), zz in zip(blocks, z)]
  )
  extra = np.stack(
    [rng.uniform(-1, 1, 30), rng.uniform(-0.6, 0.6, 30), rng.uniform(3, 6, 30)], axis=1
  )
  pts = np.concatenate([pts, extra])
  images = np.zeros((2, h0, w0, 3), np.uint8)
  images[:] = 40
  for p, q in blocks:
    images[:, 2 * q : 2 * q + 2, 2 * p : 2 * p + 2] = 255
  poses = np.repeat(np.eye(3, 4)[None], 2, axis=0)
  gt = make_sequence(
    tmp_path,
    n_frames=2,
    height=h0,
    width=w0,
    params=(fx, fy, cx, cy),
    points=pts,
    poses=poses,
    images=images,
    mask=mask,
    track_prob=1.0,
  )
  seq = load_sequence(gt["dir"], ProcessingConfig(downsample=f, stride=32))
  y0, x0, h, w = seq.meta["crop"]
  assert (h, w) == (64, 96) and seq.meta["scaled_size"] == [80, 128]
  # crop centred on the mask bbox (rows 10..69, cols 15..99 after /2), clamped to the image
  assert (y0, x0) == (8, 10)
  assert (seq.height, seq.width) == (64, 96)
  np.testing.assert_allclose(
    seq.K[0], [[fx / f, 0, cx / f - x0 - 0.5], [0, fy / f, cy / f - y0 - 0.5], [0, 0, 1]]
  )
  # Same projections as transforming the original-frame projections (independent formula).
  exp = expected_observations(gt, h, w, seq.mask, scale=(1 / f, 1 / f), offset=(x0, y0))
  assert_same_observations(observed(seq), exp)
  # The bright blocks land exactly at the projected pixels of their points.
  got = observed(seq)
  img = seq.image(0)
  for b, (p, q) in enumerate(blocks):
    xy = np.array(got[(0, int(gt["point_ids"][b]))])
    np.testing.assert_allclose(xy, (p - x0, q - y0), atol=1e-9)
    assert (img[q - y0, p - x0] == 255).all()
  # The processed mask is the (conservative) downsampled crop: all-inside 2x2 blocks.
  m2 = mask.reshape(h0 // 2, 2, w0 // 2, 2).min(axis=(1, 3))[y0 : y0 + h, x0 : x0 + w]
  np.testing.assert_array_equal(seq.mask, m2)


def test_outlier_pruning_removes_inconsistent_point(tmp_path):
  n = 20
  pts = np.stack([np.linspace(-0.5, 0.5, n), np.zeros(n), np.full(n, 4.0)], axis=1)
  pts[7] = [-0.5 * 20, 0.0, 4.0 * 20]  # same ray as a visible spot, 20x farther
  images = np.full((4, 64, 96, 3), 128, np.uint8)
  poses = np.repeat(np.eye(3, 4)[None], 4, axis=0)
  gt = make_sequence(
    tmp_path, n_frames=4, points=pts, poses=poses, images=images, mask=None, track_prob=1.0
  )
  base = load_sequence(gt["dir"])
  assert base.points3d.shape[0] == n
  seq = load_sequence(gt["dir"], ProcessingConfig(inlier_percentage=0.8))
  assert seq.meta["num_pruned_points"] == 1
  assert int(gt["point_ids"][7]) not in set(seq.point_ids.tolist())
  assert seq.points3d.shape[0] == n - 1
  # a point flagged in only a minority of its frames is kept
  seq = load_sequence(
    gt["dir"], ProcessingConfig(inlier_percentage=0.8, outlier_frame_fraction=1.0)
  )
  assert seq.points3d.shape[0] == n


def test_lazy_loading_and_load_sequences(tmp_path):
  make_sequence(tmp_path / "root", "s2", n_frames=3, seed=2)
  make_sequence(tmp_path / "root", "s10", n_frames=3, seed=3)
  seqs = load_sequences(tmp_path / "root", cache_images=False)
  assert [s.name for s in seqs] == ["s2", "s10"]  # natural order
  assert seqs[0].images is None
  img = seqs[0].image(1)
  expect = cv2.cvtColor(
    cv2.imread(str(tmp_path / "root/s2/images/00000001.png")), cv2.COLOR_BGR2RGB
  )
  np.testing.assert_array_equal(img, expect)


def test_frame_numbers_count_unregistered_files(tmp_path):
  gt = make_sequence(tmp_path, n_frames=3, image_names=["f1.png", "f3.png", "f10.png"])
  for extra in ("f2.png", "f4.png"):  # frames COLMAP did not register
    shutil.copy(gt["dir"] / "images/f1.png", gt["dir"] / "images" / extra)
  seq = load_sequence(gt["dir"])
  assert list(seq.names) == ["f1.png", "f3.png", "f10.png"]
  np.testing.assert_array_equal(seq.frame_numbers, [0, 2, 4])


# ---------------------------------------------------------------- bad input


def test_missing_image_file(tmp_path):
  gt = make_sequence(tmp_path)
  (gt["dir"] / "images" / gt["names"][2]).unlink()
  with pytest.raises(SequenceError, match=gt["names"][2]):
    load_sequence(gt["dir"])


def test_model_names_do_not_exist(tmp_path):
  gt = make_sequence(tmp_path, n_frames=3)
  for n in gt["names"]:
    (gt["dir"] / "images" / n).rename(gt["dir"] / "images" / ("x" + n))
  with pytest.raises(SequenceError, match="3 image\\(s\\) of the model are missing"):
    load_sequence(gt["dir"])


def test_empty_reconstruction(tmp_path):
  gt = make_sequence(tmp_path, n_frames=2)
  model = gt["dir"] / "sparse" / "0"
  shutil.rmtree(model)
  model.mkdir()
  pycolmap.Reconstruction().write(str(model))
  with pytest.raises(SequenceError, match="no registered image"):
    load_sequence(gt["dir"])


def test_missing_sparse_folder(tmp_path):
  gt = make_sequence(tmp_path, n_frames=2)
  shutil.rmtree(gt["dir"] / "sparse")
  with pytest.raises(SequenceError, match="sparse"):
    load_sequence(gt["dir"])


def test_image_references_missing_camera(tmp_path):
  gt = make_sequence(tmp_path, n_frames=2, fmt="txt", legacy=True)
  (gt["dir"] / "sparse/0/cameras.txt").write_text("# no cameras\n")
  with pytest.raises(SequenceError, match="sparse/0"):
    load_sequence(gt["dir"])


def test_track_references_missing_image(tmp_path):
  gt = make_sequence(tmp_path, n_frames=2, fmt="txt", legacy=True)
  p = gt["dir"] / "sparse/0/points3D.txt"
  lines = p.read_text().splitlines()
  fields = lines[-1].split()
  fields[8] = "99"  # first track element's image id
  lines[-1] = " ".join(fields)
  p.write_text("\n".join(lines) + "\n")
  with pytest.raises(SequenceError, match="COLMAP model"):
    load_sequence(gt["dir"])


def test_mask_of_wrong_size(tmp_path):
  gt = make_sequence(tmp_path, n_frames=2)
  cv2.imwrite(str(gt["dir"] / "mask.png"), np.full((32, 48), 255, np.uint8))
  with pytest.raises(SequenceError, match="mask.png"):
    load_sequence(gt["dir"])


def test_image_size_differs_from_camera(tmp_path):
  gt = make_sequence(tmp_path, n_frames=2, mask=None)
  cv2.imwrite(str(gt["dir"] / "images" / gt["names"][0]), np.zeros((32, 48, 3), np.uint8))
  with pytest.raises(SequenceError, match=gt["names"][0]):
    load_sequence(gt["dir"])


def test_no_point_in_view(tmp_path):
  pts = np.array([[0.0, 0.0, -2.0], [0.1, 0.0, -3.0]])  # all behind the cameras
  gt = make_sequence(tmp_path, n_frames=2, points=pts, track_prob=1.0)
  with pytest.raises(SequenceError, match="no 3D point projects"):
    load_sequence(gt["dir"])


def test_bad_processing_options():
  with pytest.raises(ConfigError):
    ProcessingConfig(downsample=0)
  with pytest.raises(ConfigError):
    ProcessingConfig(inlier_percentage=1.5)
  assert issubclass(ConfigError, ValueError) and issubclass(SequenceError, ValueError)
