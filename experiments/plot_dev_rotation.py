"""Picture of per-sequence rotation errors: a reference run against a baseline, and variants.

  python experiments/plot_dev_rotation.py --seeds 6000-6023 --out rotation.png \\
      --reference "ddl (shipped)=DEV/sfm{seed}/dense_grid_step2_keypointsgrid_window3" \\
      --baseline "SIFT=DEV/sfm{seed}/sift_window4" \\
      --variant "shift-averaged=DEV/sfm{seed}/dense_shiftavg_window3_grid2" ...

Each run is LABEL=PATTERN[,PATTERN...]: `run_sfm` output folders with `{seed}` in place of the
seed; the first pattern whose folder has a stats.json is used (so runs split over several
roots can be named together). Reads `rotation_error_deg_rotation_aligned` from each
stats.json and draws (OpenCV only, no plotting library) two log-scale panels: left, the
reference's error against the baseline's, one dot per sequence, with the diagonal (above it:
the reference is worse); right, every run per sequence, the sequences sorted by the
reference's error. Prints the table it drew. A missing run is left out (and said so).
"""

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

COLORS = [
  (0, 0, 0),
  (200, 60, 30),
  (30, 120, 220),
  (40, 160, 60),
  (150, 60, 170),
  (230, 150, 0),
  (120, 120, 120),
]  # RGB: reference first, then baseline and variants
LO, HI = 0.1, 20.0  # degrees, the log axes' range


def parse_seeds(text: str) -> list[int]:
  """'6000-6003,6010' -> [6000, 6001, 6002, 6003, 6010]."""
  seeds = []
  for part in text.split(","):
    a, _, b = part.partition("-")
    seeds += list(range(int(a), int(b) + 1)) if b else [int(a)]
  return seeds


def parse_run(spec: str) -> tuple[str, list[str]]:
  label, sep, patterns = spec.partition("=")
  if not sep or not label or "{seed}" not in patterns:
    raise SystemExit(f"run spec must be LABEL=PATTERN with {{seed}} in the pattern, got {spec!r}")
  return label, patterns.split(",")


def read_errors(patterns: list[str], seeds: list[int]) -> dict[int, float]:
  """{seed: rotation error (deg)} for the seeds with a finished run (first matching pattern)."""
  out = {}
  for s in seeds:
    for p in patterns:
      stats = Path(p.format(seed=s)) / "stats.json"
      if stats.is_file():
        v = json.loads(stats.read_text()).get("rotation_error_deg_rotation_aligned")
        if v is not None:
          out[s] = float(v)
        break
  return out


def log_position(value, lo: float, hi: float, start: int, end: int):
  """Pixel coordinate(s) of value(s) on a log axis from lo (at start) to hi (at end), clipped."""
  v = np.clip(np.asarray(value, np.float64), lo, hi)
  t = (np.log(v) - np.log(lo)) / (np.log(hi) - np.log(lo))
  return np.rint(start + t * (end - start)).astype(int)


def _text(img, s, xy, scale=0.45, color=(0, 0, 0)):
  cv2.putText(img, s, xy, cv2.FONT_HERSHEY_SIMPLEX, scale, color, 1, cv2.LINE_AA)


def _log_axis(img, x0, x1, y0, y1, vertical: bool):
  for t in (0.1, 0.2, 0.5, 1, 2, 5, 10, 20):
    if vertical:
      y = int(log_position(t, LO, HI, y1, y0))
      cv2.line(img, (x0 - 4, y), (x1, y), (225, 225, 225), 1)
      _text(img, f"{t:g}", (x0 - 34, y + 4), 0.4)
    else:
      x = int(log_position(t, LO, HI, x0, x1))
      cv2.line(img, (x, y0), (x, y1 + 4), (225, 225, 225), 1)
      _text(img, f"{t:g}", (x - 8, y1 + 18), 0.4)


def draw(
  runs: dict[str, dict[int, float]], seeds: list[int], width: int = 1100, height: int = 480
) -> np.ndarray:
  """(height, width, 3) uint8 RGB figure; runs: label -> {seed: error}, reference first, baseline second."""
  img = np.full((height, width, 3), 255, np.uint8)
  labels = list(runs)
  ref, base = runs[labels[0]], runs[labels[1]]
  top, bottom = 40, height - 80
  # left panel: reference (y) against baseline (x)
  lx0, lx1 = 60, 60 + (bottom - top)
  _log_axis(img, lx0, lx1, top, bottom, vertical=True)
  _log_axis(img, lx0, lx1, top, bottom, vertical=False)
  cv2.rectangle(img, (lx0, top), (lx1, bottom), (0, 0, 0), 1)
  cv2.line(img, (lx0, bottom), (lx1, top), (150, 150, 150), 1, cv2.LINE_AA)
  both = [s for s in seeds if s in ref and s in base]
  above = sum(ref[s] > base[s] for s in both)
  for s in both:
    p = (
      int(log_position(base[s], LO, HI, lx0, lx1)),
      int(log_position(ref[s], LO, HI, bottom, top)),
    )
    cv2.circle(img, p, 4, COLORS[0], -1, cv2.LINE_AA)
  _text(
    img,
    f"{labels[0]} (y) vs {labels[1]} (x), deg: above the diagonal on {above} of {len(both)}",
    (lx0 - 40, top - 14),
    0.45,
  )
  _text(img, f"{labels[1]} rotation error (deg)", (lx0 + 60, bottom + 40), 0.45)
  # right panel: every run per sequence, sorted by the reference's error
  rx0, rx1 = lx1 + 90, width - 20
  order = sorted((s for s in seeds if s in ref), key=lambda s: ref[s])
  _log_axis(img, rx0, rx1, top, bottom, vertical=True)
  cv2.rectangle(img, (rx0, top), (rx1, bottom), (0, 0, 0), 1)
  step = (rx1 - rx0) / max(len(order), 1)
  for k, s in enumerate(order):
    x = int(rx0 + (k + 0.5) * step)
    vals = [(i, r[s]) for i, r in enumerate(runs.values()) if s in r]
    ys = [int(log_position(v, LO, HI, bottom, top)) for _, v in vals]
    cv2.line(img, (x, min(ys)), (x, max(ys)), (200, 200, 200), 1)
    for (i, _), y in sorted(zip(vals, ys), key=lambda t: -t[0][0]):  # reference drawn last (on top)
      if i == 0:
        cv2.circle(img, (x, y), 5, COLORS[0], -1, cv2.LINE_AA)
      elif i == 1:
        cv2.drawMarker(img, (x, y), COLORS[1], cv2.MARKER_TILTED_CROSS, 9, 2, cv2.LINE_AA)
      else:
        cv2.circle(img, (x, y), 4, COLORS[i % len(COLORS)], 1, cv2.LINE_AA)
    if step >= 40 or k % 2 == 0:  # every label where they fit, else every other one
      _text(img, str(s), (x - 14, bottom + 16), 0.33)
  _text(img, f"per sequence, sorted by {labels[0]}'s error (deg)", (rx0, top - 14), 0.45)
  lx, ly = 20, height - 12  # legend: one row under both panels
  for i, label in enumerate(labels):
    c = COLORS[i % len(COLORS)]
    if i == 1:
      cv2.drawMarker(img, (lx, ly - 4), c, cv2.MARKER_TILTED_CROSS, 9, 2, cv2.LINE_AA)
    else:
      cv2.circle(img, (lx, ly - 4), 4 if i else 5, c, 1 if i else -1, cv2.LINE_AA)
    _text(img, label, (lx + 10, ly), 0.4, c)
    lx += 22 + cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)[0][0]
  return img


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--seeds", default="6000-6023")
  p.add_argument("--reference", required=True, help="LABEL=PATTERN (the dots of the left panel, y)")
  p.add_argument("--baseline", required=True, help="LABEL=PATTERN (the left panel's x)")
  p.add_argument(
    "--variant", action="append", default=[], help="LABEL=PATTERN, repeatable (right panel)"
  )
  p.add_argument("--out", type=Path, required=True, help="PNG to write")
  args = p.parse_args(argv)
  seeds = parse_seeds(args.seeds)
  runs = {}
  for spec in [args.reference, args.baseline, *args.variant]:
    label, patterns = parse_run(spec)
    runs[label] = read_errors(patterns, seeds)
    missing = [s for s in seeds if s not in runs[label]]
    if missing:
      print(f"{label}: no finished run for seeds {missing}")
  if not runs[next(iter(runs))]:
    raise SystemExit("the reference has no finished run for any of the seeds")
  print("| seed | " + " | ".join(runs) + " |\n|---:|" + "---:|" * len(runs))
  for s in seeds:
    print(f"| {s} | " + " | ".join(f"{r[s]:.2f}" if s in r else "-" for r in runs.values()) + " |")
  from ddl_jax.viz import write_png

  args.out.parent.mkdir(parents=True, exist_ok=True)
  write_png(args.out, draw(runs, seeds))
  print(f"wrote {args.out}")


if __name__ == "__main__":
  main()
