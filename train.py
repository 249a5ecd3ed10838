r"""Train a dense descriptor. Thin entry point: flags -> ddl_jax.train.train_and_evaluate.

python train.py --config=configs/synthetic.py:quick --workdir=/tmp/run
python train.py --config=configs/default.py --workdir=runs/endo --config.optim.lr_max=1e-3
"""

import sys

from absl import app, flags
from ml_collections import config_flags

config_flags.DEFINE_config_file("config", None, "Training configuration file.", lock_config=True)
flags.DEFINE_string("workdir", None, "Directory for checkpoints, logs and metrics.")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
  del argv
  from absl import logging

  if not any(a.lstrip("-").startswith(("v=", "verbosity")) or a == "-v" for a in sys.argv[1:]):
    logging.set_verbosity(logging.WARNING)  # Orbax logs every file operation at INFO
  from ddl_jax.convert import CheckpointError
  from ddl_jax.data.colmap import SfmDataError
  from ddl_jax.torch_pickle import TorchFileError
  from ddl_jax.train import ConfigError, train_and_evaluate

  try:
    out = train_and_evaluate(flags.FLAGS.config, flags.FLAGS.workdir)
  except (ConfigError, SfmDataError, CheckpointError, TorchFileError, FileNotFoundError) as e:
    # bad input (config, sequences, frames, reconstructions, checkpoints): the message names it
    print(f"error: {e}", file=sys.stderr)
    sys.exit(2)
  val = out["val"]
  print(
    f"done: step {out['step']}, final loss {out['train'].get('loss', float('nan')):.4f}, "
    f"nan_skips {out['nan_skips']}"
    + (", " + ", ".join(f"val {k}={v:.3f}" for k, v in val.items()) if val else "")
  )


if __name__ == "__main__":
  app.run(main)
