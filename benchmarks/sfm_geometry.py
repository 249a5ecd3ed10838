"""Candidate video SfM confs on the geometry test bed and on synthetic endoscopy.

Sequences: the textured-planes presets (`ddl_jax.data.synthetic.planes`: slow, planar, pause)
and development endoscopy sequences (`ddl_jax.data.synthetic.generate_sequence`, seeds
6000-6023), rendered once into `--data` and reused. Per sequence, `run_sfm` of each candidate
conf (`CANDIDATES`, dense method with the shipped model) and of COLMAP's own pipeline
(method 'colmap_sift' as the eval runs it: COLMAP's thresholds, sequential overlap 10); runs
live in `--data/<sequence>/runs/<candidate>` and re-runs skip finished stages (and finished
runs). Per run: registered views, 3D points, rotation error (mean after the best global
rotation alignment, deg), pairs, keyframes, seconds.

  python benchmarks/sfm_geometry.py --data /tmp/geometry --out benchmarks/results/sfm_geometry.json
  python benchmarks/sfm_geometry.py --quick --data /tmp/geometry_quick
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

_GRID2 = dict(keypoints="grid", grid_step=2)
_GRID4 = dict(keypoints="grid", grid_step=4)
#: candidate -> flat options (`SfMConf.from_flat`) on the paper conf ("colmap": COLMAP's own
#: pipeline): wNgK = pairs up to N frames apart, a K-px grid of source points; "bi": matched both
#: ways; "f6": each frame's pairs end where the matches fall below 0.6 of the nearest pair's
#: (`MatchConf.window_falloff`); "kf": keyframes; "+ref": featuremetric keypoint adjustment
#: (`RefineConf`; the matches and verified database are the run's without it, when that ran
#: first); "+tracks": the model of the run without it, adjusted after mapping on its tracks and
#: bundle-adjusted (`ddl_jax.sfm.refine_model.adjust_model`); "s0": over-exposed pixels matched too
#: (`MatchConf.saturation` 0); "-nocam": the intrinsics unknown to COLMAP, which estimates the
#: focal length from its guess, as `ddl_jax.reconstruct` without `--camera` (the matches are the
#: run's with them); "-gray": the sequence's frames in grey (each channel the luminance), as a
#: grayscale camera gives them. "w19g2f6bi" is `SfMConf.named("video")`.
CANDIDATES = {
  "w3g2bi": dict(_GRID2, window=3, bidirectional=True),
  "w3g2bi+kf": dict(_GRID2, window=3, bidirectional=True, keyframes=True),
  "w10g4": dict(_GRID4, window=10),
  "w10g4bi": dict(_GRID4, window=10, bidirectional=True),
  "w10g2": dict(_GRID2, window=10),
  "w10g2f6": dict(_GRID2, window=10, window_falloff=0.6),
  "w10g2f6bi": dict(_GRID2, window=10, window_falloff=0.6, bidirectional=True),
  "w19g2f6bi": dict(_GRID2, window=19, window_falloff=0.6, bidirectional=True),
  "w10g2f6bi+ref": dict(_GRID2, window=10, window_falloff=0.6, bidirectional=True, refine=True),
  "w19g2f6bi+ref": dict(_GRID2, window=19, window_falloff=0.6, bidirectional=True, refine=True),
  "w10g2f6bis0": dict(_GRID2, window=10, window_falloff=0.6, bidirectional=True, saturation=0),
  "w19g2f6bi-nocam": dict(
    _GRID2, window=19, window_falloff=0.6, bidirectional=True, intrinsics="none"
  ),
  "w19g2f6bi-gray": dict(_GRID2, window=19, window_falloff=0.6, bidirectional=True),
  "kf5g4": dict(_GRID4, window=3, bidirectional=True, keyframes=True, keyframe_motion=0.05),
  "colmap": None,
}
# "+tracks": the base run's model, adjusted after mapping
for _base in ("w10g2f6bi", "w10g2f6bi+ref", "w19g2f6bi", "w19g2f6bi+ref"):
  CANDIDATES[_base + "+tracks"] = CANDIDATES[_base]


#: stage files a "-nocam" run takes over from the run with known intrinsics (its database and
#: verification differ: COLMAP verifies uncalibrated pairs otherwise)
MATCHES_SHARED = (
  "keypoints.h5",
  "pairs.txt",
  "motion_probe.json",
  "dense_matches.h5",
  "features.h5",
  "matches.h5",
)


def grey_sequence(seq: Path, out: Path) -> Path:
  """A copy of SEQ (frames, mask, ground truth) with its frames in grey; reused when made."""
  import shutil

  import cv2

  if (out / "ground_truth.npz").is_file():
    return out
  tmp = out.with_name(out.name + ".tmp")
  shutil.rmtree(tmp, ignore_errors=True)
  (tmp / "images").mkdir(parents=True)
  for f in sorted((seq / "images").iterdir()):
    grey = cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2GRAY)
    cv2.imwrite(str(tmp / "images" / f.name), cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR))
  for name in ("mask.png", "ground_truth.npz"):
    if (seq / name).is_file():
      shutil.copy2(seq / name, tmp / name)
  tmp.rename(out)
  return out


def candidate_conf(name: str):
  """The `SfMConf` of candidate `name` (`CANDIDATES`)."""
  from ddl_jax.evaluation.sfm import method_conf, sfm_options
  from ddl_jax.sfm.conf import SfMConf

  if CANDIDATES[name] is None:
    return method_conf(sfm_options("video"), "colmap_sift")
  return SfMConf.from_flat(CANDIDATES[name], base=SfMConf.paper())


def render(data: Path, domain: str, seed: int, a) -> Path:
  """The sequence folder of (domain, seed), rendered unless it exists."""
  from ddl_jax.data import synthetic
  from ddl_jax.data.synthetic import planes

  if domain == "endoscopy":
    seq = data / f"endoscopy{seed}_{a.endo_frames}_{a.endo_height}x{a.endo_width}"
  else:
    seq = data / f"{domain}{seed}_{a.frames}_{a.height}x{a.width}"
  if (seq / "ground_truth.npz").exists():
    return seq
  if domain == "endoscopy":
    synthetic.generate_sequence(
      seq,
      seed=seed,
      frames=a.endo_frames,
      height=a.endo_height,
      width=a.endo_width,
      num_points=200,
      overwrite=True,
    )
  else:
    planes.main(
      [str(seq), "--seed", str(seed), "--preset", domain, "--frames", str(a.frames)]
      + ["--height", str(a.height), "--width", str(a.width), "--num-points", "200"]
      + ["--textures", a.textures]
      + ["--overwrite"]
    )
  return seq


def _finite(v):
  return None if v is None or v != v else round(float(v), 3)


def adjust_after_mapping(seq: Path, base: str, run: Path, describe_fn, tag) -> dict:
  """Run `base`'s model adjusted on its tracks (`adjust_model`, the mapper's filter
  threshold) -> its stats (written to run/stats.json, the model to run/sparse)."""
  import pycolmap

  from ddl_jax.sequences import load_ground_truth, load_image
  from ddl_jax.sfm.evaluate import reconstruction_stats
  from ddl_jax.sfm.refine_model import adjust_model

  run_one(seq, base, describe_fn, tag)
  first = json.loads((seq / "runs" / base / "stats.json").read_text())
  run.mkdir(parents=True, exist_ok=True)
  if first["registered"] < 2 or not first["points"]:  # nothing to adjust: the base's figures
    st = dict(first, adjustment=None)
    (run / "stats.json").write_text(json.dumps(st, default=str))
    return st
  rec = pycolmap.Reconstruction(str(seq / "runs" / base / "sparse"))
  t0 = time.perf_counter()
  opts = first["params"].get("mapper_options") or {}
  adj = adjust_model(
    rec,
    lambda n: describe_fn(load_image(seq, n)[None])[0],
    max_reproj_error=opts.get("mapper.filter_max_reproj_error", 4.0),
    log_path=run / "colmap.log",
  )
  (run / "sparse").mkdir(exist_ok=True)
  rec.write(str(run / "sparse"))
  st = reconstruction_stats(rec, first["total"], load_ground_truth(seq))
  st.update(adjustment=adj, wall_s=round(time.perf_counter() - t0, 1))
  st["timings"] = dict(first.get("timings", {}), refine_after_mapping=st["wall_s"])
  (run / "stats.json").write_text(json.dumps(st, default=str))
  return st


def run_one(seq: Path, name: str, describe_fn, tag) -> dict:
  """One run (or its stats.json when it finished before)."""
  from ddl_jax.sfm.pipeline import run_sfm

  run = seq / "runs" / name
  done = run / "stats.json"
  if done.is_file():
    st = json.loads(done.read_text())
  elif name.endswith("+tracks"):
    st = adjust_after_mapping(seq, name[: -len("+tracks")], run, describe_fn, tag)
  else:
    conf = candidate_conf(name)
    if name.endswith("+ref"):
      C.share_stage_files(seq / "runs" / name[: -len("+ref")], run)
    if name.endswith("-nocam"):
      C.share_stage_files(seq / "runs" / name[: -len("-nocam")], run, MATCHES_SHARED)
    t0 = time.perf_counter()
    st = run_sfm(
      grey_sequence(seq, seq.parent / f"{seq.name}_gray") if name.endswith("-gray") else seq,
      run,
      method="colmap_sift" if CANDIDATES[name] is None else "dense",
      conf=conf,
      describe_fn=None if CANDIDATES[name] is None else describe_fn,
      descriptor_tag=None if CANDIDATES[name] is None else tag,
      export=False,
      progress=False,
    )
    st["wall_s"] = round(time.perf_counter() - t0, 1)
    done.write_text(json.dumps(st, default=str))
  return dict(
    candidate=name,
    registered=st["registered"],
    total=st["total"],
    points=st["points"],
    rotation_error_deg=_finite(st.get("rotation_error_deg_rotation_aligned")),
    pairs=st.get("pairs"),
    keyframes=st.get("keyframes"),
    mapping_init=st.get("mapping_init") or None,
    seconds=st.get("wall_s") or round(sum(st.get("timings", {}).values()), 1),
    matching_s=st.get("timings", {}).get("matching"),
    refine_s=st.get("timings", {}).get("refine"),
    after_mapping_s=st.get("timings", {}).get("refine_after_mapping"),
  )


def summary_rows(results: list[dict], names: list[str]) -> tuple[list[str], list[list]]:
  """Markdown rows: per domain and candidate, views, points and rotation errors per seed."""
  headers = ["geometry", "conf", "views", "points", "rot. error (deg) per seed", "s/run"]
  rows = []
  for domain in dict.fromkeys(r["domain"] for r in results):
    for name in names:
      sel = [r for r in results if r["domain"] == domain and r["candidate"] == name]
      if not sel:
        continue
      rot = "/".join(
        "-" if r["rotation_error_deg"] is None else f"{r['rotation_error_deg']:.2f}" for r in sel
      )
      rows.append(
        [
          domain,
          name,
          f"{sum(r['registered'] for r in sel)}/{sum(r['total'] for r in sel)}",
          sum(r["points"] for r in sel),
          rot,
          round(sum(r["seconds"] for r in sel) / len(sel), 1),
        ]
      )
  return headers, rows


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--data", required=True, help="sequences and runs (reused)")
  ap.add_argument("--slow", default="0", help="planes seeds of the slow preset")
  ap.add_argument("--planar", default="0", help="planes seeds of the planar preset")
  ap.add_argument("--pause", default="0", help="planes seeds of the pause preset")
  ap.add_argument("--endoscopy", default="6000", help="development seeds (6000-6023)")
  ap.add_argument("--frames", type=int, default=20)
  ap.add_argument("--height", type=int, default=120)
  ap.add_argument("--width", type=int, default=160)
  ap.add_argument("--endo-frames", type=int, default=20)
  ap.add_argument("--endo-height", type=int, default=128)
  ap.add_argument("--endo-width", type=int, default=160)
  ap.add_argument("--candidates", default=",".join(CANDIDATES))
  ap.add_argument("--model", default="pretrained")
  ap.add_argument(
    "--textures",
    help=f"the planes' photographs (default {C.PLANES_TEXTURES}; --quick: whatever is found)",
  )
  ap.add_argument("--quick", action="store_true", help="one tiny sequence per geometry")
  ap.add_argument("--cached", action="store_true", help="report finished runs only, run nothing")
  ap.add_argument("--out")
  a = ap.parse_args(argv)
  if a.quick:
    a.slow, a.planar, a.pause, a.endoscopy = "0", "0", "0", "6000"
    a.frames, a.height, a.width, a.endo_frames = 12, 48, 64, 8
    a.endo_height, a.endo_width = 64, 80
  a.textures = a.textures or ("auto" if a.quick else C.planes_textures())
  os.environ.setdefault("DDL_SFM_NO_PROGRESS", "1")
  names = [n.strip() for n in a.candidates.split(",") if n.strip()]
  bad = sorted(set(names) - set(CANDIDATES))
  if bad:
    raise SystemExit(f"error: unknown candidates {bad}; choose among {list(CANDIDATES)}")
  from ddl_jax.describers import describe_fns

  ddl = describe_fns(["ddl"], a.model)["ddl"]
  tag = getattr(ddl, "descriptor_tag", a.model)
  data = Path(a.data)
  jobs = [(d, s) for d in ("slow", "planar", "pause") for s in C.parse_seeds(getattr(a, d), False)]
  jobs += [("endoscopy", s) for s in C.parse_seeds(a.endoscopy, True)]
  results = []
  for domain, seed in jobs:
    seq = render(data, domain, seed, a)
    for name in names:
      if a.cached and not (seq / "runs" / name / "stats.json").is_file():
        continue
      r = dict(domain=domain, seed=seed, **run_one(seq, name, ddl, tag))
      results.append(r)
      print(json.dumps(r), flush=True)
  headers, rows = summary_rows(results, names)
  table = C.print_table(headers, rows)
  C.write_json(
    a.out,
    dict(
      benchmark="sfm_geometry",
      quick=a.quick,
      machine=C.machine_info(),
      args=vars(a),
      candidates={n: CANDIDATES[n] for n in names},
      results=results,
      table_md=table,
    ),
  )


if __name__ == "__main__":
  main()
