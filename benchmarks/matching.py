"""Dense matching speed and memory: `ddl_jax.dense_match` vs the matrix-multiply floor.

For each number of queries N (each size in its own subprocess):

* `dense_match` time: median of `--repeats` calls after a warm-up (compilation excluded);
* floor: the two matrix products' work at the float32 matmul rate measured in the same
  process: a plain jitted `jnp.dot((N, C), (C, H*W))`, timed twice per repeat (forward
  and backward are the same shape). For N above `--floor-max-n` the product is timed
  at N = `--floor-max-n` and scaled linearly (the full output would not fit in memory);
* for reference, the ratio to the same work at the rate of a 2048^3 float32 `jnp.dot`;
* peak extra memory: the process's peak RSS during the timed calls minus its RSS
  before them (kernel high-water mark reset first), i.e. everything `dense_match`
  allocates beyond the two maps.

With `--torch-sizes`, the same is measured for a PyTorch implementation of the authors'
approach (full `(N, H*W)` response per direction as a 1x1 convolution, arg-max, then the
backward product), whose kept queries and targets are also checked against ours.

  python benchmarks/matching.py --out benchmarks/results/matching.json
  python benchmarks/matching.py --tiny --out /tmp/m.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402


def _child_jax(a):
  import jax
  import jax.numpy as jnp
  import numpy as np

  import ddl_jax  # noqa: F401  (sets the project's XLA flags before the backend starts)
  from ddl_jax import matching

  da, db = C.unit_maps(a.height, a.width, a.channels)
  da, db = jnp.asarray(da), jnp.asarray(db)
  pts = C.random_points(a.n, a.height, a.width)
  kw = {}
  if a.pixel_block:
    kw["pixel_block"] = a.pixel_block
  if a.chunk:
    kw["chunk_size"] = a.chunk

  def run():
    out = matching.dense_match(da, db, pts, compute_dtype=a.dtype, **kw)
    jax.block_until_ready(out)
    return out

  out = run()  # compile + warm-up
  with C.PeakRSS() as mem:
    t_match = C.time_calls(run, a.repeats, warmup=0)
  hw = a.height * a.width
  nf = min(a.n, a.floor_max_n)
  rng = np.random.default_rng(0)
  q = jnp.asarray(rng.standard_normal((nf, a.channels), dtype=np.float32))
  flat = db.reshape(hw, a.channels)
  dot = jax.jit(lambda q, m: jnp.dot(q, m.T, precision=jax.lax.Precision.HIGHEST))

  def floor():
    jax.block_until_ready(dot(q, flat))
    jax.block_until_ready(dot(q, flat))

  t_floor = C.time_calls(floor, a.repeats, warmup=1)
  scale = a.n / nf
  # Interleave one more round of both to reduce the effect of load changes.
  t2 = C.time_calls(run, a.repeats, warmup=0)
  f2 = C.time_calls(floor, a.repeats, warmup=0)
  # The machine's best float32 matmul rate, from a large square product (for reference).
  sq = jnp.asarray(rng.standard_normal((2048, 2048), dtype=np.float32))
  sqdot = jax.jit(lambda x: jnp.dot(x, x, precision=jax.lax.Precision.HIGHEST))
  t_sq = C.time_calls(lambda: jax.block_until_ready(sqdot(sq)), a.repeats, warmup=1)
  peak_gflops = 2 * 2048**3 / t_sq["min_s"] / 1e9
  match_s = min(t_match["median_s"], t2["median_s"])
  floor_s = min(t_floor["median_s"], f2["median_s"]) * scale
  flops = matching.matching_flops(a.n, a.height, a.width, a.channels)
  valid = np.asarray(out["valid"])
  res = {
    "impl": "ddl_jax",
    "n": a.n,
    "height": a.height,
    "width": a.width,
    "channels": a.channels,
    "dtype": a.dtype,
    "time_s": match_s,
    "time_detail": [t_match, t2],
    "floor_s": floor_s,
    "floor_detail": [t_floor, f2],
    "floor_measured_n": nf,
    "ratio_to_floor": match_s / floor_s,
    "gflops": flops / match_s / 1e9,
    "floor_gflops": flops / floor_s / 1e9,
    "extra_peak_mb": mem.extra_mb,
    "peak_matmul_gflops": peak_gflops,
    "ratio_to_peak_floor": match_s / (flops / peak_gflops / 1e9),
    "rss_before_mb": mem.start_mb,
    "kept": int(valid.sum()),
  }
  if a.check_file:
    np.savez(a.check_file, valid=valid, points_b=np.asarray(out["points_b"]))
  return res


def _child_torch(a):
  import numpy as np
  import torch
  from _torch_ref import full_response_match

  torch.set_num_threads(a.threads)
  da, db = C.unit_maps(a.height, a.width, a.channels)
  m1 = torch.from_numpy(np.ascontiguousarray(da.transpose(2, 0, 1)))
  m2 = torch.from_numpy(np.ascontiguousarray(db.transpose(2, 0, 1)))
  pts = C.random_points(a.n, a.height, a.width).astype(np.int64)
  kp = torch.from_numpy(pts[:, 0] + pts[:, 1] * a.width)

  def run():
    with torch.no_grad():
      return full_response_match(m1, m2, kp)

  kept, targets = run()
  with C.PeakRSS() as mem:
    t = C.time_calls(run, a.repeats, warmup=0)
  res = {
    "impl": "torch_full_response",
    "n": a.n,
    "height": a.height,
    "width": a.width,
    "channels": a.channels,
    "time_s": t["median_s"],
    "time_detail": [t],
    "extra_peak_mb": mem.extra_mb,
    "rss_before_mb": mem.start_mb,
    "kept": int(len(kept)),
    "torch_threads": a.threads,
  }
  if a.check_file:
    ours = np.load(a.check_file)
    ok = np.flatnonzero(ours["valid"])
    res["same_as_ddl_jax"] = bool(
      np.array_equal(ok, kept.numpy()) and np.array_equal(ours["points_b"][ok], targets.numpy())
    )
  return res


def main(argv=None):
  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  p.add_argument("--sizes", default="100,1000,3000,10000,20000", help="numbers of queries N")
  p.add_argument("--torch-sizes", default="3000", help="N for the PyTorch reference ('' for none)")
  p.add_argument("--height", type=int, default=256)
  p.add_argument("--width", type=int, default=320)
  p.add_argument("--channels", type=int, default=256)
  p.add_argument("--repeats", type=int, default=3)
  p.add_argument("--threads", type=int, default=2, help="torch threads")
  p.add_argument("--floor-max-n", type=int, default=4096)
  p.add_argument("--dtype", default="float32")
  p.add_argument("--pixel-block", type=int, default=0)
  p.add_argument("--chunk", type=int, default=0)
  p.add_argument("--tiny", action="store_true", help="smoke run: 64x80x32 maps, N in (100, 300)")
  p.add_argument("--out", default=None, help="write JSON results here")
  p.add_argument("--_child", action="store_true", help=argparse.SUPPRESS)
  p.add_argument("--_impl", default="jax", help=argparse.SUPPRESS)
  p.add_argument("--n", type=int, default=0, help=argparse.SUPPRESS)
  p.add_argument("--check-file", default="", help=argparse.SUPPRESS)
  a = p.parse_args(argv)
  if a._child:
    import json

    res = _child_torch(a) if a._impl == "torch" else _child_jax(a)
    print(json.dumps(res), flush=True)
    return res
  if a.tiny:
    a.height, a.width, a.channels = 64, 80, 32
    a.sizes, a.torch_sizes, a.repeats = "100,300", "300", 2
  sizes = [int(s) for s in a.sizes.split(",") if s]
  tsizes = [int(s) for s in a.torch_sizes.split(",") if s]
  common = [
    "--height",
    str(a.height),
    "--width",
    str(a.width),
    "--channels",
    str(a.channels),
    "--repeats",
    str(a.repeats),
    "--floor-max-n",
    str(a.floor_max_n),
    "--dtype",
    a.dtype,
    "--pixel-block",
    str(a.pixel_block),
    "--chunk",
    str(a.chunk),
    "--threads",
    str(a.threads),
  ]
  import tempfile

  results, torch_results = [], []
  # The check files (one matching result per N) live only as long as the run.
  with tempfile.TemporaryDirectory(prefix="ddl_bench_") as tmp:
    for n in sizes:
      chk = f"{tmp}/match_{n}.npz"
      r = C.run_child(__file__, common + ["--n", str(n), "--check-file", chk])
      results.append(r)
      print(
        f"N={n}: {r['time_s']:.3f} s, floor {r['floor_s']:.3f} s, ratio {r['ratio_to_floor']:.2f}, "
        f"extra {r['extra_peak_mb']:.0f} MB",
        flush=True,
      )
      if n in tsizes:
        t = C.run_child(__file__, common + ["--n", str(n), "--_impl", "torch", "--check-file", chk])
        t["speedup_ddl_jax"] = t["time_s"] / r["time_s"]
        t["memory_ratio_ddl_jax"] = r["extra_peak_mb"] / max(t["extra_peak_mb"], 1e-9)
        torch_results.append(t)
        print(
          f"  torch: {t['time_s']:.3f} s, extra {t['extra_peak_mb']:.0f} MB, "
          f"same result: {t.get('same_as_ddl_jax')}",
          flush=True,
        )
  hdr = [
    "N",
    "dense_match (s)",
    "floor: 2x jnp.dot same shape (s)",
    "ratio",
    "GFLOP/s",
    "ratio to 2048^3-matmul rate",
    "extra peak RSS (MB)",
  ]
  rows = [
    [
      r["n"],
      r["time_s"],
      r["floor_s"],
      r["ratio_to_floor"],
      r["gflops"],
      r["ratio_to_peak_floor"],
      r["extra_peak_mb"],
    ]
    for r in results
  ]
  print()
  table = C.print_table(hdr, rows)
  ttable = ""
  if torch_results:
    print()
    ttable = C.print_table(
      [
        "N",
        "PyTorch full response (s)",
        "ddl_jax (s)",
        "speed-up",
        "PyTorch extra MB",
        "ddl_jax extra MB",
        "memory ratio",
        "same kept/targets",
      ],
      [
        [
          t["n"],
          t["time_s"],
          t["time_s"] / t["speedup_ddl_jax"],
          t["speedup_ddl_jax"],
          t["extra_peak_mb"],
          t["extra_peak_mb"] * t["memory_ratio_ddl_jax"],
          t["memory_ratio_ddl_jax"],
          t.get("same_as_ddl_jax"),
        ]
        for t in torch_results
      ],
    )
  payload = {
    "benchmark": "matching",
    "machine": C.machine_info(),
    "tiny": a.tiny,
    "results": results,
    "torch": torch_results,
    "table_md": table,
    "torch_table_md": ttable,
  }
  C.write_json(a.out, payload)
  return payload


if __name__ == "__main__":
  main()
