"""Render development sequences with the whole frame in view, to test whether context beyond the rim matters.

  python experiments/full_fov.py --seeds 6000,6003,6007 --out DIR
  python experiments/match_lag.py --seqs DIR/context_seed6000,... --rim-bins 0,6,12,20,30,45 --methods ddl
  python experiments/match_lag.py --seqs DIR/cut_seed6000,... --rim-bins 0,6,12,20,30,45 --methods ddl

Each seed is rendered once as the demo renders it (20 frames, 128x160, same scene, camera path
and noise seeds) but with the field-of-view mask covering the whole frame and the vignetting's
steep drop to black at the rim left out (DIR/fullfov_seed{S}). Two sequence folders are made from that one render, both with the usual
circular mask.png (so keypoint grids, rim distances and the ground truth stay the usual ones):
``context_seed{S}`` keeps the frames as rendered (the scene continues beyond the rim) and
``cut_seed{S}`` sets every pixel outside the usual field of view to 0 (the usual frames). The
difference between the two in `match_lag.py` is the effect of the context beyond the rim alone.
Existing folders are kept.
"""

import argparse
import shutil
from pathlib import Path

import cv2
import numpy as np


def _vignette_without_rim(height: int, width: int) -> np.ndarray:
  """The renderer's radial fall-off (``synthetic.render.vignette``) without its steep drop to 0 at the
  rim, continued beyond it (floored at 0.05), so that the scene stays visible outside the usual view."""
  y, x = np.mgrid[0:height, 0:width].astype(np.float64)
  r = np.hypot(x - (width - 1) / 2.0, y - (height - 1) / 2.0) / (0.525 * np.sqrt(height * width))
  return np.clip(1.0 - 0.55 * r**2, 0.05, 1.0).astype(np.float32)


def make_pair_of_folders(full: Path, out: Path, seed: int, mask: np.ndarray) -> tuple[Path, Path]:
  """From a full-view render, the ``context`` and ``cut`` folders (usual ``mask``, uint8 0/255)."""
  made = []
  for kind in ("context", "cut"):
    dst = out / f"{kind}_seed{seed}"
    if not (dst / "meta.json").is_file():
      tmp = out / f".{kind}_seed{seed}.tmp"
      shutil.rmtree(tmp, ignore_errors=True)
      shutil.copytree(full, tmp)
      cv2.imwrite(str(tmp / "mask.png"), mask)
      if kind == "cut":
        for p in sorted((tmp / "images").iterdir()):
          img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
          img[mask == 0] = 0
          cv2.imwrite(str(p), img)
      tmp.rename(dst)
    made.append(dst)
  return made[0], made[1]


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--seeds", default="6000,6003,6007")
  p.add_argument("--out", type=Path, required=True)
  p.add_argument("--frames", type=int, default=20)
  p.add_argument("--size", default="128x160")
  args = p.parse_args(argv)
  from ddl_jax.data.synthetic import camera, sequence

  height, width = (int(v) for v in args.size.lower().split("x"))
  seeds = [int(s) for s in args.seeds.split(",")]
  if any(5000 <= s <= 5002 for s in seeds):
    raise SystemExit("seeds 5000-5002 are the evaluation sequences: choose others")
  usual = camera.fov_mask(height, width)
  args.out.mkdir(parents=True, exist_ok=True)
  for seed in seeds:
    full = args.out / f"fullfov_seed{seed}"
    if not (full / "meta.json").is_file():
      keep = sequence.fov_mask, sequence.vignette
      sequence.fov_mask = lambda h, w: np.full((h, w), 255, np.uint8)  # the whole frame in view
      sequence.vignette = _vignette_without_rim
      try:  # the demo's rendering arguments (ddl_jax.demo._sequence)
        sequence.generate_sequence(
          full,
          seed=seed,
          frames=args.frames,
          height=height,
          width=width,
          texture_scarcity=0.7,
          num_points=2000,
          overwrite=True,
        )
      finally:
        sequence.fov_mask, sequence.vignette = keep
    context, cut = make_pair_of_folders(full, args.out, seed, usual)
    print(f"seed {seed}: {context} {cut}", flush=True)


if __name__ == "__main__":
  main()
