"""The one-command reconstruction of 4:3 video: frames cropped to the model's size or stretched.

Sequences: the textured-planes presets (slow, planar) and development endoscopy, rendered
once at --height x --width (default 240x320, 4:3) into `--data` (as `sfm_geometry.py`
renders them). Per sequence, `python -m ddl_jax.reconstruct` on its frames:
  cropped    the default: `ddl_jax.video.default_size` picks 128x160 within the model's
             training area, and the frames are scaled by one factor and centre-cropped
  stretched  the frames resized on each axis on its own to the largest multiples of 32
             within that area (96x160: non-square pixels, which COLMAP's camera models
             cannot describe), then given to the same command
Per run: frame size, registered views, points, rotation error (mean after the best global
rotation alignment, deg), relative translation error, seconds. Runs are reused.

  python benchmarks/frame_aspect.py --data /tmp/aspect --out benchmarks/results/frame_aspect.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from types import SimpleNamespace

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

VARIANTS = ("cropped", "stretched")


def stretched_frames(seq: Path, out: Path, area: int, stride: int = 32) -> Path:
  """SEQ's frames resized on each axis on its own to multiples of `stride` within `area`."""
  import cv2
  import numpy as np

  if (out / "images").is_dir():
    return out
  tmp = out.with_name(out.name + ".tmp")
  (tmp / "images").mkdir(parents=True, exist_ok=True)
  for f in sorted((seq / "images").iterdir()):
    img = cv2.imread(str(f))
    h, w = img.shape[:2]
    s = min(1.0, float(np.sqrt(area / (h * w))))
    size = (max(stride, int(w * s) // stride * stride), max(stride, int(h * s) // stride * stride))
    cv2.imwrite(str(tmp / "images" / f.name), cv2.resize(img, size, interpolation=cv2.INTER_AREA))
  if (seq / "mask.png").is_file():  # the field of view, stretched alike
    mask = cv2.imread(str(seq / "mask.png"), cv2.IMREAD_GRAYSCALE)
    cv2.imwrite(str(tmp / "mask.png"), cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST))
  tmp.rename(out)
  return out


def run_one(seq: Path, variant: str, runs: Path, area: int, window: int | None = None) -> dict:
  from ddl_jax import reconstruct
  from ddl_jax.sequences import load_ground_truth
  from ddl_jax.sfm.evaluate import reconstruction_stats
  from ddl_jax.sfm.mapping import load_model

  src = seq if variant == "cropped" else stretched_frames(seq, runs / f"{seq.name}_frames", area)
  out = runs / (f"{seq.name}_{variant}" + (f"_w{window}" if window else ""))
  t0 = time.perf_counter()
  if not (out / "summary.json").is_file():  # summary.json is written also when no view registers
    reconstruct.main([str(src), str(out)] + (["--window", str(window)] if window else []))
  summary = json.loads((out / "summary.json").read_text())
  rec = load_model(out / "sparse" / "0") if (out / "sparse" / "0").is_dir() else None
  st = reconstruction_stats(rec, summary["frames"], load_ground_truth(seq))
  return dict(
    sequence=seq.name,
    variant=variant,
    size=summary["size"],
    registered=st["registered"],
    total=st["total"],
    points=st["points"],
    rotation_error_deg=st.get("rotation_error_deg_rotation_aligned"),
    translation_error_relative=st.get("translation_error_relative"),
    seconds=summary.get("total_seconds", round(time.perf_counter() - t0, 1)),
  )


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--data", required=True, help="sequences and runs (reused)")
  ap.add_argument("--slow", default="3", help="planes seeds of the slow preset")
  ap.add_argument("--planar", default="3", help="planes seeds of the planar preset")
  ap.add_argument("--endoscopy", default="6003", help="development seeds (6000-6023)")
  ap.add_argument("--frames", type=int, default=12)
  ap.add_argument("--height", type=int, default=240)
  ap.add_argument("--width", type=int, default=320)
  ap.add_argument("--area", type=int, default=128 * 160, help="the model's training area (px)")
  ap.add_argument("--window", type=int, help="the reconstruction's --window (default: its own)")
  ap.add_argument("--out")
  a = ap.parse_args(argv)
  from sfm_geometry import render

  r = SimpleNamespace(
    frames=a.frames,
    height=a.height,
    width=a.width,
    endo_frames=a.frames,
    endo_height=a.height,
    endo_width=a.width,
    textures=C.planes_textures(),
  )
  data = Path(a.data)
  jobs = [(d, s) for d in ("slow", "planar") for s in C.parse_seeds(getattr(a, d), False)]
  jobs += [("endoscopy", s) for s in C.parse_seeds(a.endoscopy, True)]
  results = []
  for domain, seed in jobs:
    seq = render(data, domain, seed, r)
    for variant in VARIANTS:
      res = dict(domain=domain, seed=seed, **run_one(seq, variant, data / "runs", a.area, a.window))
      results.append(res)
      print(json.dumps(res), flush=True)

  def fmt(v, spec):
    return "-" if v is None else format(v, spec)

  rows = [
    [
      f"{x['domain']} {x['seed']}",
      x["variant"],
      "x".join(map(str, x["size"])),
      f"{x['registered']}/{x['total']}",
      x["points"],
      fmt(x["rotation_error_deg"], ".3f"),
      fmt(x["translation_error_relative"], ".3f"),
      fmt(x["seconds"], ".0f"),
    ]
    for x in results
  ]
  headers = [
    "sequence",
    "frames",
    "size",
    "views",
    "points",
    "rot. err. (deg)",
    "rel. transl.",
    "s",
  ]
  table = C.print_table(headers, rows)
  C.write_json(
    a.out,
    dict(
      benchmark="frame_aspect",
      machine=C.machine_info(),
      args=vars(a),
      results=results,
      table_md=table,
    ),
  )


if __name__ == "__main__":
  main()
