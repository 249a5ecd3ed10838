"""Tests for homographic pair generation (generated images only, < 2 s)."""

import gzip

import cv2
import numpy as np
import pytest

from ddl_jax.data import homography as hom

H, W, S = 60, 80, 200


def _smooth_image(h=90, w=120, seed=0):
  """Smooth, non-repetitive colour image (h, w, 3) uint8 (low-frequency sinusoids)."""
  rng = np.random.default_rng(seed)
  y, x = np.mgrid[0:h, 0:w].astype(float)
  chans = []
  for _ in range(3):
    f = rng.uniform(0.02, 0.06, size=(3, 2))
    ph = rng.uniform(0, 2 * np.pi, size=3)
    v = sum(np.sin(f[k, 0] * x + f[k, 1] * y + ph[k]) for k in range(3))
    chans.append(127.5 + 40 * v)
  return np.clip(np.stack(chans, -1), 0, 255).astype(np.uint8)


def test_pair_shapes_and_correspondences():
  pair = hom.sample_homographic_pair(_smooth_image(), np.random.default_rng(1), H, W, S)
  assert pair["image_src"].shape == (H, W, 3) and pair["image_src"].dtype == np.uint8
  assert pair["image_tgt"].shape == (H, W, 3) and pair["image_tgt"].dtype == np.uint8
  for k in ("points_src", "points_tgt"):
    assert pair[k].shape == (S, 2) and pair[k].dtype == np.int32
  assert pair["valid"].shape == (S,) and pair["valid"].dtype == bool and pair["valid"].all()
  assert pair["mask_src"].shape == (H, W) and pair["mask_tgt"].dtype == np.uint8
  assert set(np.unique(pair["mask_tgt"])) <= {0, 1}
  h = pair["homography"]
  src, tgt = pair["points_src"], pair["points_tgt"]
  assert len({tuple(p) for p in src}) == S  # drawn without replacement
  exact = hom.apply_homography(h, src)
  np.testing.assert_array_equal(tgt, np.rint(exact).astype(np.int32))  # documented rounding
  assert np.abs(tgt - exact).max() <= 0.5
  # the target image shows the source content at the corresponding pixel
  a = pair["image_src"][src[:, 1], src[:, 0]].astype(float)
  b = pair["image_tgt"][tgt[:, 1], tgt[:, 0]].astype(float)
  shuffled = pair["image_tgt"][np.roll(tgt[:, 1], 17), np.roll(tgt[:, 0], 17)].astype(float)
  assert np.abs(a - b).mean() < 8 and np.abs(a - shuffled).mean() > 3 * np.abs(a - b).mean()


def test_homography_matches_opencv_warp_direction():
  rng = np.random.default_rng(2)
  img = _smooth_image()[:H, :W].copy()
  h = hom.random_homography(rng, H, W)
  warped = cv2.warpPerspective(img, h, (W, H))
  # a bright dot moves to H @ p
  dot = np.zeros((H, W), np.uint8)
  dot[30, 40] = 255
  moved = cv2.warpPerspective(cv2.GaussianBlur(dot, (0, 0), 2), h, (W, H))
  peak = np.unravel_index(np.argmax(moved), moved.shape)[::-1]
  np.testing.assert_allclose(peak, hom.apply_homography(h, np.array([[40.0, 30.0]]))[0], atol=1.0)
  assert warped.shape == img.shape


def test_random_homography_ranges_and_determinism():
  a = hom.random_homography(np.random.default_rng(5), H, W)
  b = hom.random_homography(np.random.default_rng(5), H, W)
  np.testing.assert_array_equal(a, b)
  assert not np.allclose(a, hom.random_homography(np.random.default_rng(6), H, W))
  # no perspective/rotation/scale/translation: a pure zoom on the centred patch
  h = hom.random_homography(
    np.random.default_rng(0),
    H,
    W,
    perspective=0.0,
    scale=(1.0, 1.0),
    rotation=0.0,
    translation=False,
    patch_ratio=0.5,
  )
  centre = np.array([[(W - 1) / 2, (H - 1) / 2]])
  np.testing.assert_allclose(hom.apply_homography(h, centre), centre, atol=1e-3)
  np.testing.assert_allclose(h[:2, :2], 2 * np.eye(2), atol=1e-4)
  # without artifacts the whole target comes from inside the source
  for seed in range(20):
    h = hom.random_homography(np.random.default_rng(seed), H, W)
    assert hom.warped_valid_mask(h, H, W).mean() > 0.99
  with pytest.raises(ValueError):
    hom.random_homography(np.random.default_rng(0), H, W, patch_ratio=1.5)


def test_invalid_points_flagged():
  img = _smooth_image()
  shift = np.array([[1.0, 0, W / 2], [0, 1, 0], [0, 0, 1]])  # half the target is empty
  pair = hom.sample_homographic_pair(img, np.random.default_rng(3), H, W, S, homography=shift)
  mask = pair["mask_tgt"]
  assert mask[:, : W // 2 - 1].max() == 0 and mask[:, W // 2 + 1 :].min() == 1
  assert pair["valid"].all()  # enough valid pixels: only valid ones are drawn
  assert np.all(pair["points_src"][:, 0] <= W - 1 - W // 2)
  # asking for more points than there are valid pixels pads with flagged invalid ones
  big = hom.sample_homographic_pair(img, np.random.default_rng(3), H, W, H * W, homography=shift)
  v = big["valid"]
  assert 0 < v.sum() < H * W and v.sum() == (H * (W - W // 2))
  tgt = hom.apply_homography(shift, big["points_src"].astype(float))
  outside = np.rint(tgt[:, 0]) > W - 1
  assert not np.any(v & outside) and np.all(v | outside)
  assert big["points_tgt"][:, 0].max() <= W - 1  # invalid entries are clipped, in range
  # correspond(): points landing outside the warped area are invalid
  pts, ok = hom.correspond(shift, np.array([[0, 0], [W - 1, 5], [10, 10]]), mask)
  assert ok.tolist() == [True, False, True] and pts[0].tolist() == [W // 2, 0]


def test_artifacts_mask_matches_black_border():
  rng = np.random.default_rng(11)
  h = hom.random_homography(rng, H, W, allow_artifacts=True, scale=(1.3, 1.6), patch_ratio=0.9)
  pair = hom.sample_homographic_pair(np.full((H, W, 3), 200, np.uint8), rng, H, W, 50, homography=h)
  m = pair["mask_tgt"].astype(bool)
  assert 0 < m.mean() < 1
  assert np.all(pair["image_tgt"][~m] == 0) and np.all(pair["image_tgt"][m] > 150)
  tgt = hom.apply_homography(h, pair["points_src"].astype(float))
  r = np.rint(tgt).astype(int)
  assert np.all(m[r[pair["valid"], 1], r[pair["valid"], 0]])


def test_list_photos_excludes_reserved(tmp_path):
  img = _smooth_image(20, 30)
  ok_png = cv2.imencode(".png", img)[1].tobytes()
  ok_jpg = cv2.imencode(".jpg", img)[1].tobytes()
  reserved = [
    "graf1.png",
    "motorcycle_left.png",
    "graf3.ppm",
    "aloeL.jpg",
    "aloeGT.png",
    "leuvenA.jpg",
    "building.jpg",
    "fruits.jpg",
    "Graf2.PNG",
    "building.jpg.gz",
    "sub/leuven_b.png",
  ]
  for name in reserved:
    (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
    (tmp_path / name).write_bytes(ok_png)
  (tmp_path / "H1to3p.xml").write_text("<opencv_storage/>")
  (tmp_path / "notes.txt").write_text("x")
  (tmp_path / "a.png").write_bytes(ok_png)
  (tmp_path / "sub" / "b.jpg").write_bytes(ok_jpg)
  (tmp_path / "c.png.gz").write_bytes(gzip.compress(ok_png))
  (tmp_path / "my_building.jpg").write_bytes(ok_jpg)  # only the exact name is reserved
  found = [p.relative_to(tmp_path).as_posix() for p in hom.list_photos(tmp_path)]
  assert found == ["a.png", "c.png.gz", "my_building.jpg", "sub/b.jpg"]
  for name in reserved + ["H1to3p.xml"]:
    assert hom.is_reserved(tmp_path / name)
    with pytest.raises(ValueError, match="reserved"):
      hom.load_photo(tmp_path / name)
  photo = hom.load_photo(tmp_path / "c.png.gz")
  np.testing.assert_array_equal(photo, img[..., ::-1])  # written as BGR by cv2 -> read back as RGB
  pairs = hom.iterate_pairs(tmp_path, 0, 16, 24, 10)
  assert next(pairs)["image_src"].shape == (16, 24, 3)
  with pytest.raises(NotADirectoryError):
    hom.list_photos(tmp_path / "missing")


def test_bad_arguments():
  rng = np.random.default_rng(0)
  img = _smooth_image()
  with pytest.raises(ValueError, match="uint8"):
    hom.sample_homographic_pair(img.astype(np.float32), rng, H, W, S)
  with pytest.raises(ValueError, match="sampling_size"):
    hom.sample_homographic_pair(img, rng, H, W, 0)
  with pytest.raises(ValueError, match="height"):
    hom.sample_homographic_pair(img, rng, 1, W, S)
  with pytest.raises(ValueError, match="homography"):
    hom.sample_homographic_pair(img, rng, H, W, S, homography=np.eye(2))
