"""Shared by the training tests: the repository root, `configs/default.py` and its quick
variant pointed at a folder of synthetic data (the fixtures `synth_root` and `quick_run` in
conftest.py)."""

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "configs"))
import default as default_config  # noqa: E402


def quick_config(synth_root, **over):
  """`configs/default.py:quick` without progress bars, its synthetic data in synth_root;
  over: dotted keys -> values."""
  c = default_config.get_config("quick")
  c.progress = False
  c.data.synthetic.out_dir = str(synth_root)
  for k, v in over.items():
    node = c
    *path, leaf = k.split(".")
    for p in path:
      node = node[p]
    node[leaf] = v
  return c
