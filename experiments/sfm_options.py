"""SfM settings study on development sequences (never the evaluation seeds 5000-5002).

  python experiments/sfm_options.py --seeds 6000,6001,6002,6003 --out DEV \\
      --methods dense,sift --variants colmap,auto,auto_subpixel

Renders each held-out synthetic sequence as the demo does (20 frames, 128x160), runs
`ddl_jax.sfm.run_sfm` for every method and variant with the shipped model, and prints one
row per run: registered views, sparse points, rotation error (deg, after the best global
rotation) and the median / worst consecutive-pair relative rotation error, then the mean,
median and worst rotation error of each method and variant over the seeds. Variants share
the matches where they can (only the changed stages rerun). This is how the pipeline's
`threshold_scale="auto"` default and the demo's settings were chosen (docs/results.md).
`--shift-average` gives the learned descriptor `ddl_jax.describe(..., shift_average=True)` (its
run folders end in `_shiftavg`).
`--size 256x320` renders the sequences at another size (same scenes and camera paths; give it its
own `--out`, the sequence folders are named by seed only).
`--lag-correction=LAG,RADIAL` (with "=": the values are negative) moves each dense target against a
measured lag before the database (`experiments/match_lag.py`'s fit: LAG px along the motion, RADIAL px
per px from the image centre): the pipeline's sub-pixel target (`ddl_jax.matching.refine_subpixel`,
replaced in this process by `lag_corrected_refine`) is moved by -LAG along its matched displacement and
by -RADIAL times its offset from the centre, then rounded to the pixel, so that targets merge with the
grid as usual (run folders end in `_lagfixLAG_RADIAL`). Each row also gives the consecutive pairs' rotation-angle
shortfall (`experiments/relative_rotations.py`: estimated minus true angle, mean per pair).
"""

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from relative_rotations import consecutive_rotations  # noqa: E402

VARIANTS = {  # name -> run_sfm keyword arguments
  "colmap": dict(threshold_scale="colmap"),  # COLMAP's pixel thresholds
  "auto": dict(threshold_scale="auto"),  # scaled to the image size (default)
  "auto_subpixel": dict(threshold_scale="auto", subpixel=True),
  "auto_window30": dict(threshold_scale="auto", window=30),
  "auto_bidirectional": dict(threshold_scale="auto", bidirectional=True),
  "auto_window4": dict(threshold_scale="auto", window=4),
  "auto_window4_kp800": dict(threshold_scale="auto", window=4, max_keypoints=800),
  "auto_window4_grid2": dict(threshold_scale="auto", window=4, keypoints="grid", grid_step=2),
  "auto_window4_grid2_subpixel": dict(
    threshold_scale="auto", window=4, keypoints="grid", grid_step=2, subpixel=True
  ),
  "auto_grid2": dict(threshold_scale="auto", keypoints="grid", grid_step=2),  # window 8
  "auto_window4_grid3": dict(threshold_scale="auto", window=4, keypoints="grid", grid_step=3),
  "auto_window4_grid1": dict(threshold_scale="auto", window=4, keypoints="grid", grid_step=1),
  "auto_window4_kp400": dict(threshold_scale="auto", window=4, max_keypoints=400),
  "auto_window2_grid2": dict(threshold_scale="auto", window=2, keypoints="grid", grid_step=2),
  "auto_window3_grid2": dict(threshold_scale="auto", window=3, keypoints="grid", grid_step=2),
  "auto_window3": dict(threshold_scale="auto", window=3),
  "auto_window6_grid2": dict(threshold_scale="auto", window=6, keypoints="grid", grid_step=2),
  # for --size 256x320: a 4-px grid gives as many source points as the 2-px grid at 128x160
  "auto_window3_grid4": dict(threshold_scale="auto", window=3, keypoints="grid", grid_step=4),
  # COLMAP drops points triangulated under 3 deg (default 1.5)
  "auto_window3_grid2_tri3": dict(
    threshold_scale="auto",
    window=3,
    keypoints="grid",
    grid_step=2,
    mapper_options={"triangulation.min_angle": 3.0, "mapper.filter_min_tri_angle": 3.0},
  ),
  "auto_window4_grid2_cycle1": dict(
    threshold_scale="auto", window=4, keypoints="grid", grid_step=2, cycle_threshold=1.0
  ),
  "auto_window2_grid2_cycle1": dict(
    threshold_scale="auto", window=2, keypoints="grid", grid_step=2, cycle_threshold=1.0
  ),
  # no source or target within 12 / 20 px of the field-of-view rim
  "auto_window3_grid2_rim12": dict(
    threshold_scale="auto",
    window=3,
    keypoints="grid",
    grid_step=2,
    mask_margin=12,
    target_mask_margin=12,
  ),
  "auto_window3_grid2_rim20": dict(
    threshold_scale="auto",
    window=3,
    keypoints="grid",
    grid_step=2,
    mask_margin=20,
    target_mask_margin=20,
  ),
  # the demo's ddl settings: each pair matched in both directions
  "auto_window3_grid2_bidirectional": dict(
    threshold_scale="auto", window=3, keypoints="grid", grid_step=2, bidirectional=True
  ),
  # half the scaled thresholds (RANSAC 0.5 px at 128x160)
  "half_window4_grid2": dict(threshold_scale=0.125, window=4, keypoints="grid", grid_step=2),
}


def lag_corrected_refine(refine, lag: float, radial: float):
  """`refine_subpixel` -> targets (N, 2) moved by -lag along (target - source) and by -radial * (target -
  centre), rounded to the pixel and clipped to the image (see the module docstring)."""

  def corrected(desc_a, desc_b, points_a, points_b):
    sub = np.asarray(refine(desc_a, desc_b, points_a, points_b), np.float64)
    h, w = desc_b.shape[:2]
    flow = sub - np.rint(np.asarray(points_a, np.float64))
    unit = flow / np.maximum(np.linalg.norm(flow, axis=1, keepdims=True), 1e-9)
    out = np.rint(sub - lag * unit - radial * (sub - np.array([w / 2.0, h / 2.0])))
    return np.clip(out, 0, [w - 1, h - 1]).astype(np.float32)

  return corrected


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--seeds", default="6000,6001,6002,6003")
  p.add_argument("--methods", default="dense,sift")
  p.add_argument("--variants", default="colmap,auto")
  p.add_argument(
    "--model",
    default="pretrained",
    help="model spec (as for ddl_jax.load); 'A+B' for an ensemble of models "
    "(ddl_jax.evaluation.describe_fns)",
  )
  p.add_argument(
    "--shift-average",
    action="store_true",
    help="ddl descriptors averaged over 1-px input shifts (ddl_jax.describe(..., shift_average=True))",
  )
  p.add_argument("--out", type=Path, default=Path("dev_sfm"))
  p.add_argument(
    "--size",
    default="128x160",
    help="HxW of the rendered sequences (the demo's 128x160); use a separate --out per size",
  )
  p.add_argument(
    "--lag-correction",
    default="",
    metavar="LAG,RADIAL",
    help="move dense targets against a measured lag (match_lag.py's fit), e.g. --lag-correction=-0.15,-0.0025 (with =)",
  )
  args = p.parse_args(argv)
  from ddl_jax import demo, matching
  from ddl_jax.evaluation import describe_fns
  from ddl_jax.sfm import SfMConf, run_sfm

  seeds = [int(s) for s in args.seeds.split(",")]
  height, width = (int(v) for v in args.size.lower().split("x"))
  if any(5000 <= s <= 5002 for s in seeds):
    raise SystemExit("seeds 5000-5002 are the evaluation sequences: choose others")
  methods, variants = args.methods.split(","), args.variants.split(",")
  lagfix = tuple(float(v) for v in args.lag_correction.split(",")) if args.lag_correction else None
  lagtag = (
    ""  # names the run folders and the descriptor (so corrected matches never reuse plain ones)
  )
  if lagfix is not None:
    if len(lagfix) != 2:
      raise SystemExit(f"--lag-correction: LAG,RADIAL, got {args.lag_correction}")
    matching.refine_subpixel = lag_corrected_refine(matching.refine_subpixel, *lagfix)
    lagtag = f"_lagfix{lagfix[0]:g}_{lagfix[1]:g}"
  fns = (
    describe_fns(["ddl"], args.model, shift_average=args.shift_average)
    if "dense" in methods
    else {}
  )
  rows = [
    "| seed | method | variant | registered | points | rotation error | rel. median | rel. worst | "
    "angle shortfall per pair |",
    "|---:|---|---|---:|---:|---:|---:|---:|---:|",
  ]
  errors = {}  # (method, variant) -> rotation errors over the seeds
  for seed in seeds:
    seq = demo._sequence(args.out, seed, 20, height, width)
    for m in methods:
      for v in variants:
        kw = {"window": 8, "seed": 0, "num_threads": 2, **VARIANTS[v]}
        tag = "".join(
          f"_{k}{val}"
          for k, val in sorted(kw.items())
          if k in ("subpixel", "window", "bidirectional", "max_keypoints", "keypoints", "grid_step")
          and val not in (False, 8, "dog")
        )
        for k, val in sorted((kw.get("mapper_options") or {}).items()):
          tag += f"_{k.split('.')[-1]}{val:g}"
        if kw.get("mask_margin", 3) != 3 or kw.get("target_mask_margin", 0):
          tag += f"_rim{kw.get('mask_margin', 3)}-{kw.get('target_mask_margin', 0)}"
        if kw.get("cycle_threshold", 3.0) != 3.0:
          tag += f"_cycle{kw['cycle_threshold']:g}"
        if not isinstance(kw.get("threshold_scale"), str):  # a number: its own folder
          tag += f"_thr{kw['threshold_scale']}"
        if m == "dense" and args.shift_average:
          tag += "_shiftavg"
        if m == "dense" and "+" in args.model:
          tag += f"_ensemble{len(args.model.split('+'))}"
        if m == "dense" and lagfix is not None:
          tag += lagtag
          kw["subpixel"] = True
        out = args.out / f"sfm{seed}" / (m + tag)
        if m == "dense":
          st = run_sfm(
            seq,
            out,
            method="dense",
            conf=SfMConf.from_flat(kw),
            describe_fn=fns["ddl"],
            descriptor_tag=fns["ddl"].descriptor_tag + lagtag,
          )
        else:
          kw.pop("subpixel", None)
          kw.pop("bidirectional", None)
          kw.pop("cycle_threshold", None)
          kw.pop("target_mask_margin", None)
          st = run_sfm(seq, out, m, SfMConf.from_flat({**kw, "colmap_preset": "paper_dog"}))
        try:
          names, errs, short = consecutive_rotations(seq, out / "sparse")
          rel = f"{np.median(errs):.2f} | {max(errs):.2f} | {np.mean(short):+.3f}"
        except (OSError, ValueError):
          rel = "- | - | -"
        rot = st.get("rotation_error_deg_rotation_aligned")
        rot = float("nan") if rot is None else rot  # None: no model to align
        row = (
          f"| {seed} | {m} | {v} | {st['registered']}/{st['total']} | {st['points']} | "
          f"{rot:.2f} | {rel} |"
        )
        rows.append(row)
        errors.setdefault((m, v), []).append(rot)
        print(row, flush=True)
  print("\n".join(rows))
  print(
    "\n| method | variant | sequences | rotation error, mean | median | worst |\n|---|---|---:|---:|---:|---:|"
  )
  for (m, v), e in errors.items():
    e = np.asarray(e, np.float64)  # NaN where a reconstruction could not be aligned
    print(f"| {m} | {v} | {len(e)} | {np.mean(e):.2f} | {np.median(e):.2f} | {np.max(e):.2f} |")


if __name__ == "__main__":
  main()
