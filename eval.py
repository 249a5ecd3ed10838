r"""Evaluate descriptors: a thin command line around `ddl_jax.evaluation.evaluate`.

python eval.py --config=configs/eval.py --config.task=sfm --config.sequences=SEQ --workdir=out
python eval.py --config=configs/eval.py:sfm,video --config.sequences=SEQ --workdir=out

Bad input (a config value or variant, sequences, models) prints one line `error: ...` naming it
and exits with status 2.
"""

import sys

from absl import app, flags
from ml_collections import config_flags

config_flags.DEFINE_config_file("config", None, "Evaluation configuration file.", lock_config=True)
flags.DEFINE_string("workdir", None, "Output directory (results.json, results.md, figures).")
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
      _fail(f"{flag}: {lines[-1].split(': ', 1)[-1]}")  # ... ConfigError: <the message>"
    _fail(lines[0] if lines else type(e).__name__)
  except (AttributeError, KeyError) as e:  # --config.X.Y=... naming a key the config lacks
    text = str(e).strip("'\"").replace("\\n", "; ").replace("\\'", "'").replace("\n", "; ")
    bad = [a.split("=", 1)[0] for a in argv[1:] if a.startswith("--config.")]
    _fail(f"no such config key among {', '.join(bad)}: {text}")
  return args


def main(argv):
  del argv
  from absl import logging

  if not any(a.lstrip("-").startswith(("v=", "verbosity")) or a == "-v" for a in sys.argv[1:]):
    logging.set_verbosity(logging.WARNING)  # Orbax logs every file operation at INFO
  from ddl_jax.errors import DDLError
  from ddl_jax.evaluation import evaluate, markdown_table

  try:
    res = evaluate(flags.FLAGS.config, flags.FLAGS.workdir)
  except (DDLError, FileNotFoundError) as e:
    _fail(str(e))
  print(markdown_table(res["task"], res["methods"]))


if __name__ == "__main__":
  app.run(main, flags_parser=parse_flags)
