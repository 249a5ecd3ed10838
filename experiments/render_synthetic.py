r"""Render (once) the synthetic sequences of a training config, several processes at a time.

  python experiments/render_synthetic.py --config=configs/synthetic.py:gpu128 --workdir=/tmp/run \
      [--config.data.synthetic.out_dir=DIR] [--config.data.synthetic.workers=16] [other --config.* flags]

Takes train.py's flags (the others are ignored here), so that `train.py` with the same flags
finds every sequence on disk: the folder is data.synthetic.out_dir (default WORKDIR/synthetic_data),
the processes data.synthetic.workers. Existing sequences are kept.
"""

import time

from absl import app, flags
from ml_collections import config_flags

config_flags.DEFINE_config_file("config", None, "Training configuration file.", lock_config=True)
flags.DEFINE_string("workdir", None, "The training workdir.")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
  del argv
  from ddl_jax import inputs

  c = flags.FLAGS.config
  if c.data.source != "synthetic":
    raise app.UsageError(f"config.data.source is {c.data.source!r}; nothing to render")
  t = time.time()
  train, val = inputs.synthetic_dirs(c, flags.FLAGS.workdir)
  print(
    f"{len(train)} training, {len(val)} validation sequences in {train[0].parent}, "
    f"{time.time() - t:.0f} s ({c.data.synthetic.workers} processes)"
  )


if __name__ == "__main__":
  app.run(main)
