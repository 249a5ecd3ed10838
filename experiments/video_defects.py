"""The video conf on footage with the defects of real video: dark and blurred frames, a cut.

Per development seed S (`--geometry endoscopy`: 20 frames at 128x160; `slow` or `planar`: the
planes test bed, 20 frames at 120x160, seeds 0-5; rendered as `benchmarks/sfm_geometry.py`
does) the sequence is copied with one defect:

- `clean`: none;
- `dark`: the middle frame black (a dropped frame, the light off for a moment);
- `blur`: the three middle frames blurred (Gaussian, sigma 6 px: the scope moved fast);
- `cut`: the second half replaced by the first half of seed S + 1 (another place; no ground
  truth);
- `flicker`: every frame's brightness scaled by a random gain in [0.6, 1.4] (automatic gain
  and exposure);
- `glare`: the middle frame's brightness tripled (saturated; light reflected into the lens).

and reconstructed with `run_sfm` (the video conf, the shipped model, the true intrinsics held
fixed). Per run: the registered images of each model COLMAP made (largest first), points,
rotation error of the largest model (deg, after the best global rotation alignment; not for
`cut`) and, for `cut`, whether a model holds frames of both halves. Prints a table and writes
JSON:

  python experiments/video_defects.py --data D --seeds 6006-6009 \
    --out benchmarks/results/video_defects.json
  python experiments/video_defects.py --data D --geometry slow --seeds 0 \
    --out benchmarks/results/video_defects_slow.json
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import _common as C  # noqa: E402

DEFECTS = ("clean", "dark", "blur", "cut", "flicker", "glare")
GEOMETRIES = ("endoscopy", "slow", "planar")


def render(data: Path, geometry: str, seed: int) -> Path:
  """The sequence of (`geometry`, `seed`), rendered unless it exists (`sfm_geometry.render`)."""
  import sfm_geometry

  sizes = dict(frames=20, height=120, width=160, endo_frames=20, endo_height=128, endo_width=160)
  textures = None if geometry == "endoscopy" else C.planes_textures()
  return sfm_geometry.render(data, geometry, seed, argparse.Namespace(textures=textures, **sizes))


def with_defect(seq: Path, other: Path, defect: str, out: Path) -> Path:
  """A copy of `seq` at `out` with `defect` (`DEFECTS`); `other`: the cut's second part."""
  if (out / "images").is_dir():
    return out
  tmp = out.with_name(out.name + ".tmp")
  shutil.rmtree(tmp, ignore_errors=True)
  shutil.copytree(seq, tmp, ignore=shutil.ignore_patterns("runs"))
  names = sorted((tmp / "images").iterdir())
  mid = len(names) // 2
  if defect == "dark":
    cv2.imwrite(str(names[mid]), np.zeros_like(cv2.imread(str(names[mid]))))
  elif defect == "blur":
    for p in names[mid - 1 : mid + 2]:
      cv2.imwrite(str(p), cv2.GaussianBlur(cv2.imread(str(p)), (0, 0), 6))
  elif defect in ("flicker", "glare"):
    gains = np.random.default_rng(0).uniform(0.6, 1.4, len(names))
    for k, p in enumerate(names):
      if defect == "flicker" or k == mid:
        gain = gains[k] if defect == "flicker" else 3.0
        cv2.imwrite(str(p), cv2.convertScaleAbs(cv2.imread(str(p)), alpha=gain))
  elif defect == "cut":
    for p, q in zip(names[mid:], sorted((other / "images").iterdir())):
      shutil.copyfile(q, p)
    for p in ("ground_truth.npz", "sparse"):  # the poses of the second half are another scene's
      target = tmp / p
      if target.is_dir():
        shutil.rmtree(target)
      elif target.exists():
        target.unlink()
  tmp.rename(out)
  return out


def both_halves(run: Path, frames: int) -> bool:
  """Whether some model in run/models holds frames of both halves (by frame index)."""
  import pycolmap

  for d in sorted((run / "models").iterdir()):
    if d.is_dir():
      rec = pycolmap.Reconstruction(str(d))
      halves = {int(Path(im.name).stem) < frames // 2 for im in rec.images.values()}
      if len(halves) == 2:
        return True
  return False


def run_name(window: int | None) -> str:
  """A run's folder name under seq/runs: `video`, or `video_w<window>` for another window."""
  return "video" + (f"_w{window}" if window else "")


def run_one(seq: Path, clean: Path, describe_fn, window: int | None = None) -> dict:
  """`run_sfm` of `seq` with the video conf (pairs at most `window` apart if given) into
  seq/runs/video[_w<window>] (or its finished stats); the intrinsics of the `clean` sequence,
  held fixed."""
  from ddl_jax.sequences import image_size, list_images
  from ddl_jax.sfm.common import known_camera
  from ddl_jax.sfm.conf import SfMConf
  from ddl_jax.sfm.pipeline import run_sfm

  run = seq / "runs" / run_name(window)
  conf = SfMConf.named("video")
  if window:
    conf = conf.replace(pairs=dict(window=window))
  done = run / "stats.json"
  if done.is_file():
    return json.loads(done.read_text())
  st = run_sfm(
    seq,
    run,
    method="dense",
    conf=conf,
    camera=known_camera(clean, image_size(clean, list_images(clean))),
    describe_fn=describe_fn,
    export=False,
    progress=False,
  )
  done.write_text(json.dumps(st, default=str))
  return st


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--data", required=True, help="sequences and runs (reused)")
  ap.add_argument("--geometry", default="endoscopy", choices=GEOMETRIES)
  ap.add_argument("--seeds", default="6006", help="development seeds (6000-6022; planes: 0-4)")
  ap.add_argument("--defects", default=",".join(DEFECTS))
  ap.add_argument("--model", default="pretrained")
  ap.add_argument("--window", type=int, help="ddl's pair window (default: the video conf's)")
  ap.add_argument("--out")
  a = ap.parse_args(argv)
  defects = [d for d in a.defects.split(",") if d]
  bad = sorted(set(defects) - set(DEFECTS))
  if bad:
    raise SystemExit(f"error: unknown defects {bad}; choose among {list(DEFECTS)}")
  from ddl_jax.describers import describe_fns

  ddl = describe_fns(["ddl"], a.model)["ddl"]
  data = Path(a.data)
  results = []
  for seed in C.parse_seeds(a.seeds, a.geometry == "endoscopy"):
    seq = render(data, a.geometry, seed)
    for defect in defects:
      other = render(data, a.geometry, seed + 1) if defect == "cut" else None
      name = f"{defect}{seed}" if a.geometry == "endoscopy" else f"{a.geometry}_{defect}{seed}"
      st = run_one(with_defect(seq, other, defect, data / name), seq, ddl, a.window)
      rot = st.get("rotation_error_deg_rotation_aligned")
      r = dict(
        geometry=a.geometry,
        seed=seed,
        defect=defect,
        models=st.get("models", []),
        registered=st["registered"],
        total=st["total"],
        points=st["points"],
        rotation_error_deg=None if rot is None or rot != rot else round(float(rot), 2),
        pairs=st.get("pairs"),
      )
      if defect == "cut":
        r["model_with_both_halves"] = both_halves(data / name / "runs" / run_name(a.window), 20)
      results.append(r)
      print(json.dumps(r), flush=True)
  rows = [
    [
      r["seed"],
      r["defect"],
      "+".join(map(str, r["models"])) or "-",
      r["points"],
      "-" if r["rotation_error_deg"] is None else r["rotation_error_deg"],
      {True: "yes", False: "no"}.get(r.get("model_with_both_halves"), ""),
    ]
    for r in results
  ]
  headers = ["seed", "defect", "views per model", "points", "rotation (deg)", "both halves"]
  table = C.print_table(headers, rows)
  C.write_json(
    a.out,
    dict(
      benchmark="video_defects",
      machine=C.machine_info(),
      args=vars(a),
      results=results,
      table_md=table,
    ),
  )


if __name__ == "__main__":
  main()
