"""Homographic training pairs from ordinary photographs.

A photo is cropped/resized to ``(height, width)`` (the source image), a random
homography ``H`` (perspective, rotation, scale, translation, as in self-supervised
keypoint detectors) is drawn and the target image is ``cv2.warpPerspective(src, H)``,
so a source pixel ``p = (x, y)`` (integer = pixel centre, docs/CONVENTIONS.md)
appears in the target at ``H p`` (homogeneous).  Correspondences are rounded to
pixels: ``points_tgt = round(H @ points_src)``, so they are exact up to 0.5 px per
coordinate.

Some photos are held out for acceptance testing and must never be used for
training: names starting with ``graf``, ``aloe``, ``leuven`` and the files
``H1to3p.xml``, ``building.jpg``, ``fruits.jpg`` (case-insensitive, also when
``.gz``-compressed).  :func:`list_photos` skips them and :func:`load_photo` refuses
them.
"""

from __future__ import annotations

import gzip
import pathlib
from typing import Iterator

import cv2
import numpy as np

RESERVED_PREFIXES = ("graf", "aloe", "leuven", "motorcycle_")
RESERVED_NAMES = frozenset({"h1to3p.xml", "building.jpg", "fruits.jpg"})
PHOTO_SUFFIXES = frozenset(
  {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm", ".pnm", ".jp2"}
)


def _base_name(path) -> str:
  """Lower-case file name without a trailing '.gz'."""
  name = pathlib.Path(path).name.lower()
  return name[:-3] if name.endswith(".gz") else name


def is_reserved(path) -> bool:
  """True for the held-out acceptance-test files (see module docstring)."""
  name = _base_name(path)
  return name in RESERVED_NAMES or name.startswith(RESERVED_PREFIXES)


def list_photos(folder, recursive: bool = True) -> list[pathlib.Path]:
  """Sorted image files under ``folder`` (optionally ``.gz``), excluding reserved ones."""
  folder = pathlib.Path(folder)
  if not folder.is_dir():
    raise NotADirectoryError(f"photo folder {folder} does not exist or is not a directory")
  files = folder.rglob("*") if recursive else folder.iterdir()
  out = [
    p
    for p in files
    if p.is_file() and pathlib.Path(_base_name(p)).suffix in PHOTO_SUFFIXES and not is_reserved(p)
  ]
  return sorted(out)


def load_photo(path) -> np.ndarray:
  """Read a photo (``.gz`` allowed) -> (H, W, 3) uint8 RGB. Refuses reserved files."""
  path = pathlib.Path(path)
  if is_reserved(path):
    raise ValueError(f"{path.name} is reserved for acceptance testing and must not be used")
  data = path.read_bytes()
  if path.name.lower().endswith(".gz"):
    data = gzip.decompress(data)
  img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
  if img is None:
    raise ValueError(f"cannot decode image {path}")
  if img.dtype != np.uint8:
    img = cv2.convertScaleAbs(img, alpha=255.0 / max(float(img.max()), 1.0))
  if img.ndim == 2:
    return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
  code = cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB
  return cv2.cvtColor(img, code)


def random_crop_resize(
  image: np.ndarray, rng: np.random.Generator, height: int, width: int
) -> np.ndarray:
  """Resize (keeping aspect) so the image covers (height, width), then crop randomly. -> (height, width, 3)."""
  h, w = image.shape[:2]
  s = max(height / h, width / w)
  nh, nw = max(height, int(np.ceil(h * s))), max(width, int(np.ceil(w * s)))
  interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
  img = cv2.resize(image, (nw, nh), interpolation=interp)
  y0 = int(rng.integers(0, nh - height + 1))
  x0 = int(rng.integers(0, nw - width + 1))
  return np.ascontiguousarray(img[y0 : y0 + height, x0 : x0 + width])


def _corners(height: int, width: int) -> np.ndarray:
  """Image extent corners (4, 2) in pixel-centre coordinates: TL, TR, BR, BL."""
  return np.array(
    [[-0.5, -0.5], [width - 0.5, -0.5], [width - 0.5, height - 0.5], [-0.5, height - 0.5]]
  )


def random_homography(
  rng: np.random.Generator,
  height: int,
  width: int,
  perspective: float = 0.1,
  scale: tuple[float, float] = (0.75, 1.25),
  rotation: float = np.pi / 4,
  translation: bool = True,
  patch_ratio: float = 0.75,
  allow_artifacts: bool = False,
  max_tries: int = 200,
) -> np.ndarray:
  """Random source->target homography (3, 3) float64 for images of size (height, width).

  A quadrilateral Q is built in the source: a centred rectangle of
  ``patch_ratio`` times the image size whose corners move independently by up to
  ``perspective`` times the patch size, scaled by a log-uniform factor in
  ``scale``, rotated by up to +-``rotation`` radians and (``translation``) shifted
  uniformly within the room left.  ``H`` maps Q onto the whole target image, so
  the target is a perspective view of Q.  Unless ``allow_artifacts``, Q stays
  inside the source (samples that do not fit are redrawn), so the target has no
  empty border.
  """
  if height < 1 or width < 1:
    raise ValueError(f"height and width must be positive, got {height}x{width}")
  if not 0.0 < patch_ratio <= 1.0:
    raise ValueError(f"patch_ratio must be in (0, 1], got {patch_ratio}")
  if not 0.0 < scale[0] <= scale[1]:
    raise ValueError(f"scale must be an increasing pair of positive factors, got {scale}")
  if perspective < 0 or rotation < 0:
    raise ValueError("perspective and rotation amplitudes must be >= 0")
  rect = _corners(height, width)
  centre = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
  size = np.array([width, height], dtype=np.float64)
  lo, hi = rect[0], rect[2]
  for attempt in range(max_tries):
    shrink = 1.0 if attempt < max_tries // 2 else 0.5 ** ((attempt - max_tries // 2) / 10 + 1)
    q = (rect - centre) * patch_ratio
    q = q + rng.uniform(-1, 1, size=(4, 2)) * perspective * patch_ratio * size
    s = np.exp(rng.uniform(np.log(scale[0]), np.log(scale[1]))) * shrink
    a = rng.uniform(-rotation, rotation)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    q = (q * s) @ rot.T
    if not _is_convex(q):
      continue
    room_lo, room_hi = lo - (centre + q.min(0)), hi - (centre + q.max(0))
    if allow_artifacts:
      shift = rng.uniform(-0.5, 0.5, size=2) * size * 0.5 if translation else np.zeros(2)
    elif np.any(room_lo > room_hi):
      continue
    else:
      shift = rng.uniform(room_lo, room_hi) if translation else np.clip(0.0, room_lo, room_hi)
    src = (centre + q + shift).astype(np.float32)
    return cv2.getPerspectiveTransform(src, rect.astype(np.float32)).astype(np.float64)
  raise RuntimeError("could not draw a homography with these ranges; relax them or allow_artifacts")


def _is_convex(q: np.ndarray) -> bool:
  """True if the quadrilateral q (4, 2) is strictly convex with consistent orientation."""
  d = np.roll(q, -1, axis=0) - q
  cross = d[:, 0] * np.roll(d, -1, axis=0)[:, 1] - d[:, 1] * np.roll(d, -1, axis=0)[:, 0]
  return bool(np.all(cross > 1e-6) or np.all(cross < -1e-6))


def apply_homography(h: np.ndarray, points: np.ndarray) -> np.ndarray:
  """Map points (N, 2) float with h (3, 3) -> (N, 2) float64 (NaN where w <= 0)."""
  p = np.concatenate([np.asarray(points, np.float64), np.ones((len(points), 1))], 1) @ h.T
  with np.errstate(divide="ignore", invalid="ignore"):
    out = p[:, :2] / p[:, 2:]
  out[p[:, 2] <= 0] = np.nan
  return out


def warped_valid_mask(h: np.ndarray, height: int, width: int) -> np.ndarray:
  """Target pixels (height, width) uint8 (1/0) whose source position lies in [0, W-1] x [0, H-1].

  Those are exactly the pixels bilinear warping fills from source pixels only.
  """
  ys, xs = np.mgrid[0:height, 0:width]
  src = apply_homography(np.linalg.inv(h), np.stack([xs.ravel(), ys.ravel()], 1))
  eps = 1e-6
  ok = (
    (src[:, 0] >= -eps)
    & (src[:, 0] <= width - 1 + eps)
    & (src[:, 1] >= -eps)
    & (src[:, 1] <= height - 1 + eps)
  )
  return ok.reshape(height, width).astype(np.uint8)


def correspond(h: np.ndarray, points_src: np.ndarray, mask_tgt: np.ndarray):
  """Rounded correspondences: points_src (N, 2) int -> points_tgt (N, 2) int32, valid (N,) bool.

  valid: ``round(H p)`` lies inside the target image and ``mask_tgt`` there is non-zero.
  Invalid entries of points_tgt are clipped into the image (meaningless).
  """
  height, width = mask_tgt.shape
  tgt = apply_homography(h, points_src)
  finite = np.all(np.isfinite(tgt), axis=1)
  r = np.rint(np.where(finite[:, None], tgt, -1.0))
  inside = (
    finite & (r[:, 0] >= 0) & (r[:, 0] <= width - 1) & (r[:, 1] >= 0) & (r[:, 1] <= height - 1)
  )
  xi = np.clip(r[:, 0], 0, width - 1).astype(np.int32)
  yi = np.clip(r[:, 1], 0, height - 1).astype(np.int32)
  valid = inside & (mask_tgt[yi, xi] > 0)
  return np.stack([xi, yi], 1).astype(np.int32), valid


def sample_homographic_pair(
  image_rgb_uint8: np.ndarray,
  rng: np.random.Generator,
  height: int,
  width: int,
  sampling_size: int,
  homography: np.ndarray | None = None,
  **ranges,
) -> dict:
  """One training pair from a photo.

  image_rgb_uint8 (h, w, 3) uint8 is randomly cropped/resized to (height, width);
  ``homography`` (3, 3) overrides the random one (drawn with ``**ranges``, see
  :func:`random_homography`).  Points are drawn without replacement from the
  source pixels whose correspondence is valid; if there are fewer than
  ``sampling_size`` of them the rest are random other pixels with valid False.

  Returns dict: image_src, image_tgt (height, width, 3) uint8; points_src,
  points_tgt (S, 2) int32 (x, y), ``points_tgt = round(H @ points_src)``; valid (S,)
  bool (inside the target and its valid warped area); mask_src, mask_tgt
  (height, width) uint8 (1 = valid); homography (3, 3) float64 source->target.
  """
  img = np.asarray(image_rgb_uint8)
  if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
    raise ValueError(f"image must be (H, W, 3) uint8 RGB, got {img.shape} {img.dtype}")
  if int(height) < 2 or int(width) < 2:
    raise ValueError(f"height and width must be >= 2, got {height}x{width}")
  if int(sampling_size) < 1:
    raise ValueError(f"sampling_size must be >= 1, got {sampling_size}")
  height, width, sampling_size = int(height), int(width), int(sampling_size)
  src = random_crop_resize(img, rng, height, width)
  h = (
    random_homography(rng, height, width, **ranges)
    if homography is None
    else np.asarray(homography, np.float64)
  )
  if h.shape != (3, 3):
    raise ValueError(f"homography must be (3, 3), got {h.shape}")
  tgt = cv2.warpPerspective(
    src,
    h,
    (width, height),
    flags=cv2.INTER_LINEAR,
    borderMode=cv2.BORDER_CONSTANT,
    borderValue=(0, 0, 0),
  )
  mask_src = np.ones((height, width), np.uint8)
  mask_tgt = warped_valid_mask(h, height, width)
  tgt[mask_tgt == 0] = 0
  ys, xs = np.mgrid[0:height, 0:width]
  all_src = np.stack([xs.ravel(), ys.ravel()], 1)
  all_tgt, all_valid = correspond(h, all_src, mask_tgt)
  good, bad = np.flatnonzero(all_valid), np.flatnonzero(~all_valid)
  n_good = min(sampling_size, len(good))
  pick = rng.choice(good, size=n_good, replace=False) if n_good else np.zeros(0, np.int64)
  n_pad = sampling_size - n_good
  if n_pad:
    pool = bad if len(bad) else good
    pad = rng.choice(pool, size=n_pad, replace=n_pad > len(pool))
    pick = np.concatenate([pick, pad])
  valid = np.zeros(sampling_size, bool)
  valid[:n_good] = True
  return {
    "image_src": src,
    "image_tgt": tgt,
    "points_src": all_src[pick].astype(np.int32),
    "points_tgt": all_tgt[pick],
    "valid": valid & all_valid[pick],
    "mask_src": mask_src,
    "mask_tgt": mask_tgt,
    "homography": h,
  }


def iterate_pairs(
  folder, seed: int, height: int, width: int, sampling_size: int, **ranges
) -> Iterator[dict]:
  """Endless stream of pairs from random photos of ``folder`` (reserved files excluded)."""
  photos = list_photos(folder)
  if not photos:
    raise FileNotFoundError(f"no usable photos under {folder}")
  rng = np.random.default_rng(seed)
  while True:
    photo = load_photo(photos[int(rng.integers(len(photos)))])
    yield sample_homographic_pair(photo, rng, height, width, sampling_size, **ranges)
