"""Camera rotations with and without featuremetric keypoint adjustment (`--config.sfm.refine`),
next to SIFT and COLMAP's SIFT, on development synthetic endoscopy sequences and on the
real-texture planes test bed (`ddl_jax.data.synthetic.planes`).

Per sequence (rendered into `--workdir`): `run_sfm` for eval methods `ddl` (refinement off),
`ddl+refine` (on; it reuses the keypoints, pairs and dense matches of `ddl`), `sift` and
`colmap_sift`, each with the eval's conf for the named SfM conf (`--conf`, default `video`;
`ddl_jax.evaluation.sfm.method_conf`). Per model: the relative-rotation error over all pairs of
registered views, angle(R_ij R_ij*^T) with R_ij = R_j R_i^T (median and mean, deg); the eval's
rotation error (mean after the best global rotation alignment, deg); registered views, points,
track length; the refinement's and the dense matching's seconds (stats.json timings).
Summary rows per domain: the median of the per-sequence medians and the mean of the means.

  python benchmarks/refine_sfm.py --set grid_step=4 --out benchmarks/results/refine_sfm.json
  python benchmarks/refine_sfm.py --heldout --set grid_step=4 --out benchmarks/results/refine_sfm_heldout.json
  python benchmarks/refine_sfm.py --quick --out /tmp/refine_sfm.json
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

METHODS = ("ddl", "ddl+refine", "sift", "colmap_sift")
HELDOUT_SEEDS = tuple(range(7000, 7005))  # `--heldout`: evaluation seeds (`_common`)


def relative_rotation_errors(seq, sparse) -> list[float]:
  """Errors (deg) of the relative rotations of all pairs of registered views."""
  import numpy as np
  import pycolmap

  from ddl_jax.sfm import evaluate as ev

  gt = np.load(Path(seq) / "ground_truth.npz", allow_pickle=True)
  truth = {str(n): np.asarray(p)[:, :3] for n, p in zip(gt["names"], gt["cam_from_world"])}
  est = {n: p[:, :3] for n, p in ev.camera_poses(pycolmap.Reconstruction(str(sparse))).items()}
  names = sorted(n for n in est if n in truth)
  errs = []
  for k, a in enumerate(names):
    for b in names[k + 1 :]:
      r_est, r_gt = est[b] @ est[a].T, truth[b] @ truth[a].T
      errs.append(float(ev.rotation_angle_deg(r_est @ r_gt.T)))
  return errs


def run_sequence(seq, work: Path, methods, options, describe_fn, tag) -> list[dict]:
  import numpy as np

  from ddl_jax.evaluation.sfm import RUN_SFM_METHOD, method_conf
  from ddl_jax.sfm.pipeline import run_sfm

  out = []
  for m in methods:
    base = "ddl" if m.startswith("ddl") else m
    conf = method_conf(options, base)
    if m == "ddl+refine":
      conf = conf.replace(refine=dict(enabled=True))
    run = work / m
    if m == "ddl+refine":  # the same matches and verified database as "ddl"
      C.share_stage_files(work / "ddl", run)
    st = run_sfm(
      seq,
      run,
      method=RUN_SFM_METHOD[base],
      conf=conf,
      describe_fn=describe_fn if base == "ddl" else None,
      descriptor_tag=tag if base == "ddl" else None,
      export=False,
      progress=False,
    )
    sparse = run / "sparse"
    errs = relative_rotation_errors(seq, sparse) if st["registered"] >= 2 else []
    t = st["timings"]
    out.append(
      dict(
        method=m,
        registered=st["registered"],
        total=st["total"],
        points=st["points"],
        track_length=st["track_length"],
        rotation_error_deg=st.get("rotation_error_deg_rotation_aligned"),
        rel_rotation_median_deg=float(np.median(errs)) if errs else None,
        rel_rotation_mean_deg=float(np.mean(errs)) if errs else None,
        pairs_of_views=len(errs),
        matching_s=t.get("matching") if m == "ddl" else None,
        refine_s=t.get("refine"),
        refine=st.get("refine"),
      )
    )
  return out


def _summary(rows: list[dict]) -> dict:
  import numpy as np

  def vals(k):
    return [r[k] for r in rows if r[k] is not None]

  return dict(
    sequences=len(rows),
    registered=int(sum(r["registered"] for r in rows)),
    total=int(sum(r["total"] for r in rows)),
    points=int(sum(r["points"] for r in rows)),
    track_length=float(np.mean(vals("track_length"))) if vals("track_length") else None,
    rel_rotation_median_deg=float(np.median(vals("rel_rotation_median_deg")))
    if vals("rel_rotation_median_deg")
    else None,
    rel_rotation_mean_deg=float(np.mean(vals("rel_rotation_mean_deg")))
    if vals("rel_rotation_mean_deg")
    else None,
    rotation_error_mean_deg=float(np.mean(vals("rotation_error_deg")))
    if vals("rotation_error_deg")
    else None,
    rotation_error_median_deg=float(np.median(vals("rotation_error_deg")))
    if vals("rotation_error_deg")
    else None,
    refine_s=float(np.sum(vals("refine_s"))) if vals("refine_s") else None,
  )


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--seeds", default="6000-6005", help="development endoscopy seeds (6000-6023)")
  ap.add_argument("--planes-seeds", default="0-2", help="planes test-bed seeds")
  ap.add_argument("--planes-preset", default="slow", choices=("slow", "planar", "pause"))
  ap.add_argument("--frames", type=int, default=12)
  ap.add_argument("--height", type=int, default=128)
  ap.add_argument("--width", type=int, default=160)
  ap.add_argument("--planes-frames", type=int, default=12)
  ap.add_argument("--planes-height", type=int, default=128)
  ap.add_argument("--planes-width", type=int, default=160)
  ap.add_argument("--conf", default="video", choices=("video", "paper"))
  ap.add_argument("--set", action="append", default=[], help="eval sfm option=value (JSON)")
  ap.add_argument("--methods", default=",".join(METHODS))
  ap.add_argument("--model", default="pretrained")
  ap.add_argument(
    "--textures",
    help=f"the planes' photographs (default {C.PLANES_TEXTURES}; --quick: whatever is found)",
  )
  ap.add_argument("--workdir", help="keep the sequences and runs here (default: a temp folder)")
  ap.add_argument(
    "--heldout",
    action="store_true",
    help="the final check: held-out endoscopy seeds 7000-7004 in place of --seeds, no planes "
    "(for reporting, never for choosing options)",
  )
  ap.add_argument("--quick", "--tiny", action="store_true", help="one tiny sequence per domain")
  ap.add_argument("--out")
  a = ap.parse_args(argv)
  if a.quick:
    a.seeds, a.planes_seeds, a.frames, a.planes_frames = "6000", "0", 6, 6
    a.height, a.width, a.planes_height, a.planes_width = 64, 80, 64, 96
  textures = a.textures or ("auto" if a.quick else C.planes_textures())
  import json

  os.environ.setdefault("DDL_SFM_NO_PROGRESS", "1")
  from ddl_jax.data import synthetic
  from ddl_jax.data.synthetic import planes
  from ddl_jax.describers import describe_fns
  from ddl_jax.evaluation.sfm import sfm_options

  methods = [m.strip() for m in a.methods.split(",") if m.strip()]
  bad = sorted(set(methods) - set(METHODS))
  if bad:
    raise SystemExit(f"error: unknown methods {bad}; choose among {list(METHODS)}")
  options = sfm_options(a.conf)
  for item in a.set:
    key, _, value = item.partition("=")
    options[key] = json.loads(value)
  ddl = describe_fns(["ddl"], a.model)["ddl"]
  tag = getattr(ddl, "descriptor_tag", a.model)
  results, rows = [], []
  tmp = None if a.workdir else tempfile.TemporaryDirectory(prefix="ddl_refine_sfm_")
  root = Path(a.workdir or tmp.name)
  if a.heldout:
    jobs = [("endoscopy", s) for s in HELDOUT_SEEDS]
  else:
    jobs = [("endoscopy", s) for s in C.parse_seeds(a.seeds, True)]
    jobs += [("planes", s) for s in C.parse_seeds(a.planes_seeds, False)]
  for domain, seed in jobs:
    seq = root / f"{domain}{seed}" / "seq"
    if not (seq / "ground_truth.npz").exists():
      if domain == "endoscopy":
        synthetic.generate_sequence(
          seq, seed=seed, frames=a.frames, height=a.height, width=a.width, num_points=200
        )
      else:
        planes.main(
          [str(seq), "--seed", str(seed), "--preset", a.planes_preset, "--frames"]
          + [str(a.planes_frames), "--height", str(a.planes_height), "--width"]
          + [str(a.planes_width), "--num-points", "200", "--textures", textures, "--overwrite"]
        )
    for r in run_sequence(seq, seq.parent / "runs", methods, options, ddl, tag):
      r.update(domain=domain, seed=seed)
      results.append(r)
      print(json.dumps({k: v for k, v in r.items() if k != "refine"}), flush=True)
  summary = {}
  for domain in ("endoscopy", "planes"):
    for m in methods:
      sel = [r for r in results if r["domain"] == domain and r["method"] == m]
      if sel:
        summary[f"{domain} {m}"] = s = _summary(sel)
        rows.append(
          [domain, m, f"{s['registered']}/{s['total']}", s["points"], s["track_length"]]
          + [s["rel_rotation_median_deg"], s["rel_rotation_mean_deg"]]
          + [s["rotation_error_mean_deg"], s["rotation_error_median_deg"], s["refine_s"]]
        )
  matching = sum(r["matching_s"] or 0 for r in results)
  refine = sum(r["refine_s"] or 0 for r in results)
  headers = ["domain", "method", "registered", "points", "track length", "rel. rot. median"]
  headers += ["rel. rot. mean", "rot. error mean", "rot. error median", "refine (s)"]
  table = C.print_table(headers, rows)
  if matching:
    print(f"refinement {refine:.1f} s, dense matching {matching:.1f} s ({refine / matching:.2f}x)")
  C.write_json(
    a.out,
    dict(
      benchmark="refine_sfm",
      quick=a.quick,
      tiny=a.quick,
      machine=C.machine_info(),
      args=vars(a),
      options=options,
      results=results,
      summary=summary,
      refine_s=refine,
      matching_s=matching,
      table_md=table,
    ),
  )
  if tmp is not None:
    tmp.cleanup()


if __name__ == "__main__":
  main()
