"""Accuracy and speed of the matching options: bfloat16 products and coarse-to-fine.

Synthetic pair with known dense correspondences (`_common.smooth_pair`): map A is a
spatially smooth random descriptor field (as real descriptor maps are), map B is A warped
by a smooth integer flow plus noise. Queries are pixels of A with a true target in B.

For each method: time (median of `--repeats` after a warm-up), speed-up over float32
`dense_match`, matches kept by the cycle check, PCK of *all* queries at 1 and 3 px
(target within t px of the truth and kept), precision of the kept matches (error < 3 px),
and agreement with float32 `dense_match` (identical target and identical keep decision).

Methods: `dense_match` float32 (reference) and bfloat16 (`compute_dtype`), and
`coarse_to_fine_match` (1/4 resolution + full-resolution window refinement) in float32
and bfloat16.

  python benchmarks/matching_options.py --out benchmarks/results/matching_options.json
  python benchmarks/matching_options.py --tiny --out /tmp/o.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402


def _one_pair(a, noise):
  import jax
  import numpy as np

  from ddl_jax import coarse_to_fine, matching

  da, db, src = C.smooth_pair(
    a.height, a.width, a.channels, sigma=a.sigma, white=a.white, noise=noise
  )
  qa, tb = C.pair_queries(src, a.n)
  da, db = jax.numpy.asarray(da), jax.numpy.asarray(db)
  methods = {
    "dense float32": lambda: matching.dense_match(da, db, qa),
    "dense bfloat16": lambda: matching.dense_match(da, db, qa, compute_dtype="bfloat16"),
    "coarse-to-fine float32": lambda: coarse_to_fine.coarse_to_fine_match(
      da, db, qa, factor=a.factor, radius=a.radius
    ),
    "coarse-to-fine bfloat16": lambda: coarse_to_fine.coarse_to_fine_match(
      da, db, qa, factor=a.factor, radius=a.radius, compute_dtype="bfloat16"
    ),
  }
  outs, times = {}, {k: [] for k in methods}
  for k, f in methods.items():
    outs[k] = {n: np.asarray(v) for n, v in jax.block_until_ready(f()).items()}
  for _ in range(2):  # two interleaved rounds: fair under changing machine load
    for k, f in methods.items():
      times[k].append(C.time_calls(lambda: jax.block_until_ready(f()), a.repeats, warmup=0))
  ref = outs["dense float32"]
  results = []
  for k, o in outs.items():
    t = min(d["median_s"] for d in times[k])
    err = np.linalg.norm(o["points_b"].astype(np.float64) - tb, axis=1)
    v = o["valid"]
    results.append(
      {
        "method": k,
        "time_s": t,
        "time_detail": times[k],
        "n": int(len(qa)),
        "kept": int(v.sum()),
        "kept_fraction": float(v.mean()),
        "pck1": float(np.mean(v & (err < 1))),
        "pck3": float(np.mean(v & (err < 3))),
        "precision3": float(np.mean(err[v] < 3)) if v.any() else 0.0,
        "target_correct_all": float(np.mean(err < 1)),
        "same_target_as_dense": float(np.mean(np.all(o["points_b"] == ref["points_b"], 1))),
        "same_valid_as_dense": float(np.mean(v == ref["valid"])),
      }
    )
  t0 = results[0]["time_s"]
  for r in results:
    r["speedup_vs_dense_f32"] = t0 / r["time_s"]
  hdr = [
    "method",
    "time (s)",
    "speed-up",
    "kept",
    "PCK@1px",
    "PCK@3px",
    "precision@3px",
    "same target as f32 dense",
    "same keep decision",
  ]
  rows = [
    [
      r["method"],
      r["time_s"],
      r["speedup_vs_dense_f32"],
      r["kept"],
      r["pck1"],
      r["pck3"],
      r["precision3"],
      r["same_target_as_dense"],
      r["same_valid_as_dense"],
    ]
    for r in results
  ]
  title = (
    f"synthetic pair {a.height}x{a.width}x{a.channels}, {len(qa)} queries "
    f"(sigma {a.sigma}, white {a.white}, noise {noise}); PCK over all queries"
  )
  print(title)
  table = title + "\n\n" + C.print_table(hdr, rows)
  for r in results:
    r["noise"] = noise
  return results, table


def main(argv=None):
  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  p.add_argument("--n", type=int, default=3000, help="number of queries")
  p.add_argument("--height", type=int, default=256)
  p.add_argument("--width", type=int, default=320)
  p.add_argument("--channels", type=int, default=256)
  p.add_argument("--sigma", type=float, default=2.0, help="smoothness of map A (px)")
  p.add_argument("--white", type=float, default=0.5, help="per-pixel component of map A")
  p.add_argument(
    "--noises",
    default="1.5,3,4",
    help="relative noise added to map B (one synthetic pair per value)",
  )
  p.add_argument("--factor", type=int, default=4, help="coarse-to-fine pooling factor")
  p.add_argument("--radius", type=int, default=None, help="refinement margin (default factor // 2)")
  p.add_argument("--repeats", type=int, default=3)
  p.add_argument("--tiny", action="store_true", help="smoke run: 64x80x32 maps, 300 queries")
  p.add_argument("--out", default=None)
  a = p.parse_args(argv)
  if a.tiny:
    a.height, a.width, a.channels, a.n, a.repeats, a.noises = 64, 80, 32, 300, 2, "0.5"
  import ddl_jax  # noqa: F401

  results, tables = [], []
  for noise in [float(v) for v in a.noises.split(",") if v]:
    res, table = _one_pair(a, noise)
    results += res
    tables.append(table)
  table = "\n\n".join(tables)
  payload = {
    "benchmark": "matching_options",
    "machine": C.machine_info(),
    "tiny": a.tiny,
    "config": vars(a),
    "results": results,
    "table_md": table,
  }
  C.write_json(a.out, payload)
  return payload


if __name__ == "__main__":
  main()
