"""`--camera` / `--fov`: calibrations read in their own conventions and mapped onto the frames
that `ddl_jax.video.fit_frame` makes of the input."""

import math

import cv2
import numpy as np
import pytest

from ddl_jax import intrinsics, video
from ddl_jax.errors import SequenceError
from ddl_jax.geometry import CameraSpec


def _opencv_file(path, k, dist, size=(640, 480)):
  fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
  if size is not None:
    fs.write("image_width", size[0])
    fs.write("image_height", size[1])
  fs.write("camera_matrix", np.asarray(k, np.float64))
  if dist is not None:
    fs.write("distortion_coefficients", np.asarray(dist, np.float64).reshape(-1, 1))
  fs.release()
  return path


K = [[520.0, 0.0, 319.2], [0.0, 522.0, 241.7], [0.0, 0.0, 1.0]]


@pytest.mark.parametrize("suffix", [".yml", ".xml", ".json"])
def test_opencv_calibration_files(tmp_path, suffix):
  five = [-0.26, -0.04, 0.0018, -0.0003, 0.24]
  cam = intrinsics.read_camera(str(_opencv_file(tmp_path / f"c{suffix}", K, five)), (480, 640))
  assert cam.model == "FULL_OPENCV" and (cam.width, cam.height) == (640, 480)
  # OpenCV's principal point is at pixel centres, COLMAP's at corners: + 0.5
  np.testing.assert_allclose(cam.params[:4], [520.0, 522.0, 319.7, 242.2])
  np.testing.assert_allclose(cam.params[4:], five + [0.0, 0.0, 0.0])
  four = intrinsics.read_camera(str(_opencv_file(tmp_path / "4.yml", K, five[:4])), (480, 640))
  assert four.model == "OPENCV" and len(four.params) == 8
  k3_zero = intrinsics.read_camera(
    str(_opencv_file(tmp_path / "k3.yml", K, five[:4] + [0.0])), (480, 640)
  )
  assert k3_zero.model == "OPENCV"
  none = intrinsics.read_camera(str(_opencv_file(tmp_path / "0.yml", K, None)), (480, 640))
  assert none.model == "PINHOLE" and len(none.params) == 4
  # no image size in the file: the input's; a calibration at twice the input's size: halved
  nosize = _opencv_file(tmp_path / "ns.yml", K, None, size=None)
  assert (intrinsics.read_camera(str(nosize), (480, 640)).width) == 640
  half = intrinsics.read_camera(str(_opencv_file(tmp_path / "h.yml", K, five)), (240, 320))
  np.testing.assert_allclose(half.params[:4], [260.0, 261.0, 319.7 / 2, 242.2 / 2])
  np.testing.assert_allclose(half.params[4:], cam.params[4:])  # normalised: unchanged


def test_colmap_text_and_files(tmp_path):
  cam = intrinsics.read_camera("SIMPLE_RADIAL, 640, 480, 500, 320, 240, 0.01", (480, 640))
  assert cam.model == "SIMPLE_RADIAL"
  np.testing.assert_allclose(cam.params, [500, 320, 240, 0.01])
  (tmp_path / "cameras.txt").write_text(
    "# Camera list\n# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n1 PINHOLE 640 480 5 6 7 8\n"
  )
  cam = intrinsics.read_camera(str(tmp_path / "cameras.txt"), (480, 640))
  assert cam.model == "PINHOLE" and list(cam.params) == [5, 6, 7, 8]


def test_a_colmap_model_folder(tmp_path):
  from data_helpers import make_sequence

  make_sequence(tmp_path, "seq", n_frames=3, height=96, width=128)
  import pycolmap

  want = pycolmap.Reconstruction(str(tmp_path / "seq" / "sparse" / "0")).cameras
  cam = intrinsics.read_camera(str(tmp_path / "seq" / "sparse" / "0"), (96, 128))
  np.testing.assert_allclose(cam.params, want[sorted(want)[0]].params)


def test_bad_cameras_are_one_line_errors_naming_them(tmp_path):
  (tmp_path / "bad.yml").write_text("%YAML:1.0\nimage_width: 640\n")
  (tmp_path / "notes.txt").write_text("hello")
  cases = [
    ("PINHOLE 640 480 1 2 3", r"'PINHOLE 640 480 1 2 3': PINHOLE takes 4 parameters, got 3"),
    ("FISH 640 480 1 2 3", r"unknown COLMAP camera model 'FISH'"),
    ("PINHOLE 0 480 1 2 3 4", r"width and height must be positive"),
    ("PINHOLE 640 480 a b c d", r"not a camera \(expected MODEL WIDTH HEIGHT"),
    ("missing.yml", r"'missing.yml': no such file, and not a camera"),
    (str(tmp_path / "bad.yml"), r"bad.yml: no 3x3 camera_matrix"),
    (str(tmp_path / "notes.txt"), r"notes.txt: not a calibration file"),
    (str(tmp_path), r"--camera .*: COLMAP model folder|--camera .*: cannot read"),
    ("PINHOLE 640 360 1 1 320 180", r"calibrated at 640x360, the input is 640x480"),
  ]
  for spec, pattern in cases:
    with pytest.raises(SequenceError, match=pattern):
      intrinsics.read_camera(spec, (480, 640))
  for bad in (0, 180, -5):
    with pytest.raises(SequenceError, match=r"--fov .*\(0, 180\)"):
      intrinsics.fov_camera(bad, (480, 640))


def test_fov_camera():
  cam = intrinsics.fov_camera(90.0, (480, 640))
  assert cam.model == "SIMPLE_PINHOLE"
  np.testing.assert_allclose(cam.params, [320.0, 320.0, 240.0])
  f = intrinsics.fov_camera(60.0, (120, 160)).params[0]
  assert math.isclose(2 * math.degrees(math.atan(80.0 / f)), 60.0)


@pytest.mark.parametrize(
  "shape, size", [((480, 640), (128, 160)), ((1080, 1920), (96, 192)), ((120, 160), (128, 160))]
)
def test_the_frames_camera_sees_what_fit_frame_shows(shape, size):
  """A bright dot drawn where the input camera projects a 3D point lies, in the frame that
  `fit_frame` makes, where the frames camera projects it."""
  h, w = shape
  cam_in = CameraSpec("PINHOLE", w, h, np.array([0.9 * w, 0.92 * w, 0.47 * w, 0.53 * h]))
  cam_out = intrinsics.frames_camera(cam_in, video.fit_transform(shape, size))
  assert (cam_out.height, cam_out.width) == size
  for X in ([0.05, -0.03, 1.0], [-0.12, 0.08, 1.5], [0.0, 0.0, 2.0]):
    u_in = cam_in.project(np.array([X]))[0]  # our pixel-centre convention
    yy, xx = np.mgrid[0:h, 0:w]
    sigma = 0.02 * w
    img = np.exp(-((xx - u_in[0]) ** 2 + (yy - u_in[1]) ** 2) / (2 * sigma**2))
    out = video.fit_frame(img.astype(np.float32), size)
    oy, ox = np.mgrid[0 : size[0], 0 : size[1]]
    centroid = np.array([(ox * out).sum(), (oy * out).sum()]) / out.sum()
    np.testing.assert_allclose(centroid, cam_out.project(np.array([X]))[0], atol=0.05)
  with pytest.raises(SequenceError, match=f"camera of {w}x{h} for frames of 100x50"):
    intrinsics.frames_camera(cam_in, video.fit_transform((50, 100), (32, 64)))
