"""Training step speed and memory on the CPU: ddl_jax vs a PyTorch step of the same network.

One step = what the project's training does (`ddl_jax/train.py`): the source and target
images of B pairs go through the default FC-DenseNet as one batch of 2B images in train
mode (BatchNorm batch statistics), the descriptor maps are split, the Relative Response
loss is applied in both directions and averaged (`sampling_size` correspondences per
pair), and SGD with momentum 0.9 updates the parameters. The JAX step is one jitted
program with donated state. Each configuration runs in its own subprocess:

* time: median of `--repeats` steps after two warm-up steps (compilation excluded); the
  ddl_jax and PyTorch processes alternate `--rounds` times and their steps are pooled, so
  both see the same (shared, varying) machine load;
* images/s counts all 2B images of a step; pairs/s = steps/s x B;
* peak RSS: the process's resident-memory high-water mark during the timed steps
  (reset before them), and `extra` = that minus the RSS just before them.

The PyTorch step (`_torch_ref.py`: the same architecture, written from the description
in the parity README) uses `torch.set_num_threads(--threads)`.

  python benchmarks/train_step.py --out benchmarks/results/train_step.json
  python benchmarks/train_step.py --tiny --out /tmp/t.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402


def _model_kwargs(a):
  return C.TINY_MODEL if a.tiny else {}


def _data(a):
  import numpy as np

  rng = np.random.default_rng(0)
  b = a.batch
  imgs = rng.integers(0, 256, (2 * b, a.height, a.width, 3), dtype=np.uint8)
  pts = np.stack(
    [rng.integers(0, a.width, (b, a.samples)), rng.integers(0, a.height, (b, a.samples))], -1
  ).astype(np.float32)
  # Target points: a small shift of the source points (clipped), as a stand-in for real
  # correspondences; the cost does not depend on the values.
  tgt = np.clip(pts + np.float32(3.0), 0, [a.width - 1, a.height - 1]).astype(np.float32)
  return imgs, pts, tgt


def _build_jax(a):
  """Compile the JAX step; returns `(run, info)` where `run()` does one blocking step."""
  import jax
  import jax.numpy as jnp
  import optax

  from ddl_jax import losses, ops
  from ddl_jax.model import FCDenseNet, init_variables, preprocess

  model = FCDenseNet(**_model_kwargs(a), conv_impl=a.impl)
  variables = init_variables(model)
  tx = optax.sgd(1e-3, momentum=0.9)
  loss_core = losses.relative_response_loss.core
  b = a.batch

  def step(params, batch_stats, opt_state, images, ps, pt, valid):
    def loss_fn(p):
      desc, new_vars = model.apply(
        {"params": p, "batch_stats": batch_stats},
        preprocess(images),
        train=True,
        mutable=["batch_stats"],
      )
      ds, dt = desc[:b], desc[b:]
      loss = 0.5 * (loss_core(ds, dt, ps, pt, valid) + loss_core(dt, ds, pt, ps, valid))
      return loss, new_vars["batch_stats"]

    (loss, new_bs), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
    updates, new_opt = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), new_bs, new_opt, loss

  imgs, ps, pt = _data(a)
  imgs, ps, pt = jnp.asarray(imgs), jnp.asarray(ps), jnp.asarray(pt)
  valid = jnp.ones(ps.shape[:2], jnp.float32)
  state = [variables["params"], variables["batch_stats"], tx.init(variables["params"])]
  import time

  t0 = time.perf_counter()
  compiled = jax.jit(step, donate_argnums=(0, 1, 2)).lower(*state, imgs, ps, pt, valid).compile()
  compile_s = time.perf_counter() - t0
  losses_seen = []

  def run():
    out = compiled(*state, imgs, ps, pt, valid)
    state[:] = out[:3]
    losses_seen.append(float(out[3]))  # blocks until the step is done

  return run, {
    "compile_s": compile_s,
    "losses": losses_seen,
    "conv_impl": ops.resolve_conv_impl(a.impl),
  }


def _timed_steps(run, a, **fields) -> dict:
  """Two warm-up steps, then `a.repeats` timed steps under a peak-RSS probe."""
  b = a.batch
  run()
  run()
  with C.PeakRSS() as mem:
    t = C.time_calls(run, a.repeats, warmup=0)
  return {
    **fields,
    "batch": b,
    "images_per_step": 2 * b,
    "time_s": t["median_s"],
    "time_detail": t,
    "steps_per_s": 1.0 / t["median_s"],
    "images_per_s": 2 * b / t["median_s"],
    "pairs_per_s": b / t["median_s"],
    "peak_rss_mb": mem.peak_mb,
    "extra_peak_mb": mem.extra_mb,
  }


def _child_jax(a):
  import numpy as np

  run, info = _build_jax(a)
  r = _timed_steps(run, a, impl="ddl_jax", conv_impl=info["conv_impl"])
  losses_seen = info["losses"]
  return r | {
    "compile_s": info["compile_s"],
    "loss_first": losses_seen[0],
    "finite": bool(np.isfinite(losses_seen).all()),
  }


def _build_torch(a):
  import numpy as np
  import torch
  from _torch_ref import TorchFCDenseNet, rr_loss

  torch.set_num_threads(a.threads)
  torch.manual_seed(0)
  model = TorchFCDenseNet(**_model_kwargs(a))
  model.train()
  opt = torch.optim.SGD(model.parameters(), lr=1e-3, momentum=0.9)
  imgs, ps, pt = _data(a)
  x = torch.from_numpy(((imgs.astype(np.float32) / 255.0 - 0.5) / 0.5).transpose(0, 3, 1, 2).copy())
  w = a.width
  i1 = torch.from_numpy((np.rint(ps[..., 0]) + np.rint(ps[..., 1]) * w).astype(np.int64))
  i2 = torch.from_numpy((np.rint(pt[..., 0]) + np.rint(pt[..., 1]) * w).astype(np.int64))
  b = a.batch
  losses_seen = []

  def run():
    opt.zero_grad(set_to_none=True)
    d = model(x)
    d1, d2 = d[:b], d[b:]
    loss = 0.5 * (rr_loss(d1, d2, i1, i2) + rr_loss(d2, d1, i2, i1))
    loss.backward()
    opt.step()
    losses_seen.append(float(loss))

  return run, {"losses": losses_seen}


def _child_torch(a):
  import numpy as np

  run, info = _build_torch(a)
  r = _timed_steps(run, a, impl="torch", threads=a.threads)
  return r | {"finite": bool(np.isfinite(info["losses"]).all())}


def main(argv=None):
  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  p.add_argument("--batches", default="1,4", help="pairs per step")
  p.add_argument("--impls", default="auto,xla", help="ddl_jax conv implementations to time")
  p.add_argument("--xla-batches", default="1", help="batches at which the 'xla' impl is timed")
  p.add_argument("--height", type=int, default=256)
  p.add_argument("--width", type=int, default=320)
  p.add_argument("--samples", type=int, default=10, help="correspondences per pair (sampling_size)")
  p.add_argument("--repeats", type=int, default=3)
  p.add_argument(
    "--threads",
    default="2,1",
    help="torch thread counts to time (comma list; 2 = the machine's cores)",
  )
  p.add_argument("--no-torch", action="store_true")
  p.add_argument(
    "--rounds",
    type=int,
    default=2,
    help="alternate the ddl_jax and PyTorch (first --threads value) processes this "
    "many times per batch and pool their step times (fair under varying load)",
  )
  p.add_argument("--tiny", action="store_true", help="smoke run: tiny network, 32x32, batch 1")
  p.add_argument("--out", default=None)
  p.add_argument("--_child", action="store_true", help=argparse.SUPPRESS)
  p.add_argument("--_impl", default="jax", help=argparse.SUPPRESS)
  p.add_argument("--impl", default="auto", help=argparse.SUPPRESS)
  p.add_argument("--batch", type=int, default=1, help=argparse.SUPPRESS)
  a = p.parse_args(argv)
  if a._child:
    a.threads = int(str(a.threads).split(",")[0])
    res = _child_torch(a) if a._impl == "torch" else _child_jax(a)
    print(json.dumps(res), flush=True)
    return res
  if a.tiny:
    a.height, a.width, a.batches, a.repeats, a.samples = 32, 32, "1", 2, 4
    a.impls, a.threads = "auto", str(a.threads).split(",")[0]
    a.rounds = 1
  threads = [int(t) for t in str(a.threads).split(",") if t]
  common = [
    "--height",
    str(a.height),
    "--width",
    str(a.width),
    "--samples",
    str(a.samples),
    "--repeats",
    str(a.repeats),
  ] + (["--tiny"] if a.tiny else [])
  xla_b = {int(s) for s in a.xla_batches.split(",") if s}
  results = []

  def pooled(runs):
    """Merge repeated runs of one configuration: median over all their timed steps."""
    import numpy as np

    r = dict(runs[-1])
    steps = [x for run in runs for x in run["time_detail"]["all_s"]]
    r["time_s"] = float(np.median(steps))
    r["time_runs_s"] = [run["time_s"] for run in runs]
    r["peak_rss_mb"] = max(run["peak_rss_mb"] for run in runs)
    r["extra_peak_mb"] = max(run["extra_peak_mb"] for run in runs)
    r["steps_per_s"] = 1.0 / r["time_s"]
    r["images_per_s"] = r["images_per_step"] / r["time_s"]
    r["pairs_per_s"] = r["batch"] / r["time_s"]
    r["finite"] = all(run["finite"] for run in runs)
    return r

  for b in [int(s) for s in a.batches.split(",") if s]:
    runs = {}
    for rnd in range(max(1, a.rounds)):
      for impl in [s for s in a.impls.split(",") if s]:
        if impl == "xla" and (b not in xla_b or rnd > 0):
          continue
        r = C.run_child(__file__, common + ["--batch", str(b), "--impl", impl])
        runs.setdefault(f"jax_{impl}", []).append(r)
        print(
          f"B={b} ddl_jax[{impl}->{r['conv_impl']}]: {r['time_s']:.3f} s/step, "
          f"{r['images_per_s']:.2f} img/s, peak RSS {r['peak_rss_mb']:.0f} MB",
          flush=True,
        )
      for th in (threads if rnd == 0 else threads[:1]) if not a.no_torch else []:
        t = C.run_child(
          __file__, common + ["--batch", str(b), "--_impl", "torch", "--threads", str(th)]
        )
        runs.setdefault(f"torch_{th}", []).append(t)
        print(
          f"B={b} torch ({th} threads): {t['time_s']:.3f} s/step, "
          f"peak RSS {t['peak_rss_mb']:.0f} MB",
          flush=True,
        )
    row = {"batch": b, "torch": []}
    for k, v in runs.items():
      if k.startswith("jax_"):
        row[k] = pooled(v)
    row["torch"] = [pooled(runs[f"torch_{th}"]) for th in threads if f"torch_{th}" in runs]
    results.append(row)
  ref = f"PyTorch {threads[0]} threads" if threads and not a.no_torch else "PyTorch"
  hdr = [
    "pairs/step (images)",
    "implementation",
    "s/step",
    "steps/s",
    "images/s",
    "peak RSS (MB)",
    f"time vs {ref}",
    f"peak RSS vs {ref}",
  ]
  rows = []
  for row in results:
    t0 = row["torch"][0] if row["torch"] else None
    label = f"{row['batch']} ({2 * row['batch']})"
    for k, r in row.items():
      if not k.startswith("jax_"):
        continue
      rows.append(
        [
          label,
          f"ddl_jax, conv impl {k[4:]} ({r['conv_impl']})",
          r["time_s"],
          r["steps_per_s"],
          r["images_per_s"],
          r["peak_rss_mb"],
          r["time_s"] / t0["time_s"] if t0 else "",
          r["peak_rss_mb"] / t0["peak_rss_mb"] if t0 else "",
        ]
      )
    for t in row["torch"]:
      rows.append(
        [
          label,
          f"PyTorch ({t['threads']} threads)",
          t["time_s"],
          t["steps_per_s"],
          t["images_per_s"],
          t["peak_rss_mb"],
          t["time_s"] / t0["time_s"],
          t["peak_rss_mb"] / t0["peak_rss_mb"],
        ]
      )
  print()
  table = C.print_table(hdr, rows)
  payload = {
    "benchmark": "train_step",
    "machine": C.machine_info(),
    "tiny": a.tiny,
    "height": a.height,
    "width": a.width,
    "samples": a.samples,
    "results": results,
    "table_md": table,
  }
  C.write_json(a.out, payload)
  return payload


if __name__ == "__main__":
  main()
