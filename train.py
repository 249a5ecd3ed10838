r"""Train a dense descriptor. Thin entry point: flags -> ddl_jax.train.train_and_evaluate.

python train.py --config=configs/synthetic.py:quick --workdir=/tmp/run
python train.py --config=configs/default.py --workdir=runs/endo --config.optim.lr_max=1e-3
python train.py --config=configs/adapt.py --workdir=runs/adapt --config.adapt.sequences=V1,V2

A config with an `adapt` section runs ddl_jax.adapt.adapt (self-supervised rounds on
frames-only videos) instead.

Bad input (a config value or variant, sequences, frames, checkpoints) prints one line
`error: ...` naming it and exits with status 2.
"""

import sys

from absl import app, flags
from ml_collections import config_flags

config_flags.DEFINE_config_file("config", None, "Training configuration file.", lock_config=True)
flags.DEFINE_string("workdir", None, "Directory for checkpoints, logs and metrics.")
flags.mark_flags_as_required(["config", "workdir"])


def _fail(message: str):
  print(f"error: {message}", file=sys.stderr)
  sys.exit(2)


def parse_flags(argv):
  """absl's flag parsing, with a bad flag or config file as one `error:` line (no traceback)."""
  try:
    args = flags.FLAGS(argv)
  except flags.Error as e:
    lines = [line.strip() for line in str(e).splitlines() if line.strip()]
    if len(lines) > 1:  # a config file raised: "flag --config=...: Error whilst parsing ...
      flag = lines[0].split(": Error whilst parsing config file", 1)[0]
      _fail(f"{flag}: {lines[-1].split(': ', 1)[-1]}")  # ... ValueError: <the message>"
    _fail(lines[0] if lines else type(e).__name__)
  try:
    flags.FLAGS.config.get("seed")  # a config file that could not be read raises here
  except OSError as e:
    lines = [line.strip() for line in str(e).splitlines() if line.strip()]
    _fail(f"flag --config={flags.FLAGS['config'].serialize().split('=', 1)[-1]}: {lines[-1]}")
  return args


def main(argv):
  del argv
  from absl import logging

  if not any(a.lstrip("-").startswith(("v=", "verbosity")) or a == "-v" for a in sys.argv[1:]):
    logging.set_verbosity(logging.WARNING)  # Orbax logs every file operation at INFO
  from ddl_jax.errors import DDLError
  from ddl_jax.train import train_and_evaluate

  config = flags.FLAGS.config
  try:
    if "adapt" in config:
      from ddl_jax.adapt import adapt, round_line

      out = adapt(config, flags.FLAGS.workdir)
      print(f"done: {len(out['rounds'])} rounds, model {out['model']}")
      print("last " + round_line(out["rounds"][-1]))
      return
    out = train_and_evaluate(config, flags.FLAGS.workdir)
  except (DDLError, FileNotFoundError) as e:
    # bad input (config, sequences, frames, reconstructions, checkpoints): the message names it
    _fail(str(e))
  val = out["val"]
  print(
    f"done: step {out['step']}, final loss {out['train'].get('loss', float('nan')):.4f}, "
    f"nan_skips {out['nan_skips']}"
    + (", " + ", ".join(f"val {k}={v:.3f}" for k, v in val.items()) if val else "")
  )


if __name__ == "__main__":
  app.run(main, flags_parser=parse_flags)
