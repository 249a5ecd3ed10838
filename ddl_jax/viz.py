"""Pictures: heatmap panels (paper Fig. 3), match lines, flow maps (Fig. 4)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def _cross(img, xy, color, size=5, thickness=1):
  x, y = int(round(float(xy[0]))), int(round(float(xy[1])))
  cv2.line(img, (x - size, y), (x + size, y), color, thickness, cv2.LINE_AA)
  cv2.line(img, (x, y - size), (x, y + size), color, thickness, cv2.LINE_AA)


def display_heatmap(heatmap: np.ndarray, scale: float = 20.0) -> np.ndarray:
  """`(H, W)` cosine heatmap -> `(H, W)` in [0, 1]: spatial softmax of `(scale/2) c`, / max.

  The normalisation the paper uses for its Fig. 3.
  """
  z = 0.5 * scale * np.asarray(heatmap, np.float64)
  p = np.exp(z - z.max())
  p /= p.sum()
  return p / p.max()


def colorize(values01: np.ndarray) -> np.ndarray:
  """`(H, W)` in [0, 1] -> `(H, W, 3)` uint8 RGB (jet colormap)."""
  u8 = np.clip(np.asarray(values01) * 255.0, 0, 255).astype(np.uint8)
  return cv2.cvtColor(cv2.applyColorMap(u8, cv2.COLORMAP_JET), cv2.COLOR_BGR2RGB)


def heatmap_panel(
  image_src, image_tgt, point_src, point_tgt, heatmap, predicted=None, scale: float = 20.0
) -> np.ndarray:
  """One row of the paper's Fig. 3: source, target, heatmap over the target.

  Args:
    image_src, image_tgt: `(H, W, 3)` uint8 RGB.
    point_src, point_tgt: `(2,)` (x, y) ground-truth correspondence (green crosses).
    heatmap: `(H, W)` cosine similarities of the source descriptor over the target.
    predicted: optional `(2,)` arg-max location (red cross); default the heatmap arg-max.

  Returns:
    `(H, 3W, 3)` uint8 RGB; the pixel error is written on the heatmap.
  """
  h, w = heatmap.shape
  if predicted is None:
    l = int(np.argmax(heatmap))
    predicted = (l % w, l // w)
  src = np.ascontiguousarray(image_src).copy()
  tgt = np.ascontiguousarray(image_tgt).copy()
  hm = colorize(display_heatmap(heatmap, scale))
  hm = (0.7 * hm + 0.3 * tgt).astype(np.uint8)
  green, red = (0, 255, 0), (255, 0, 0)
  _cross(src, point_src, green)
  _cross(tgt, point_tgt, green)
  _cross(hm, point_tgt, green)
  _cross(hm, predicted, red)
  err = float(np.hypot(predicted[0] - point_tgt[0], predicted[1] - point_tgt[1]))
  cv2.putText(
    hm,
    f"{err:.1f}px",
    (3, max(12, h // 12)),
    cv2.FONT_HERSHEY_SIMPLEX,
    max(0.3, h / 640),
    (255, 255, 255),
    1,
    cv2.LINE_AA,
  )
  return np.concatenate([src, tgt, hm], axis=1)


def match_image(
  image_a, image_b, points_a, points_b, max_lines: int = 200, seed: int = 0, colors=None
) -> np.ndarray:
  """Side-by-side `(H, 2W, 3)` picture with lines between `(N, 2)` matched points."""
  a = np.ascontiguousarray(image_a).copy()
  b = np.ascontiguousarray(image_b).copy()
  canvas = np.concatenate([a, b], axis=1)
  w = a.shape[1]
  n = len(points_a)
  idx = np.random.default_rng(seed).permutation(n)[:max_lines]
  for k in idx:
    color = (
      tuple(int(c) for c in colors[k])
      if colors is not None
      else tuple(
        int(c)
        for c in cv2.cvtColor(
          np.uint8([[[int(180 * k / max(n, 1)), 255, 255]]]), cv2.COLOR_HSV2RGB
        )[0, 0]
      )
    )
    pa = (int(points_a[k][0]), int(points_a[k][1]))
    pb = (int(points_b[k][0]) + w, int(points_b[k][1]))
    cv2.line(canvas, pa, pb, color, 1, cv2.LINE_AA)
    cv2.circle(canvas, pa, 2, color, -1)
    cv2.circle(canvas, pb, 2, color, -1)
  return canvas


def flow_image(
  flow: np.ndarray, valid: np.ndarray, max_magnitude: float | None = None
) -> np.ndarray:
  """`(H, W, 2)` flow and `(H, W)` validity -> `(H, W, 3)` uint8 RGB (hue = direction,
  value = magnitude; invalid pixels black), as in the paper's Fig. 4."""
  fx, fy = flow[..., 0].astype(np.float32), flow[..., 1].astype(np.float32)
  mag, ang = cv2.cartToPolar(fx, fy)
  m = max_magnitude or (float(np.percentile(mag[valid], 99)) if valid.any() else 1.0) or 1.0
  hsv = np.zeros((*flow.shape[:2], 3), np.uint8)
  hsv[..., 0] = (ang * 90 / np.pi).astype(np.uint8)
  hsv[..., 1] = 255
  hsv[..., 2] = np.clip(mag / m * 255, 0, 255).astype(np.uint8)
  rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
  rgb[~valid] = 0
  return rgb


def write_png(path, image_rgb: np.ndarray) -> Path:
  """Write an RGB uint8 image (atomically) and return the path."""
  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_name(f".{path.name}.tmp.png")
  if not cv2.imwrite(str(tmp), cv2.cvtColor(np.ascontiguousarray(image_rgb), cv2.COLOR_RGB2BGR)):
    raise OSError(f"could not write {path}")
  tmp.replace(path)
  return path


def heatmap_figure(model, variables, batch: dict, rows: int = 2, scale: float = 20.0) -> np.ndarray:
  """Paper Fig. 3 style panels (source, target, heatmap), one row per pair of a training batch.

  For each of the first `rows` pairs of `batch` (the training batch format), the first
  valid correspondence's source descriptor is compared with every target pixel
  (`ddl_jax.losses.poi_heatmaps`) and drawn by `heatmap_panel`. Returns `(rows * H, 3W, 3)`
  uint8 RGB.
  """
  import jax.numpy as jnp

  from ddl_jax.losses import poi_heatmaps
  from ddl_jax.model import describe

  b = min(rows, batch["image_src"].shape[0])
  imgs = np.concatenate([batch["image_src"][:b], batch["image_tgt"][:b]])
  desc = describe(model, variables, imgs, batch_size=len(imgs))
  out = []
  for r in range(b):
    s = int(np.argmax(batch["valid"][r])) if batch["valid"][r].any() else 0
    ps, pt = batch["points_src"][r, s], batch["points_tgt"][r, s]
    heat = poi_heatmaps(
      desc[r : r + 1], desc[b + r : b + r + 1], jnp.asarray(ps[None, None], jnp.float32)
    )
    out.append(
      heatmap_panel(
        batch["image_src"][r], batch["image_tgt"][r], ps, pt, np.asarray(heat)[0, 0], scale=scale
      )
    )
  return np.concatenate(out, axis=0)
