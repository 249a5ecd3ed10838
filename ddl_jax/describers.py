"""Dense descriptor functions and their per-frame cache, shared by evaluation and SfM.

A *describe_fn* maps images `(B, H, W, 3)` uint8 to descriptor maps `(B, H, W, C)`
(unit-norm along C). This module makes them from a model spec (`describe_fns`, with
`descriptor_tag` naming the weights), from a loaded model (`model_describe_fn`) or as dense
SIFT (`dense_sift_describe_fn`), and keeps the maps of a sequence's frames in a small LRU
(`DescriptorCache`), so that each frame is described once while it is needed.
"""

from __future__ import annotations

import hashlib
import sys
from collections import OrderedDict
from typing import Callable

import cv2
import numpy as np

from ddl_jax.errors import EvalError

#: dense methods `describe_fns` knows
DENSE_METHODS = ("ddl", "dense_sift")


# ----------------------------------------------------------------------------- models


def weights_digest(variables) -> str:
  """Short SHA-1 of a model's variables (names, shapes, dtypes and values).

  Names a model's weights in the SfM stage stamps, so that re-running a pipeline after the
  weights behind a name (e.g. `pretrained` or a workdir) changed recomputes the matches
  instead of reusing the old ones.
  """
  import jax

  h = hashlib.sha1()
  leaves = jax.tree_util.tree_flatten_with_path(variables)[0]
  for path, leaf in sorted(leaves, key=lambda kv: jax.tree_util.keystr(kv[0])):
    a = np.ascontiguousarray(np.asarray(leaf))
    h.update(f"{jax.tree_util.keystr(path)}:{a.dtype}:{a.shape};".encode())
    h.update(a.tobytes())
  return h.hexdigest()[:16]


def model_describe_fn(
  model, variables, batch_size: int = 4, shift_average: bool = False, name: str | None = None
):
  """describe_fn of a loaded model through `ddl_jax.model.describe` (device arrays out).

  With `name` (e.g. the model spec it was loaded from) it carries `descriptor_tag` =
  `"NAME#<weights_digest>"` (+ `"+shift_average"`), which names the weights in SfM's stage
  stamps.
  """
  from ddl_jax.model import describe

  def model_describe(images):
    return describe(model, variables, images, batch_size=batch_size, shift_average=shift_average)

  if name is not None:
    model_describe.descriptor_tag = f"{name}#{weights_digest(variables)}" + (
      "+shift_average" if shift_average else ""
    )
  return model_describe


def describe_fns(methods, model_spec, batch_size: int = 4, shift_average: bool = False) -> dict:
  """Dense `describe_fn` per dense method name (`ddl`, `dense_sift`) among `methods`.

  `model_spec` is anything `ddl_jax.checkpoints.load` takes, or a callable
  `describe_fn(images (B,H,W,3) uint8) -> (B,H,W,C)` used as the `ddl` descriptor.
  A loaded model's function carries `descriptor_tag` = `"SPEC#<weights_digest>"`
  (+ `"+shift_average"` with `shift_average=True`: `ddl_jax.describe`'s 1-px shift
  average, for a loaded model only). `"SPEC_A+SPEC_B+..."` is an ensemble: the models'
  descriptors concatenated, each divided by sqrt(#models), so a match's response is the mean
  of the models' cosine responses (`C` = the sum of the models' descriptor lengths).
  """
  fns = {}
  if "ddl" in methods and callable(model_spec):  # a user's own describe_fn
    if shift_average:
      raise EvalError("shift_average applies to a loaded model, not to a describe_fn callable")
    fns["ddl"] = model_spec
  elif "ddl" in methods and isinstance(model_spec, str) and "+" in model_spec:
    if not all(model_spec.split("+")):
      raise EvalError(f"model {model_spec!r}: an ensemble is 'SPEC_A+SPEC_B', with no empty part")
    fns["ddl"] = _ensemble_describe_fn(
      [describe_fns(["ddl"], s, batch_size, shift_average)["ddl"] for s in model_spec.split("+")]
    )
  elif "ddl" in methods:
    from ddl_jax.checkpoints import load

    model, variables = load(model_spec or "pretrained")
    name = model_spec or "pretrained"
    fns["ddl"] = model_describe_fn(model, variables, batch_size, shift_average, name=name)
  if "dense_sift" in methods:
    fns["dense_sift"] = dense_sift_describe_fn()
  return fns


def _ensemble_describe_fn(parts: list):
  """describe_fn concatenating unit descriptors of `parts` / sqrt(len(parts)): (B,H,W,sum C)."""
  scale = 1.0 / np.sqrt(len(parts))

  def ensemble_describe(imgs):
    return np.concatenate([np.asarray(f(imgs), np.float32) for f in parts], axis=-1) * scale

  ensemble_describe.descriptor_tag = "+".join(f.descriptor_tag for f in parts)
  return ensemble_describe


# ----------------------------------------------------------------------------- dense SIFT


def dense_sift_descriptors(
  image: np.ndarray, step: int = 1, bin_size: int = 4, clip: float = 0.2, smoothing: float = 0.8
) -> np.ndarray:
  """SIFT-like descriptor at every pixel: (H, W, 128) float32, unit L2 norm.

  image (H, W, 3) or (H, W) uint8. Gradient magnitudes are soft-binned into 8 orientations
  (upright, no rotation invariance), pooled over 4x4 spatial cells of `bin_size` px with a
  bilinear (triangle) kernel and a Gaussian window, then SIFT-normalised (L2, clip at
  `clip`, L2). step > 1 computes on a grid and upsamples bilinearly (then renormalises).
  About 0.2 s for 256x320 at step 1 (0.1 s at step 4) on 2 CPU cores.
  """
  gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
  gray = gray.astype(np.float32) / 255.0
  if smoothing > 0:
    gray = cv2.GaussianBlur(gray, (0, 0), smoothing)
  h, w = gray.shape
  gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=1)
  gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=1)
  mag = np.hypot(gx, gy)
  ang = (np.arctan2(gy, gx) % (2 * np.pi)) * (8 / (2 * np.pi))  # in [0, 8)
  lo = np.floor(ang).astype(np.int64) % 8
  frac = ang - np.floor(ang)
  orient = np.zeros((8, h, w), np.float32)
  for o in range(8):
    orient[o] = mag * ((lo == o) * (1 - frac) + (((lo + 1) % 8) == o) * frac)
  # bilinear spatial pooling over a cell of bin_size px
  tri = np.concatenate([np.arange(1, bin_size + 1), np.arange(bin_size - 1, 0, -1)]).astype(
    np.float32
  )
  tri /= tri.sum()
  pooled = np.stack(
    [cv2.sepFilter2D(orient[o], -1, tri, tri, borderType=cv2.BORDER_REFLECT) for o in range(8)]
  )  # (8, H, W)
  # 4x4 cell centres around the pixel, Gaussian window (sigma = half the descriptor width)
  offsets = (np.arange(4) - 1.5) * bin_size
  sigma = 2.0 * bin_size
  ys = np.arange(0, h, step)
  xs = np.arange(0, w, step)
  desc = np.zeros((len(ys), len(xs), 4, 4, 8), np.float32)
  pad = int(np.ceil(2 * bin_size)) + 1
  padded = np.pad(pooled, ((0, 0), (pad, pad), (pad, pad)), mode="reflect")
  for a, dy in enumerate(offsets):
    for b, dx in enumerate(offsets):
      wgt = np.exp(-(dx * dx + dy * dy) / (2 * sigma * sigma))
      # sample pooled maps at (y + dy, x + dx) with bilinear interpolation (half-pixel offsets)
      mx = (xs + dx + pad).astype(np.float32)
      my = (ys + dy + pad).astype(np.float32)
      gx_, gy_ = np.meshgrid(mx, my)
      for o in range(8):
        desc[:, :, a, b, o] = wgt * cv2.remap(padded[o], gx_, gy_, cv2.INTER_LINEAR)
  desc = desc.reshape(len(ys), len(xs), 128)
  desc /= np.maximum(np.linalg.norm(desc, axis=-1, keepdims=True), 1e-8)
  np.minimum(desc, clip, out=desc)
  desc /= np.maximum(np.linalg.norm(desc, axis=-1, keepdims=True), 1e-8)
  if step > 1:
    full = np.empty((h, w, 128), np.float32)
    map_x, map_y = np.meshgrid(
      np.arange(w, dtype=np.float32) / step, np.arange(h, dtype=np.float32) / step
    )
    for c0 in range(0, 128, 4):  # remap handles up to 4 channels
      full[..., c0 : c0 + 4] = cv2.remap(
        np.ascontiguousarray(desc[..., c0 : c0 + 4]),
        map_x,
        map_y,
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
      )
    desc = full / np.maximum(np.linalg.norm(full, axis=-1, keepdims=True), 1e-8)
  return desc


def dense_sift_describe_fn(step: int = 1, bin_size: int = 4):
  """describe_fn(images (B,H,W,3) uint8) -> (B,H,W,128) from `dense_sift_descriptors`."""

  def describe(images: np.ndarray) -> np.ndarray:
    return np.stack(
      [dense_sift_descriptors(im, step=step, bin_size=bin_size) for im in np.asarray(images)]
    )

  describe.__qualname__ = f"dense_sift(step={step},bin_size={bin_size})"
  return describe


# ----------------------------------------------------------------------------- cache


def _is_jax(x) -> bool:
  if "jax" not in sys.modules:
    return False
  import jax

  return isinstance(x, jax.Array)


def stack(arrays: list):
  """Stack numpy arrays with numpy, device arrays on their device."""
  if _is_jax(arrays[0]):
    import jax.numpy as jnp

    return jnp.stack(arrays)
  return np.stack(arrays)


class DescriptorCache:
  """LRU of per-frame descriptor maps (H, W, C), computed in batches by `describe_fn`.

  describe_fn(images (B, H, W, 3) uint8) -> (B, H, W, C); `load(i)` gives frame i's image
  (0 <= i < num_frames). On a miss, `get(i)` describes frame i and the next frames not yet
  held, `batch_size` in all. Maps are kept as returned (numpy, or jax arrays on their
  device), cast to `dtype` unless it is None; at most `capacity` are held (least recently
  used out first). `calls` counts describe_fn calls, `described` the frames described.
  """

  def __init__(
    self,
    describe_fn: Callable,
    load: Callable[[int], np.ndarray],
    num_frames: int,
    capacity: int,
    batch_size: int = 4,
    dtype="float16",
  ):
    self.describe_fn, self.load, self.num_frames = describe_fn, load, num_frames
    self.capacity = max(int(capacity), batch_size, 1)
    self.batch_size = max(int(batch_size), 1)
    self.dtype = np.dtype(dtype) if dtype is not None else None
    self._data: OrderedDict[int, object] = OrderedDict()
    self.calls = 0
    self.described = 0

  def __contains__(self, i: int) -> bool:
    return i in self._data

  def __len__(self) -> int:
    return len(self._data)

  def get(self, i: int):
    """Descriptor map of frame i; describes i and the next missing frames on a miss."""
    if i not in self._data:
      todo = [k for k in range(i, self.num_frames) if k not in self._data][: self.batch_size]
      images = np.stack([self.load(k) for k in todo])
      desc = self.describe_fn(images)
      self.calls += 1
      if tuple(desc.shape[:3]) != images.shape[:3]:
        raise ValueError(
          f"describe_fn returned shape {tuple(desc.shape)} for images "
          f"{images.shape}; expected (B, H, W, C)"
        )
      for b, k in enumerate(todo):
        d = desc[b]
        if self.dtype is not None and d.dtype != self.dtype:
          d = d.astype(self.dtype)
        self._data[k] = d
        self.described += 1
      while len(self._data) > self.capacity:
        oldest = next(iter(self._data))
        if oldest == i:
          self._data.move_to_end(i)
          continue
        self._data.popitem(last=False)
    self._data.move_to_end(i)
    return self._data[i]
