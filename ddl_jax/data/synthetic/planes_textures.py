"""Textures for the textured-planes renderer (`ddl_jax.data.synthetic.planes`).

Photographs from the folders found on this machine (Debian's ``opencv-doc`` examples,
scikit-image's data files) or from a folder the caller names, with the files reserved for
independent evaluation excluded; procedural photo-like textures when there are none.
"""

from __future__ import annotations

import hashlib
import importlib.util
import pathlib
import re

import cv2
import numpy as np

from ddl_jax.data.homography import PHOTO_SUFFIXES, load_photo
from ddl_jax.data.homography import is_reserved as _homography_reserved

PHOTO_FOLDERS = ("/usr/share/doc/opencv-doc/examples/data",)

# Reserved for independent evaluation (acceptance tests on held-out photographs): these files
# must never be used as textures, whatever folder they are found in (case-insensitive, also
# when .gz-compressed).
RESERVED_PREFIXES = ("graf", "aloe", "leuven", "motorcycle_")
RESERVED_NAMES = frozenset({"h1to3p.xml", "building.jpg", "fruits.jpg"})


def is_reserved_texture(path) -> bool:
  """True for files reserved for independent evaluation (see RESERVED_PREFIXES)."""
  name = pathlib.Path(path).name.lower()
  name = name[:-3] if name.endswith(".gz") else name
  return name in RESERVED_NAMES or name.startswith(RESERVED_PREFIXES) or _homography_reserved(path)


def default_photo_folders() -> list[pathlib.Path]:
  """Photo folders present on this machine: opencv-doc's examples and scikit-image's data."""
  out = [pathlib.Path(p) for p in PHOTO_FOLDERS]
  spec = importlib.util.find_spec("skimage")  # located, not imported
  if spec is not None and spec.origin:
    out.append(pathlib.Path(spec.origin).parent / "data")
  return [p for p in out if p.is_dir()]


def list_texture_photos(folders) -> list[pathlib.Path]:
  """Sorted photo files directly inside ``folders``, reserved files excluded."""
  out = []
  for folder in folders:
    for p in sorted(pathlib.Path(folder).iterdir()):
      base = p.name.lower()[:-3] if p.name.lower().endswith(".gz") else p.name.lower()
      if p.is_file() and pathlib.Path(base).suffix in PHOTO_SUFFIXES and not is_reserved_texture(p):
        out.append(p)
  return out


def texture_quality_ok(img: np.ndarray, min_side: int = 160) -> bool:
  """Textured enough and not periodic: most 32 px blocks have gradients, no strong repetition."""
  if min(img.shape[:2]) < min_side:
    return False
  g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32)
  s = 128.0 / min(g.shape)
  g = cv2.resize(g, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)[:128, :128]
  mag = np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1)) / 8.0
  blocks = mag.reshape(8, 16, 8, 16).mean((1, 3))
  hp = g - cv2.GaussianBlur(g, (0, 0), 4.0)
  ac = np.fft.fftshift(np.fft.ifft2(np.abs(np.fft.fft2(hp)) ** 2).real)
  ac /= max(ac[64, 64], 1e-9)
  r = np.hypot(*np.mgrid[-64:64, -64:64])
  return bool((blocks > 4.0).mean() >= 0.7 and ac[(r > 3) & (r < 50)].max() < 0.6)


def procedural_texture(rng: np.random.Generator, size: int = 384) -> np.ndarray:
  """Photo-like fallback texture (size, size, 3) uint8: coloured multi-scale noise and shapes."""
  tex = np.zeros((size, size, 3), np.float32)
  for cells, weight in ((16, 1.0), (48, 0.7), (150, 0.4)):  # blob sizes ~ size / cells
    n = min(cells, size)
    low = cv2.GaussianBlur(rng.standard_normal((n, n, 3)).astype(np.float32), (0, 0), 1.0)
    low = cv2.resize(low, (size, size), interpolation=cv2.INTER_CUBIC)
    tex += weight * low / (low.std() + 1e-8)
  tex = (tex - tex.min()) / (tex.max() - tex.min()) * 255.0
  for _ in range(40):
    col = tuple(float(c) for c in rng.uniform(0, 255, 3))
    p, q = rng.integers(0, size, 2), rng.integers(max(2, size // 60), max(3, size // 6), 2)
    if rng.random() < 0.5:
      cv2.rectangle(tex, tuple(map(int, p)), tuple(map(int, p + q)), col, -1)
    else:
      cv2.ellipse(tex, tuple(map(int, p)), tuple(map(int, q // 2)), 0.0, 0, 360, col, -1)
  return np.clip(cv2.GaussianBlur(tex, (0, 0), 0.7), 0, 255).astype(np.uint8)


def _pick_photos(rng: np.random.Generator, photos, count: int):
  """Up to ``count`` (path, image) photos: a random family (name without digits), then a member."""
  families: dict[str, list] = {}
  for p in photos:
    families.setdefault(re.sub(r"[0-9]+", "", p.name.lower()), []).append(p)
  picked = []
  while families and len(picked) < count:
    fam = sorted(families)[int(rng.integers(len(families)))]
    p = families[fam].pop(int(rng.integers(len(families[fam]))))
    if not families[fam]:
      del families[fam]
    try:
      img = load_photo(p)
    except ValueError:
      continue
    if texture_quality_ok(img):
      picked.append((p, img))
  return picked


def load_textures(textures, rng: np.random.Generator, count: int):
  """``count`` texture images (uint8 RGB) and a provenance dict for meta.json.

  textures: "auto" (photo folders found here, else procedural), "procedural", or a folder.
  """
  if textures == "procedural":
    folders, info = [], {"source": "procedural", "reason": "requested"}
  elif textures == "auto":
    folders = default_photo_folders()
    info = {"source": "procedural", "reason": "no photo folder found"}
  else:
    folders = [pathlib.Path(textures)]
    if not folders[0].is_dir():
      raise ValueError(f"textures: {textures} is not a folder (or 'auto', 'procedural')")
  picked = _pick_photos(rng, list_texture_photos(folders), count) if folders else []
  if not picked and textures not in ("auto", "procedural"):
    raise ValueError(f"textures: no usable, non-reserved, textured photo in {textures}")
  if not picked:
    if folders:
      info = {"source": "procedural", "reason": f"no usable photo in {list(map(str, folders))}"}
    return [procedural_texture(rng) for _ in range(count)], info
  files = [picked[k % len(picked)][0] for k in range(count)]
  info = {
    "source": "photos",
    "folders": [str(f) for f in folders],
    "files": [p.name for p in files],
    "sha256": {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in set(files)},
  }
  return [picked[k % len(picked)][1] for k in range(count)], info
