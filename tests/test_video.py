"""Frames from videos and folders (`ddl_jax.video`): sizes, every/max, the auto mask, errors, resume."""

import json

import cv2
import numpy as np
import pytest

from ddl_jax import video
from ddl_jax.errors import SequenceError


@pytest.fixture(scope="module")
def synth_seq(tmp_path_factory):
  from ddl_jax.data import synthetic

  return synthetic.generate_sequence(
    tmp_path_factory.mktemp("seq") / "s", seed=11, frames=6, height=96, width=128, num_points=50
  )


def _write_video(path, frames, fps=10):
  h, w = frames[0].shape[:2]
  vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
  assert vw.isOpened()
  for f in frames:
    vw.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
  vw.release()
  return path


def _frames(seq):
  return [
    cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in sorted((seq / "images").iterdir())
  ]


def test_video_frames_every_max_and_mask(synth_seq, tmp_path):
  frames = _frames(synth_seq)
  vid = _write_video(tmp_path / "v.avi", frames)
  out = video.extract_frames(
    vid, tmp_path / "f", video.FrameConf(every=2, size=(64, 96), stride=32), progress=False
  )
  names = sorted(p.name for p in (out / "images").iterdir())
  assert names == ["00000000.png", "00000001.png", "00000002.png"]  # frames 0, 2, 4
  img = cv2.imread(str(out / "images" / names[1]))
  assert img.shape == (64, 96, 3)
  # the written frame is the 3rd video frame (96x128) scaled by 0.75 to 72x96 and cut to its
  # middle 64 rows (MJPG is lossy: compare loosely)
  ref = cv2.resize(frames[2], (96, 72), interpolation=cv2.INTER_AREA)[4:68]
  assert np.mean(np.abs(cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(float) - ref)) < 6
  # auto mask: the synthetic endoscope's circular field of view, found from the dark border
  truth = cv2.resize(cv2.imread(str(synth_seq / "mask.png"), 0), (96, 72))[4:68] > 127
  mask = cv2.imread(str(out / "mask.png"), 0) > 127
  iou = np.sum(mask & truth) / np.sum(mask | truth)
  assert iou > 0.9, iou
  assert not np.any(mask & ~truth)  # never outside the true field of view
  capped = video.extract_frames(
    vid, tmp_path / "g", video.FrameConf(max_frames=4, stride=32), progress=False
  )
  assert len(list((capped / "images").iterdir())) == 4
  # default size: the input's, rounded down to the stride (96x128 stays)
  assert cv2.imread(str(capped / "images" / "00000000.png")).shape[:2] == (96, 128)


def test_auto_mask_without_border_is_none(tmp_path):
  rng = np.random.default_rng(0)
  frames = [rng.integers(40, 255, (64, 64, 3), dtype=np.uint8) for _ in range(3)]
  assert video.auto_mask(frames) is None
  folder = tmp_path / "imgs"
  folder.mkdir()
  for k, f in enumerate(frames):
    cv2.imwrite(str(folder / f"f{k}.png"), f)
  out = video.extract_frames(folder, tmp_path / "o", video.FrameConf(stride=32), progress=False)
  assert not (out / "mask.png").exists()
  assert json.loads((out / video.STAMP).read_text())["mask"] is False


def test_folder_order_mask_file_and_resume(synth_seq, tmp_path):
  folder = tmp_path / "in"
  folder.mkdir()
  frames = _frames(synth_seq)
  for k, f in enumerate(frames[:3]):  # natural order: f2 < f10 < f11
    cv2.imwrite(str(folder / f"f{[2, 10, 11][k]}.png"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
  own = np.zeros((96, 128), np.uint8)
  own[10:80, 20:100] = 255
  cv2.imwrite(str(folder / "mask.png"), own)  # a folder's own mask wins over the auto mask
  conf = video.FrameConf(stride=32)
  out = video.extract_frames(folder, tmp_path / "o", conf, progress=False)
  got = cv2.imread(str(out / "images" / "00000001.png"))
  assert np.array_equal(got, cv2.cvtColor(frames[1], cv2.COLOR_RGB2BGR))
  assert np.array_equal(cv2.imread(str(out / "mask.png"), 0), own)
  stamp = (out / "images" / "00000000.png").stat().st_mtime_ns
  video.extract_frames(folder, tmp_path / "o", conf, progress=False)  # same: skipped
  assert (out / "images" / "00000000.png").stat().st_mtime_ns == stamp
  video.extract_frames(folder, tmp_path / "o", video.FrameConf(max_frames=2, stride=32), False)
  assert len(list((out / "images").iterdir())) == 2  # other options: written again


def test_errors_name_the_input(tmp_path):
  with pytest.raises(SequenceError, match="nothere.mp4: no such video file or frames folder"):
    video.extract_frames(tmp_path / "nothere.mp4", tmp_path / "o", progress=False)
  bad = tmp_path / "bad.mp4"
  bad.write_bytes(b"\x00not a video" * 100)
  with pytest.raises(SequenceError, match="bad.mp4: not a video OpenCV can read"):
    video.extract_frames(bad, tmp_path / "o", progress=False)
  (tmp_path / "zero.mp4").write_bytes(b"")
  with pytest.raises(SequenceError, match="zero.mp4: an empty file"):
    video.extract_frames(tmp_path / "zero.mp4", tmp_path / "o", progress=False)
  empty = tmp_path / "empty"
  empty.mkdir()
  with pytest.raises(SequenceError, match="empty: no frames"):
    video.extract_frames(empty, tmp_path / "o", progress=False)
  mixed = tmp_path / "mixed"
  mixed.mkdir()
  cv2.imwrite(str(mixed / "a0.png"), np.zeros((64, 64, 3), np.uint8))
  cv2.imwrite(str(mixed / "a1.png"), np.zeros((64, 96, 3), np.uint8))
  with pytest.raises(SequenceError, match="a1.png is 96x64, the first frame 64x64"):
    video.extract_frames(mixed, tmp_path / "o", progress=False)
  (mixed / "a1.png").write_bytes(b"corrupt")
  with pytest.raises(SequenceError, match="cannot read image file .*a1.png"):
    video.extract_frames(mixed, tmp_path / "o", progress=False)
  (mixed / "a1.png").unlink()
  noise = np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)
  jpeg = cv2.imencode(".jpg", noise)[1].tobytes()
  (mixed / "a1.jpg").write_bytes(jpeg + b"appended after the end")
  assert video.extract_frames(mixed, tmp_path / "ok", progress=False).is_dir()
  (mixed / "a1.jpg").write_bytes(jpeg[: len(jpeg) * 2 // 3])  # OpenCV would decode it
  assert cv2.imread(str(mixed / "a1.jpg")) is not None
  with pytest.raises(SequenceError, match="cannot read image file .*a1.jpg .truncated JPEG"):
    video.extract_frames(mixed, tmp_path / "o", progress=False)
  with pytest.raises(SequenceError, match="--size 100x64: .* multiples of the network stride 32"):
    video.FrameConf(size=(100, 64)).check()
  with pytest.raises(SequenceError, match="expected HxW"):
    video.parse_size("128by160")
  assert not (tmp_path / "o").exists()  # nothing half-written
  assert not [p for p in tmp_path.iterdir() if p.name.startswith(".o.tmp")]


@pytest.mark.parametrize(
  "shape, want",
  [
    ((480, 640), (128, 160)),  # 4:3, cropped 6 % of the width (was stretched to 96x160)
    ((1080, 1920), (96, 192)),  # 16:9, 11 % of the height cropped
    ((128, 160), (128, 160)),  # the model's own size
    ((256, 320), (128, 160)),
    ((400, 600), (96, 160)),  # 3:2
    ((100, 6000), (32, 640)),  # too wide for any size: the least cropped
    ((100, 2000), (32, 640)),  # extreme, and exact
  ],
)
def test_default_size_keeps_the_aspect_ratio_within_the_area(shape, want):
  size = video.default_size(shape, 32, 128 * 160)
  assert size == want
  h, w = shape
  assert size[0] * size[1] <= 128 * 160 and size[0] % 32 == 0 and size[1] % 32 == 0
  if w / h < 20:  # else no size fits
    assert abs(np.log(size[1] / size[0] / (w / h))) <= -np.log(1 - video.MAX_CROP)
  assert video.default_size(shape, 32) == (h // 32 * 32, w // 32 * 32)


def test_fit_frame_scales_by_one_factor_and_crops_the_middle():
  ys, xs = np.mgrid[0:480, 0:640]
  img = np.stack([xs % 256, ys % 256, (xs // 256) * 100], -1).astype(np.uint8)
  img[200:280, 300:340] = 255  # a bright block around the centre
  out = video.fit_frame(img, (128, 160))
  assert out.shape == (128, 160, 3)
  # scale 128 / 480: the block stays centred and square-pixelled (80x40 px -> about 21x11)
  block = np.argwhere(np.all(out == 255, axis=-1))
  (y0, x0), (y1, x1) = block.min(0), block.max(0)
  assert abs((y0 + y1) / 2 - 63.5) <= 1 and abs((x0 + x1) / 2 - 79.5) <= 1
  assert abs((y1 - y0 + 1) / (x1 - x0 + 1) - 2.0) < 0.25
  m = np.zeros((480, 640), np.uint8)
  m[:, 320:] = 255
  fitted = video.fit_frame(m, (128, 160), nearest=True)
  assert set(np.unique(fitted)) <= {0, 255} and np.all(fitted[:, 81:] == 255)
  assert np.all(fitted[:, :79] == 0)
