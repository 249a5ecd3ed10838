"""Whole-sequence dense SfM with the fast matcher against exhaustive matching.

On development synthetic sequences (seeds 6000-6023 only; the evaluation seeds are never
rendered here) with the shipped model, `run_sfm` (method 'dense') runs twice per sequence
with the same options, `matching.matcher` 'exhaustive' (`dense_match`) and 'fast'
(`fast_dense_match`, the default). Per run: wall time of the whole pipeline and of the
matching stage, registered views, points, track length, mean rotation error (deg); per
sequence: the share of stored matches that are identical (same source pixel, same target)
between the two runs. Options: `--conf paper` (the paper's protocol: DoG keypoints, pairs
up to 30 frames apart) or `video` (the demo's settings); `--matchers` (default both);
`--falloff F` adds a run of the fast matcher with `matching.window_falloff` F (each frame's
pairs end where its matches fall below F of its nearest pair's), which matches fewer pairs.

  python benchmarks/sfm_fast.py --seeds 6000,6001,6002,6003 --frames 12 --size 128x160 \\
      --conf paper --out benchmarks/results/sfm_fast.json
  python benchmarks/sfm_fast.py --seeds 6000 --frames 20 --size 256x320 --conf paper \\
      --falloff 0.6 --out benchmarks/results/sfm_fast_256.json
  python benchmarks/sfm_fast.py --quick --out /tmp/f.json      # smoke run, tiny network
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

DEV_SEEDS = range(6000, 6024)
MATCHERS = ("exhaustive", "fast")


def _matches(path) -> dict:
  from ddl_jax.sfm.dense import read_raw_matches

  out = {}
  for r in read_raw_matches(path):
    key = (r["name0"], r["name1"])
    out[key] = {tuple(p): tuple(t) for p, t in zip(r["points0"].tolist(), r["points1"].tolist())}
  return out


def _identical(a: dict, b: dict) -> float:
  """Share of the matches (union over both runs) that both runs stored with the same target."""
  same = total = 0
  for key in set(a) | set(b):
    ma, mb = a.get(key, {}), b.get(key, {})
    same += sum(1 for p, t in ma.items() if mb.get(p) == t)
    total += len(set(ma) | set(mb))
  return same / total if total else 1.0


def _run(seq: Path, out: Path, conf, describe_fn) -> dict:
  from ddl_jax.sfm import run_sfm

  t0 = time.perf_counter()
  stats = run_sfm(seq, out, "dense", conf, describe_fn, progress=False)
  wall = time.perf_counter() - t0
  keys = ("registered", "total", "points", "track_length", "rotation_error_deg")
  row = {k: stats.get(k) for k in keys}
  row.update(wall_s=wall, match_s=stats.get("timings", {}).get("matching"))
  return row


def main(argv=None):
  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  p.add_argument("--seeds", default="6000,6001,6002,6003")
  p.add_argument("--frames", type=int, default=12)
  p.add_argument("--size", default="128x160", help="HxW")
  p.add_argument("--conf", default="paper", choices=("paper", "video"))
  p.add_argument("--matchers", default=",".join(MATCHERS), help="runs without a falloff")
  p.add_argument("--falloff", type=float, default=0.0, help="also the fast matcher with it")
  p.add_argument("--quick", "--tiny", dest="quick", action="store_true", help="smoke run")
  p.add_argument("--out", default=None)
  a = p.parse_args(argv)
  if not 0 <= a.falloff < 1:
    p.error(f"--falloff: in [0, 1), got {a.falloff}")
  matchers = [m for m in a.matchers.split(",") if m]
  if not set(matchers) <= set(MATCHERS):
    p.error(f"--matchers: a subset of {','.join(MATCHERS)}, got {a.matchers!r}")
  seeds = [int(s) for s in a.seeds.split(",") if s]
  bad = [s for s in seeds if s not in DEV_SEEDS]
  if bad:
    p.error(f"--seeds: only development seeds 6000-6023, got {bad}")
  h, w = (int(v) for v in a.size.split("x"))
  import ddl_jax
  from ddl_jax.data.synthetic import generate_sequence
  from ddl_jax.describers import model_describe_fn
  from ddl_jax.sfm import SfMConf

  if a.quick:
    seeds, a.frames, h, w = seeds[:1], 3, 48, 64
    model = ddl_jax.FCDenseNet(**C.TINY_MODEL)
    variables = ddl_jax.init_variables(model, seed=0)
  else:
    model, variables = ddl_jax.load_pretrained()
  describe_fn = model_describe_fn(model, variables, name="ddl")
  base = SfMConf.named(a.conf)
  rows = []
  with tempfile.TemporaryDirectory(prefix="ddl_sfm_fast_") as tmp:
    for seed in seeds:
      seq = Path(tmp) / f"seq{seed}"
      generate_sequence(seq, seed=seed, frames=a.frames, height=h, width=w)
      runs, first = {}, len(rows)
      variants = [(m, None) for m in matchers] + ([("fast", a.falloff)] if a.falloff else [])
      for matcher, falloff in variants:  # falloff None: the conf's own
        name = matcher if falloff is None else f"{matcher}, falloff {falloff:g}"
        extra = {} if falloff is None else dict(window_falloff=falloff)
        conf = base.replace(matching=dict(matcher=matcher, **extra))
        out = Path(tmp) / f"sfm{seed}_{len(runs)}"
        row = dict(seed=seed, matcher=name, **_run(seq, out, conf, describe_fn))
        runs[name] = _matches(out / "dense_matches.h5")
        rows.append(row)
        print(f"[sfm_fast] seed {seed} {name:10s} {row}", flush=True)
      same = _identical(runs["exhaustive"], runs["fast"]) if len(matchers) == 2 else None
      for r in rows[first:]:
        r["identical_matches"] = same if r["matcher"] in MATCHERS else None
  table = C.print_table(
    ["seed", "matcher", "registered", "points", "track length", "rot. err. (deg)", "SfM (s)",
     "matching (s)", "identical matches"],
    [
      [r["seed"], r["matcher"], f"{r['registered']}/{r['total']}", r["points"],
       r["track_length"], r["rotation_error_deg"], r["wall_s"], r["match_s"],
       "-" if r["identical_matches"] is None else f"{r['identical_matches']:.5f}"]
      for r in rows
    ],
  )  # fmt: skip
  payload = {
    "benchmark": "sfm_fast",
    "machine": C.machine_info(),
    "tiny": a.quick,
    "config": {**vars(a), "seeds": seeds},
    "results": rows,
    "table_md": table,
  }
  C.write_json(a.out, payload)
  return payload


if __name__ == "__main__":
  main()
