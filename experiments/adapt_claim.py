"""Adaptation from frames only against an oracle and the paper's recipe, on a shifted domain.

Four models, evaluated by PCK (`ddl_jax.evaluation`, the demo's PCK options) on held-out
sequences of the shifted domain (`--eval-seeds`, never used for adaptation or decisions)
and on default-domain sequences (`--original-seeds`: what the adaptation costs there):

  (a) the shipped model;
  (b) adapted from the frames of the `--adapt-seeds` sequences (`ddl_jax.adapt`, one round
      per `--rounds`, `--steps` steps each);
  (c) oracle: fine-tuned for the same steps on the generator's true sparse models of them;
  (d) the paper's recipe: fine-tuned for the same steps on COLMAP-SIFT reconstructions of
      their frames (the sequences COLMAP reconstructs at all).

`--sfm` adds, per model, the SfM of the same sequences (`SFM_OPTIONS`: views, points, rotation
error) and the dense-flow table (matching score), and COLMAP's own pipeline on them.
Development seeds (6000-6023) only. Every stage keeps its output under `--work` and is
skipped when rerun. Writes JSON with the tables and `gap_closed` = (b - a) / (c - a) at PCK@5.

  python experiments/adapt_claim.py --work /tmp/claim --pck-pairs 20 --sfm --out benchmarks/results/adapt_claim.json
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT / "configs"))
import _common as C  # noqa: E402

DEV_SEEDS = range(6000, 6024)
PCK_OPTIONS = {
  "interval": 10,
  "max_pairs": 60,
  "max_points": 300,
}  # the demo's (pairs: --pck-pairs)


def _say(text):
  print(f"[adapt_claim] {text}", flush=True)


def _render(root: Path, seeds, domain, a) -> list[Path]:
  from ddl_jax.data.synthetic import generate_sequence

  out = []
  for seed in seeds:
    d = root / f"{domain}_{seed}"
    if not (d / "meta.json").is_file():
      kw = dict(frames=a.frames, height=a.h, width=a.w, num_points=2000, overwrite=True)
      generate_sequence(d, seed=seed, texture_scarcity=0.7, domain=domain, **kw)
    out.append(d)
  return out


def _frames_only(seqs: list[Path], root: Path) -> list[Path]:
  out = []
  for s in seqs:
    d = root / s.name
    if not d.is_dir():
      d.mkdir(parents=True)
      shutil.copytree(s / "images", d / "images")
      shutil.copy2(s / "mask.png", d / "mask.png")
    out.append(d)
  return out


def _config(a):
  import adapt as adapt_config

  c = adapt_config.get_config()
  c.num_steps = a.steps
  c.eval_every = c.checkpoint_every = a.steps
  c.progress = False
  return c


def _train(c, train_dirs, val_dirs, workdir: Path) -> str:
  from ddl_jax.adapt import training_config
  from ddl_jax.train import train_and_evaluate

  train_and_evaluate(training_config(c, "pretrained", train_dirs, val_dirs), workdir)
  return str(workdir)


def _colmap_sift(frames: list[Path], work: Path) -> list[str]:
  """Training sequences of COLMAP SIFT's reconstructions (frames linked, sparse copied)."""
  from ddl_jax.sfm import SfMConf, run_sfm
  from ddl_jax.sfm.mapping import load_model

  conf = SfMConf.named("video", "colmap_sift").replace(database=dict(intrinsics="none"))
  out = []
  for f in frames:
    sfm = work / "sfm" / f.name
    if not (sfm / "stats.json").is_file():
      run_sfm(f, sfm, "colmap_sift", conf, progress=False)
    rec = load_model(sfm / "sparse")
    if rec is None or rec.num_reg_images() < 2 or rec.num_points3D() == 0:
      continue
    seq = work / "data" / f.name
    if not (seq / "sparse" / "0").is_dir():
      seq.mkdir(parents=True, exist_ok=True)
      if not (seq / "images").exists():
        os.symlink(f / "images", seq / "images", target_is_directory=True)
      shutil.copy2(f / "mask.png", seq / "mask.png")
      shutil.copytree(sfm / "sparse", seq / "sparse" / "0")
    out.append(str(seq))
  return out


def _pck(seqs: list[Path], model: str, workdir: Path, max_pairs: int) -> dict:
  from ddl_jax.evaluation import evaluate, get_config

  if (workdir / "results.json").is_file():
    return json.loads((workdir / "results.json").read_text())["methods"]["ddl"]
  c = get_config("pck")
  c.sequences, c.model, c.methods = ",".join(str(s) for s in seqs), model, "ddl"
  for k, v in {**PCK_OPTIONS, "max_pairs": max_pairs}.items():
    c.pck[k] = v
  return evaluate(c, workdir)["methods"]["ddl"]


#: the SfM tables' settings: the video conf with ddl's pairs up to 10 apart, one way
SFM_OPTIONS = dict(ddl_window=10, bidirectional=False, window_falloff=0.0)


def _sfm(seqs: list[Path], model: str, workdir: Path, method: str = "ddl") -> dict:
  """SfM of each sequence (`SFM_OPTIONS`): views registered and rotation error per sequence.

  Returns registered, total, points (sums) and rotation_error_deg (the mean over the
  sequences with a model; the per-sequence values in `per_sequence`).
  """
  from ddl_jax.evaluation import evaluate, get_config

  if not (workdir / "results.json").is_file():
    c = get_config("sfm,video")
    c.sequences, c.model, c.methods = ",".join(str(s) for s in seqs), model, method
    c.sfm.update(SFM_OPTIONS)
    evaluate(c, workdir)
  per_seq = {}
  for s in seqs:
    st = json.loads((workdir / "sfm" / s.name / method / "stats.json").read_text())
    per_seq[s.name] = {
      k: st.get(k) for k in ("registered", "total", "points", "rotation_error_deg_rotation_aligned")
    }
  errs = [v["rotation_error_deg_rotation_aligned"] for v in per_seq.values()]
  errs = [e for e in errs if e is not None]
  return {
    **{k: int(sum(v[k] or 0 for v in per_seq.values())) for k in ("registered", "total", "points")},
    "rotation_error_deg": float(sum(errs) / len(errs)) if errs else None,
    "per_sequence": per_seq,
  }


def _flow(seqs: list[Path], model: str, workdir: Path) -> dict:
  """The dense-flow table (putative ratio, precision, matching score) of the ddl descriptor."""
  from ddl_jax.evaluation import evaluate, get_config

  if (workdir / "results.json").is_file():
    return json.loads((workdir / "results.json").read_text())["methods"]["ddl"]
  c = get_config("flow")
  c.sequences, c.model, c.methods = ",".join(str(s) for s in seqs), model, "ddl"
  return evaluate(c, workdir)["methods"]["ddl"]


def main(argv=None):
  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  p.add_argument("--adapt-seeds", default="6010,6011,6012")
  p.add_argument("--eval-seeds", default="6020,6021,6022")
  p.add_argument("--original-seeds", default="6023")
  p.add_argument("--domain", default="stained")
  p.add_argument("--frames", type=int, default=12)
  p.add_argument("--size", default="128x160", help="HxW")
  p.add_argument("--steps", type=int, default=60, help="fine-tuning steps per round")
  p.add_argument("--rounds", type=int, default=1)
  p.add_argument("--pck-pairs", type=int, default=60, help="PCK pairs per sequence at most")
  p.add_argument(
    "--sfm", action="store_true", help="also the SfM (video conf) and flow tables per model"
  )
  p.add_argument("--work", required=True)
  p.add_argument("--out", default=None)
  a = p.parse_args(argv)
  seeds = {k: [int(s) for s in getattr(a, k).split(",") if s] for k in
           ("adapt_seeds", "eval_seeds", "original_seeds")}  # fmt: skip
  bad = [s for v in seeds.values() for s in v if s not in DEV_SEEDS]
  if bad:
    p.error(f"only development seeds 6000-6023, got {bad}")
  if set(seeds["adapt_seeds"]) & set(seeds["eval_seeds"]):
    p.error("--adapt-seeds and --eval-seeds overlap")
  a.h, a.w = (int(v) for v in a.size.split("x"))
  work = Path(a.work).absolute()
  from ddl_jax.adapt import adapt

  t0 = time.perf_counter()
  adapt_seqs = _render(work / "data", seeds["adapt_seeds"], a.domain, a)
  eval_seqs = _render(work / "data", seeds["eval_seeds"], a.domain, a)
  orig_seqs = _render(work / "data", seeds["original_seeds"], "default", a)
  frames = _frames_only(adapt_seqs, work / "frames")
  c = _config(a)
  models, seconds = {"a_shipped": "pretrained"}, {}
  _say("(b) adaptation from frames only")
  t = time.perf_counter()
  c.adapt.sequences, c.adapt.rounds = ",".join(str(f) for f in frames), a.rounds
  adapted = adapt(c, work / "b_adapted")
  models["b_adapted"], seconds["b_adapted"] = str(work / "b_adapted"), time.perf_counter() - t
  _say("(c) oracle: the true sparse models")
  t = time.perf_counter()
  models["c_oracle"] = _train(c, [str(s) for s in adapt_seqs], [], work / "c_oracle")
  seconds["c_oracle"] = time.perf_counter() - t
  _say("(d) COLMAP SIFT reconstructions")
  t = time.perf_counter()
  sift_dirs = _colmap_sift(frames, work / "d_colmap_sift")
  if sift_dirs:
    models["d_colmap_sift"] = _train(c, sift_dirs, [], work / "d_colmap_sift" / "model")
  seconds["d_colmap_sift"] = time.perf_counter() - t
  results = {}
  for name, spec in models.items():
    results[name] = {
      "shifted": _pck(eval_seqs, spec, work / "pck" / f"{name}_shifted", a.pck_pairs),
      "original": _pck(orig_seqs, spec, work / "pck" / f"{name}_original", a.pck_pairs),
    }
    if a.sfm:
      results[name]["sfm_shifted"] = _sfm(eval_seqs, spec, work / "sfm" / f"{name}_shifted")
      results[name]["sfm_original"] = _sfm(orig_seqs, spec, work / "sfm" / f"{name}_original")
      results[name]["flow_shifted"] = _flow(eval_seqs, spec, work / "flow" / f"{name}_shifted")
    _say(f"{name}: {results[name]}")
  if a.sfm:  # COLMAP's own pipeline on the same frames, for reference
    results["colmap_sift"] = {
      f"sfm_{k}": _sfm(v, "pretrained", work / "sfm" / f"colmap_sift_{k}", "colmap_sift")
      for k, v in (("shifted", eval_seqs), ("original", orig_seqs))
    }
  rows = [
    [name, r["shifted"]["pck@5"], r["shifted"]["pck@10"], r["shifted"]["pck@20"],
     r["original"]["pck@5"]]
    for name, r in results.items() if "shifted" in r
  ]  # fmt: skip
  table = C.print_table(["model", "shifted PCK@5", "@10", "@20", "original-domain PCK@5"], rows)
  if a.sfm:

    def views(r, k):
      return f"{r[k]['registered']}/{r[k]['total']}"

    rows = [
      [name, views(r, "sfm_shifted"), r["sfm_shifted"]["rotation_error_deg"],
       r["sfm_shifted"]["points"], r.get("flow_shifted", {}).get("matching_score"),
       views(r, "sfm_original"), r["sfm_original"]["rotation_error_deg"]]
      for name, r in results.items()
    ]  # fmt: skip
    header = ["model", "shifted views", "rot err deg", "points", "flow MS", "original views", "rot"]
    table += "\n\n" + C.print_table(header, rows)
  pa, pb = results["a_shipped"]["shifted"]["pck@5"], results["b_adapted"]["shifted"]["pck@5"]
  pc = results["c_oracle"]["shifted"]["pck@5"]
  payload = {
    "experiment": "adapt_claim",
    "machine": C.machine_info(),
    "config": {**vars(a), **seeds, "pck": {**PCK_OPTIONS, "max_pairs": a.pck_pairs}},
    "adaptation_rounds": adapted["rounds"],
    "colmap_sift_sequences": len(sift_dirs),
    "results": results,
    "gap_closed_pck5": (pb - pa) / (pc - pa) if pc != pa else None,
    "seconds": {**seconds, "total": time.perf_counter() - t0},
    "table_md": table,
  }
  C.write_json(a.out, payload)
  return payload


if __name__ == "__main__":
  main()
