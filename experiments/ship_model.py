"""Copy a trained checkpoint into the package as a shipped model (ddl_jax/pretrained/NAME.*).

  python experiments/ship_model.py RUNS/rr_ft5 --best                # what train_shipped.sh ships
  python experiments/ship_model.py WORKDIR --name NAME [--step N | --best] [--out_dir DIR]

Writes NAME.msgpack (the weights) and NAME.json (the model, the training config, the validation
curve from metrics.jsonl, the machine and a note); every model spec accepts the .msgpack.
"""

import argparse
import json
import os
import platform
import subprocess
from pathlib import Path

from ddl_jax.checkpoints import load_checkpoint_variables
from ddl_jax.pretrained import save_pretrained


def main(argv=None):
  p = argparse.ArgumentParser()
  p.add_argument("workdir", type=Path)
  p.add_argument("--name", default="default")
  p.add_argument("--step", type=int, default=None)
  p.add_argument("--best", action="store_true")
  p.add_argument("--note", default="")
  p.add_argument("--machine", default="", help="what trained it (default: this machine)")
  p.add_argument(
    "--out_dir", default=None, help="write NAME.msgpack/.json here, not into the package"
  )
  a = p.parse_args(argv)
  model, variables = load_checkpoint_variables(a.workdir, step=a.step, best=a.best)
  lines = [
    json.loads(l) for l in (a.workdir / "metrics.jsonl").read_text().splitlines() if l.strip()
  ]
  val = [l for l in lines if "val/pck@5" in l]
  cpu = subprocess.run(
    ["bash", "-c", "lscpu | grep 'Model name' | sed 's/.*: *//'"], capture_output=True, text=True
  ).stdout.strip()
  meta = {
    "training_config": json.loads((a.workdir / "config.json").read_text()),
    "validation": val,
    "machine": a.machine or f"{cpu}, {platform.machine()}, {os.cpu_count()} cores",
    "note": a.note,
  }
  print(save_pretrained(model, variables, a.name, meta, directory=a.out_dir))


if __name__ == "__main__":
  main()
