"""Convert a checkpoint of the original PyTorch implementation into a ddl_jax model directory.

CLI::

    python -m ddl_jax.convert IN.pt OUT_DIR

writes an Orbax checkpoint of `{'params', 'batch_stats'}` plus `model_config.json`
into `OUT_DIR` (atomically: nothing is left behind on failure); torch is not needed. The
file is read by `ddl_jax.torch_checkpoint.load_torch_checkpoint` and written by
`ddl_jax.checkpoints.save_model`; `ddl_jax.load("IN.pt")` reads the `.pt` file directly.
"""

from __future__ import annotations

import sys
from pathlib import Path

from ddl_jax.checkpoints import load_model, require_empty_dir, save_model  # noqa: F401
from ddl_jax.errors import CheckpointError
from ddl_jax.torch_checkpoint import load_torch_checkpoint


def main(argv: list[str] | None = None) -> int:
  import argparse

  parser = argparse.ArgumentParser(
    prog="python -m ddl_jax.convert",
    description="Convert an original PyTorch FC-DenseNet checkpoint into a ddl_jax Orbax "
    "model directory (variables + model_config.json).",
  )
  parser.add_argument("input", help="checkpoint .pt written by the original training script")
  parser.add_argument("output", help="output directory (must not exist or be empty)")
  args = parser.parse_args(argv)
  try:
    require_empty_dir(Path(args.output))  # before the (slow) checkpoint load
    model, variables = load_torch_checkpoint(args.input)
    out = save_model(args.output, model, variables, extra={"source": str(Path(args.input))})
  except (CheckpointError, FileExistsError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  from ddl_jax.model import count_params

  print(f"wrote {out} ({count_params(variables):,} parameters, config {model.config()})")
  return 0


if __name__ == "__main__":
  sys.exit(main())
