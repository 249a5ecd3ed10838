"""Describe, match and train speed on whatever backend JAX runs on (CPU, GPU or TPU).

For each product precision (`ddl_jax.ops.PRECISIONS`; "auto" is float32 on the CPU and
the accelerator's fast TF32/bf16 pass elsewhere), with the default FC-DenseNet:

* describe: one pair of 256x320 frames (a batch of 2) through the network;
* match: `fast_dense_match` and exhaustive `dense_match` of `--queries` queries of one
  frame into the other, in both directions (the cycle check), on descriptor maps of a
  development synthetic sequence rendered with the shipped model;
* describe + match: the paper's per-pair figure (37 ms on a Tesla M60, exhaustive
  matching);
* train: steps/s of the project's own jitted, data-parallel `train_step` at the paper
  batch (`configs/default.py`: 8 pairs of 256x320, 10 correspondences each) over all
  local devices, on synthetic batches.

Timings are medians after a warm-up call (compilation excluded). Where precisions
differ, the share of queries with the same kept/rejected decision and target as float32
("highest") is reported too.

  python benchmarks/device.py --out benchmarks/results/device.json
  python benchmarks/device.py --quick --out /tmp/d.json      # smoke run, tiny network
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402


def _frames(h: int, w: int, root: Path):
  """Two frames (2, H, W, 3) uint8 of development sequence 6000 and a query grid."""
  from ddl_jax.data.synthetic import generate_sequence
  from ddl_jax.sequences import list_images, load_image

  seq = root / "seq"
  if not seq.exists():
    generate_sequence(seq, seed=6000, frames=2, height=h, width=w)
  names = list_images(seq)
  return np.stack([load_image(seq, n) for n in names[:2]])


def _queries(n: int, h: int, w: int) -> np.ndarray:
  rng = np.random.default_rng(0)
  flat = rng.choice(h * w, size=min(n, h * w), replace=False)
  return np.stack([flat % w, flat // w], -1).astype(np.int32)


def _same(out: dict, ref: dict) -> float:
  same = (out["valid"] == ref["valid"]) & (
    ~ref["valid"] | np.all(out["points_b"] == ref["points_b"], -1)
  )
  return float(same.mean())


def _train_rate(model, a) -> dict:
  import jax
  import jax.numpy as jnp

  from ddl_jax import parallel, train

  sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
  from configs import default

  config = default.get_config()
  config.model.precision = model.precision
  if a.quick:
    config.model.update({k: v for k, v in C.TINY_MODEL.items() if k in config.model})
    config.data.batch_size = len(jax.devices())
  b, s = int(config.data.batch_size), int(config.data.sampling_size)
  mesh = parallel.make_mesh()
  step, _ = train.make_steps(config, mesh)
  state = parallel.replicate(train.create_train_state(config), mesh)
  rng = np.random.default_rng(0)
  h, w = a.height, a.width
  batch = {
    "image_src": rng.integers(0, 256, (b, h, w, 3), dtype=np.uint8),
    "image_tgt": rng.integers(0, 256, (b, h, w, 3), dtype=np.uint8),
    "points_src": np.stack([rng.integers(0, w, (b, s)), rng.integers(0, h, (b, s))], -1),
    "points_tgt": np.stack([rng.integers(0, w, (b, s)), rng.integers(0, h, (b, s))], -1),
    "valid": np.ones((b, s), bool),
  }
  batch = parallel.shard_batch({k: jnp.asarray(v) for k, v in batch.items()}, mesh)
  box = [state]

  def run():
    box[0], m = step(box[0], batch)
    jax.block_until_ready(m["loss"])

  t = C.time_calls(run, a.repeats, warmup=1)
  return {"batch": b, "devices": len(jax.devices()), "steps_per_s": 1.0 / t["median_s"]}


def main(argv=None):
  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  p.add_argument("--height", type=int, default=256)
  p.add_argument("--width", type=int, default=320)
  p.add_argument("--queries", type=int, default=14000, help="queries per pair (paper DoG: ~14k)")
  p.add_argument("--precisions", default="highest,default", help="of ddl_jax.ops.PRECISIONS")
  p.add_argument("--repeats", type=int, default=3)
  p.add_argument("--no-train", action="store_true", help="skip the train-step timing")
  p.add_argument("--quick", "--tiny", dest="quick", action="store_true", help="smoke run")
  p.add_argument("--out", default=None)
  a = p.parse_args(argv)
  import tempfile

  import jax

  import ddl_jax
  from ddl_jax import ops

  if a.quick:
    a.height, a.width, a.queries, a.repeats = 64, 64, 200, 1
    a.precisions = a.precisions.split(",")[0]
    model = ddl_jax.FCDenseNet(**C.TINY_MODEL)
    variables = ddl_jax.init_variables(model, seed=0)
  else:
    model, variables = ddl_jax.load_pretrained()
  precisions = [s for s in a.precisions.split(",") if s]
  with tempfile.TemporaryDirectory(prefix="ddl_device_") as tmp:
    images = _frames(a.height, a.width, Path(tmp))
  q = _queries(a.queries, a.height, a.width)
  rows, ref = [], {}
  for prec in precisions:
    m = dataclasses.replace(model, precision=prec)
    describe = jax.jit(lambda v, x, m=m: m.apply(v, ddl_jax.preprocess(x)))
    x = jax.numpy.asarray(images)
    t_desc = C.time_calls(lambda: describe(variables, x).block_until_ready(), a.repeats)
    desc = describe(variables, x)
    row = {
      "precision": prec,
      "resolved": ops.precision_name(prec),
      "describe_s": t_desc["median_s"],
    }
    for name, fn in (("fast", ddl_jax.fast_dense_match), ("exhaustive", ddl_jax.dense_match)):
      out = fn(desc[0], desc[1], q, precision=prec)
      t = C.time_calls(lambda fn=fn: fn(desc[0], desc[1], q, precision=prec), a.repeats, warmup=0)
      row[f"match_{name}_s"] = t["median_s"]
      row[f"pair_{name}_s"] = t_desc["median_s"] + t["median_s"]
      ref.setdefault(name, out)
      row[f"same_as_{precisions[0]}_{name}"] = _same(out, ref[name])
    if not a.no_train:
      row["train"] = _train_rate(m, a)
    rows.append(row)
    print(
      f"[device] {prec:8s} describe {row['describe_s']:.4f} s  match fast "
      f"{row['match_fast_s']:.4f} s  exhaustive {row['match_exhaustive_s']:.4f} s"
      + (f"  train {row['train']['steps_per_s']:.2f} steps/s" if "train" in row else ""),
      flush=True,
    )
  dev = jax.devices()[0]
  table = C.print_table(
    [
      "precision",
      "describe (s)",
      "match fast (s)",
      "match exhaustive (s)",
      "describe + fast match (s)",
      "same as float32",
      "train steps/s",
    ],
    [
      [
        f"{r['precision']} ({r['resolved']})",
        f"{r['describe_s']:.4f}",
        f"{r['match_fast_s']:.4f}",
        f"{r['match_exhaustive_s']:.4f}",
        f"{r['pair_fast_s']:.4f}",
        f"{r[f'same_as_{precisions[0]}_fast']:.4f}",
        f"{r['train']['steps_per_s']:.2f}" if "train" in r else "",
      ]
      for r in rows
    ],
  )
  payload = {
    "benchmark": "device",
    "machine": C.machine_info(),
    "backend": jax.default_backend(),
    "device_kind": getattr(dev, "device_kind", str(dev)),
    "tiny": a.quick,
    "config": vars(a),
    "results": rows,
    "table_md": table,
  }
  C.write_json(a.out, payload)
  return payload


if __name__ == "__main__":
  main()
