"""Frames from a video file or a folder of images, scaled and cropped, with a field-of-view mask.

`extract_frames(INPUT, OUT_DIR, FrameConf(...))` writes a sequence folder (docs/CONVENTIONS.md):
`OUT_DIR/images/00000000.png ...` and, when there is one, `OUT_DIR/mask.png`. INPUT is anything
OpenCV's `VideoCapture` reads (mp4, avi, mov, ...) or a folder of frames (`images/` inside it,
or the image files themselves). A stamp (`OUT_DIR/frames.json`, with this module's
`FORMAT_VERSION`) records the input and the options: a rerun with the same ones skips the work.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from ddl_jax import sequences
from ddl_jax.errors import SequenceError

FORMAT_VERSION = 2  # 2: frames scaled and centre-cropped to the size (1: stretched)
STAMP = "frames.json"
#: the most of the input's width or height `default_size` may crop off
MAX_CROP = 0.15


@dataclasses.dataclass(frozen=True)
class FrameConf:
  """What `extract_frames` takes from the input.

  every: keep every `every`-th frame. max_frames: at most that many frames (0: all).
  size: `(H, W)` of the written frames (scaled by one factor and centre-cropped to it,
  `fit_frame`), or None for the input's size rounded down to `stride`. mask: "auto" (find a
  dark border around a field of view; none when there is none), "none", or the path of a
  mask image (255 inside, 0 outside; scaled and cropped like the frames). stride: the written size is a multiple of it (the network's stride).
  """

  every: int = 1
  max_frames: int = 0
  size: tuple[int, int] | None = None
  mask: str = "auto"
  stride: int = 32

  def check(self) -> None:
    if int(self.every) < 1:
      raise SequenceError(f"--every must be >= 1, got {self.every}")
    if int(self.max_frames) < 0:
      raise SequenceError(f"--max-frames must be >= 0, got {self.max_frames}")
    if self.size is not None:
      h, w = self.size
      if h < self.stride or w < self.stride or h % self.stride or w % self.stride:
        raise SequenceError(
          f"--size {h}x{w}: both sides must be positive multiples of the network stride "
          f"{self.stride} (e.g. {_round(h, self.stride)}x{_round(w, self.stride)})"
        )


def parse_size(text: str | None) -> tuple[int, int] | None:
  """`"HxW"` -> `(H, W)`; None or "" -> None."""
  if not text:
    return None
  m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", str(text))
  if not m:
    raise SequenceError(f"--size {text!r}: expected HxW, e.g. 128x160")
  return int(m.group(1)), int(m.group(2))


def _round(v: int, stride: int) -> int:
  return max(stride, int(round(v / stride)) * stride)


def is_video(path: Path) -> bool:
  """True for a file that is not an image (OpenCV decides whether it reads it)."""
  return path.is_file() and not sequences.is_image_name(path.name)


def _folder_frames(folder: Path) -> list[Path]:
  """A sequence folder's frames (`images/`, as `ddl_jax.sequences` lists them), else the
  image files directly in `folder` (not its sub-folders; `mask.png` is the mask)."""
  if (folder / sequences.IMAGES_DIR).is_dir():
    return [folder / sequences.IMAGES_DIR / n for n in sequences.list_frames(folder)]
  names = [
    p.name
    for p in folder.iterdir()
    if p.is_file() and sequences.is_image_name(p.name) and p.name != sequences.MASK_FILE
  ]
  if not names:
    raise SequenceError(f"{folder}: no frames (image files in {folder} or {folder}/images/)")
  return [folder / n for n in sorted(names, key=sequences.natural_sort_key)]


def first_frame_shape(path) -> tuple[int, int]:
  """`(H, W)` of the first frame of a video file or folder of images (SequenceError naming a
  missing, empty or unreadable input)."""
  path = Path(path)
  if not path.exists():
    raise SequenceError(f"{path}: no such video file or frames folder")
  return next(iter_frames(path, 1, 1)).shape[:2]


def iter_frames(path, every: int = 1, max_frames: int = 0) -> Iterator[np.ndarray]:
  """RGB uint8 frames `(H, W, 3)` of a video file or a folder of images, every `every`-th."""
  path = Path(path)
  limit = int(max_frames) or None
  if path.is_dir():
    for n, f in enumerate(_folder_frames(path)[:: int(every)][:limit]):
      yield sequences.read_image(f)
    return
  if not path.is_file():
    raise SequenceError(f"{path}: no such video file or frames folder")
  if path.stat().st_size == 0:  # (not left to FFmpeg, which also prints a warning)
    raise SequenceError(f"{path}: an empty file, not a video")
  cap = cv2.VideoCapture(str(path))
  try:
    if not cap.isOpened():
      raise SequenceError(f"{path}: not a video OpenCV can read")
    k = kept = 0
    while limit is None or kept < limit:
      ok, img = cap.read()
      if not ok:
        break
      if k % int(every) == 0:
        kept += 1
        yield cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
      k += 1
    if k == 0:
      raise SequenceError(f"{path}: not a video OpenCV can read (no frame decoded)")
  finally:
    cap.release()


def frame_count(path, every: int = 1, max_frames: int = 0) -> int | None:
  """How many frames `iter_frames` will give (None when the container does not say)."""
  path = Path(path)
  if path.is_dir():
    n = len(_folder_frames(path)[:: int(every)])
  else:
    cap = cv2.VideoCapture(str(path))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
    cap.release()
    if n <= 0:
      return None
    n = (n + int(every) - 1) // int(every)
  return min(n, int(max_frames)) if max_frames else n


def default_size(shape: tuple[int, int], stride: int, area: int | None = None) -> tuple[int, int]:
  """The frames' `(H, W)`: multiples of `stride`, at most `area` pixels, close to the input's
  aspect ratio (`fit_frame` crops the rest, so pixels stay square).

  Of the sizes within `area` whose crop keeps at least `1 - MAX_CROP` of the input's width or
  height, the largest (ties: the least cropped); none such (an extreme aspect ratio): the
  least cropped. `area` None: the input's size rounded down to `stride`. Never enlarges.
  """
  h, w = shape
  if area is None:
    return (max(stride, h // stride * stride), max(stride, w // stride * stride))
  sizes = [
    (hh, ww)
    for hh in range(stride, max(stride, h // stride * stride) + 1, stride)
    for ww in range(stride, max(stride, w // stride * stride) + 1, stride)
    if hh * ww <= area
  ] or [(stride, stride)]

  def crop(size):
    return 1.0 - min(size[1] / size[0] / (w / h), (w / h) / (size[1] / size[0]))

  fitting = [s for s in sizes if crop(s) <= MAX_CROP]
  if fitting:
    return max(fitting, key=lambda s: (s[0] * s[1], -crop(s)))
  return min(sizes, key=lambda s: (crop(s), -s[0] * s[1]))


def fit_transform(shape: tuple[int, int], size: tuple[int, int]):
  """The `ddl_jax.geometry.FrameTransform` of `fit_frame` from `(h, w)` `shape` to `size`."""
  from ddl_jax.geometry import FrameTransform

  h, w = shape
  H, W = size
  s = max(H / h, W / w)
  hh, ww = max(H, int(round(h * s))), max(W, int(round(w * s)))
  return FrameTransform((h, w), (hh, ww), ((hh - H) // 2, (ww - W) // 2, H, W))


def fit_frame(img: np.ndarray, size: tuple[int, int], nearest: bool = False) -> np.ndarray:
  """`img` `(h, w, ...)` scaled by one factor to cover `size` `(H, W)`, then centre-cropped to it
  (the aspect ratio and square pixels kept; what does not fit is cut off equally each side)."""
  if img.shape[:2] == tuple(size):
    return img
  t = fit_transform(img.shape[:2], size)
  (hh, ww), (y0, x0, H, W) = t.scaled_size, t.crop
  interp = cv2.INTER_AREA if max(H / img.shape[0], W / img.shape[1]) < 1 else cv2.INTER_LINEAR
  img = cv2.resize(img, (ww, hh), interpolation=cv2.INTER_NEAREST if nearest else interp)
  return img[y0 : y0 + H, x0 : x0 + W]


def auto_mask(frames: list[np.ndarray], min_share: float = 0.2) -> np.ndarray | None:
  """Field of view `(H, W)` uint8 (255 inside) from the dark border around it, or None.

  A pixel is inside when its brightest value over `frames` exceeds 15 % of the frames'
  99th brightness percentile (at least 8 grey levels); the largest such region, with its
  holes filled and 2 px eroded, is the field of view. None when it covers (almost) the
  whole image (no dark border) or less than `min_share` of it (no usable view).
  """
  grey = np.max([cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames], axis=0)
  thr = max(8.0, 0.15 * float(np.percentile(grey, 99)))
  inside = (cv2.GaussianBlur(grey, (5, 5), 0) > thr).astype(np.uint8)
  n, labels, stats, _ = cv2.connectedComponentsWithStats(inside, connectivity=8)
  if n <= 1:
    return None
  k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
  region = (labels == k).astype(np.uint8)
  contours, _ = cv2.findContours(region, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
  filled = np.zeros_like(region)
  cv2.drawContours(filled, contours, -1, 1, thickness=cv2.FILLED)
  share = float(filled.mean())
  if share > 0.98 or share < min_share:
    return None
  filled = cv2.erode(filled, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
  return (filled * 255).astype(np.uint8)


def _read_mask(path: Path, size: tuple[int, int]) -> np.ndarray:
  if not path.is_file():  # (not left to imread, which also prints a warning)
    raise SequenceError(f"cannot read mask {path} (no such file)")
  m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
  if m is None:
    raise SequenceError(f"cannot read mask {path} (corrupt or not an image)")
  m = fit_frame(m, tuple(size), nearest=True)  # as the frames (a mask of their size or aspect)
  return np.where(m > 127, 255, 0).astype(np.uint8)


def _stamp(path: Path, conf: FrameConf) -> dict:
  st = path.stat()
  return {
    "format_version": FORMAT_VERSION,
    "input": str(path.absolute()),
    "input_mtime_ns": st.st_mtime_ns if path.is_file() else None,
    "conf": dataclasses.asdict(conf),
  }


def extract_frames(input_path, out_dir, conf: FrameConf = FrameConf(), progress=True) -> Path:
  """Write the sequence folder `out_dir` (images/, mask.png) from a video or frames; return it.

  Skips the work when `out_dir/frames.json` records the same input and `conf`. The folder is
  written beside `out_dir` and renamed at the end: a failure leaves nothing half-written.
  SequenceError naming the input for a missing or unreadable video, corrupt frames, frames
  of different sizes, or fewer than 2 frames.
  """
  from tqdm import tqdm

  conf.check()
  src, out = Path(input_path), Path(out_dir)
  if not src.exists():
    raise SequenceError(f"{src}: no such video file or frames folder")
  want = json.loads(json.dumps(_stamp(src, conf)))  # as it reads back (tuples as lists)
  if (out / STAMP).is_file():
    try:
      have = json.loads((out / STAMP).read_text())
    except ValueError:
      have = None
    if have and {k: have.get(k) for k in want} == want:
      return out
  out.parent.mkdir(parents=True, exist_ok=True)
  tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp", dir=out.parent))
  try:
    (tmp / "images").mkdir()
    total = frame_count(src, conf.every, conf.max_frames)
    bar = tqdm(total=total, desc="frames", unit="frame", disable=not progress, leave=False)
    with bar:  # closed (cleared) on an error too, so the error line starts a line
      size, first_shape, kept = conf.size, None, []
      for k, img in enumerate(iter_frames(src, conf.every, conf.max_frames)):
        if first_shape is None:
          first_shape = img.shape[:2]
          size = size or default_size(first_shape, conf.stride)
        elif img.shape[:2] != first_shape:
          which = _folder_frames(src)[:: int(conf.every)][k].name if src.is_dir() else f"frame {k}"
          raise SequenceError(
            f"{src}: {which} is {img.shape[1]}x{img.shape[0]}, the first frame "
            f"{first_shape[1]}x{first_shape[0]}; all frames must have one size"
          )
        img = fit_frame(img, tuple(size))
        cv2.imwrite(str(tmp / "images" / f"{k:08d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        if len(kept) < 64 or k % max(1, k // 64) == 0:
          kept.append(img)
        bar.update(1)
    n = len(list((tmp / "images").iterdir()))
    if n < 2:
      raise SequenceError(f"{src}: {n} frame(s) taken; a reconstruction needs at least 2")
    mask = None
    own_mask = src / "mask.png" if src.is_dir() else None
    if conf.mask == "auto" and own_mask is not None and own_mask.is_file():
      mask = _read_mask(own_mask, size)
    elif conf.mask == "auto":
      mask = auto_mask(kept)
    elif conf.mask != "none":
      mask = _read_mask(Path(conf.mask), size)
    if mask is not None:
      cv2.imwrite(str(tmp / "mask.png"), mask)
    (tmp / STAMP).write_text(
      json.dumps(
        {**want, "frames": n, "size": list(size), "mask": mask is not None},
        indent=1,
      )
    )
    if out.exists():
      shutil.rmtree(out)
    os.replace(tmp, out)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  return out
