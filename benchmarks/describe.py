"""Descriptor extraction speed: jitted eval forward of the default FC-DenseNet vs PyTorch.

For each batch size (each in its own subprocess): the jitted `model.apply(..., train=False)`
on `(B, 256, 320, 3)` normalised images, median of `--repeats` calls after a warm-up
(compilation excluded), images/s, peak RSS during the timed calls; and the same for
a PyTorch FC-DenseNet of the same architecture (`_torch_ref.py`) in eval mode under
`torch.no_grad()` with `torch.set_num_threads(--threads)`.

  python benchmarks/describe.py --out benchmarks/results/describe.json
  python benchmarks/describe.py --tiny --out /tmp/d.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402


def _images(a):
  import numpy as np

  rng = np.random.default_rng(0)
  u = rng.integers(0, 256, (a.batch, a.height, a.width, 3), dtype=np.uint8)
  return ((u.astype(np.float32) / 255.0 - 0.5) / 0.5).astype(np.float32)


def _child_jax(a):
  import jax
  import jax.numpy as jnp

  import ddl_jax  # noqa: F401
  from ddl_jax.model import FCDenseNet, init_variables

  model = FCDenseNet(**(C.TINY_MODEL if a.tiny else {}))
  variables = init_variables(model)
  x = jnp.asarray(_images(a))
  fwd = jax.jit(lambda v, x: model.apply(v, x, train=False))
  run = lambda: jax.block_until_ready(fwd(variables, x))  # noqa: E731
  run()
  with C.PeakRSS() as mem:
    t = C.time_calls(run, a.repeats, warmup=0)
  return {
    "impl": "ddl_jax",
    "batch": a.batch,
    "time_s": t["median_s"],
    "time_detail": t,
    "s_per_image": t["median_s"] / a.batch,
    "images_per_s": a.batch / t["median_s"],
    "peak_rss_mb": mem.peak_mb,
    "extra_peak_mb": mem.extra_mb,
  }


def _child_torch(a):
  import torch
  from _torch_ref import TorchFCDenseNet

  torch.set_num_threads(a.threads)
  model = TorchFCDenseNet(**(C.TINY_MODEL if a.tiny else {})).eval()
  x = torch.from_numpy(_images(a).transpose(0, 3, 1, 2).copy())

  def run():
    with torch.no_grad():
      model(x)

  run()
  with C.PeakRSS() as mem:
    t = C.time_calls(run, a.repeats, warmup=0)
  return {
    "impl": "torch",
    "batch": a.batch,
    "threads": a.threads,
    "time_s": t["median_s"],
    "time_detail": t,
    "s_per_image": t["median_s"] / a.batch,
    "images_per_s": a.batch / t["median_s"],
    "peak_rss_mb": mem.peak_mb,
    "extra_peak_mb": mem.extra_mb,
  }


def main(argv=None):
  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  p.add_argument("--batches", default="1,8")
  p.add_argument("--height", type=int, default=256)
  p.add_argument("--width", type=int, default=320)
  p.add_argument("--repeats", type=int, default=5)
  p.add_argument(
    "--threads",
    default="2,1",
    help="torch thread counts to time (comma list; 2 = the machine's cores)",
  )
  p.add_argument("--no-torch", action="store_true")
  p.add_argument("--tiny", action="store_true", help="smoke run: tiny network, 32x32, batch 1")
  p.add_argument("--out", default=None)
  p.add_argument("--_child", action="store_true", help=argparse.SUPPRESS)
  p.add_argument("--_impl", default="jax", help=argparse.SUPPRESS)
  p.add_argument("--batch", type=int, default=1, help=argparse.SUPPRESS)
  a = p.parse_args(argv)
  if a._child:
    a.threads = int(str(a.threads).split(",")[0])
    res = _child_torch(a) if a._impl == "torch" else _child_jax(a)
    print(json.dumps(res), flush=True)
    return res
  if a.tiny:
    a.height, a.width, a.batches, a.repeats = 32, 32, "1", 2
  if a.tiny:
    a.threads = a.threads.split(",")[0]
  threads = [int(t) for t in str(a.threads).split(",") if t]
  common = ["--height", str(a.height), "--width", str(a.width), "--repeats", str(a.repeats)] + (
    ["--tiny"] if a.tiny else []
  )
  results = []
  for b in [int(s) for s in a.batches.split(",") if s]:
    r = C.run_child(__file__, common + ["--batch", str(b)])
    row = {"batch": b, "jax": r}
    print(
      f"B={b} ddl_jax: {r['s_per_image']:.3f} s/image, {r['images_per_s']:.2f} img/s", flush=True
    )
    row["torch"] = []
    if not a.no_torch:
      for th in threads:
        t = C.run_child(
          __file__, common + ["--batch", str(b), "--_impl", "torch", "--threads", str(th)]
        )
        t["ddl_jax_speedup"] = t["s_per_image"] / r["s_per_image"]
        row["torch"].append(t)
        print(f"B={b} torch ({th} threads): {t['s_per_image']:.3f} s/image", flush=True)
    results.append(row)
  hdr = [
    "batch",
    "implementation",
    "s/image",
    "images/s",
    "peak RSS (MB)",
    "ddl_jax speed-up over it",
  ]
  rows = []
  for r in results:
    j = r["jax"]
    rows.append(
      [r["batch"], "ddl_jax (jit)", j["s_per_image"], j["images_per_s"], j["peak_rss_mb"], ""]
    )
    for t in r["torch"]:
      rows.append(
        [
          r["batch"],
          f"PyTorch eval ({t['threads']} threads)",
          t["s_per_image"],
          t["images_per_s"],
          t["peak_rss_mb"],
          t["ddl_jax_speedup"],
        ]
      )
  print()
  table = C.print_table(hdr, rows)
  payload = {
    "benchmark": "describe",
    "machine": C.machine_info(),
    "tiny": a.tiny,
    "height": a.height,
    "width": a.width,
    "results": results,
    "table_md": table,
  }
  C.write_json(a.out, payload)
  return payload


if __name__ == "__main__":
  main()
