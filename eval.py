r"""Evaluate descriptors: a thin command line around `ddl_jax.evaluation.evaluate`.

python eval.py --config=configs/eval.py --config.task=sfm --config.sequences=SEQ --workdir=out
python eval.py --config=configs/eval.py:sfm,video --config.sequences=SEQ --workdir=out
"""

import sys

from absl import app, flags
from ml_collections import config_flags

config_flags.DEFINE_config_file("config", None, "Evaluation configuration file.", lock_config=True)
flags.DEFINE_string("workdir", None, "Output directory (results.json, results.md, figures).")
flags.mark_flags_as_required(["config", "workdir"])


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
    print(f"error: {e}", file=sys.stderr)
    sys.exit(2)
  print(markdown_table(res["task"], res["methods"]))


if __name__ == "__main__":
  app.run(main)
