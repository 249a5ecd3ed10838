r"""Evaluate descriptors: thin entry point, flags -> ddl_jax.evaluation.

python eval.py --config=configs/eval.py --config.task=sfm --config.sequences=SEQ --workdir=out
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
  from ddl_jax import evaluation as E

  cfg, workdir = flags.FLAGS.config, flags.FLAGS.workdir
  try:
    if cfg.task not in E.TASKS:
      raise E.EvalError(f"config.task={cfg.task!r}: choose one of {sorted(E.TASKS)}")
    seqs = [s.strip() for s in str(cfg.sequences).split(",") if s.strip()]
    if not seqs:
      raise E.EvalError("config.sequences: give one or more sequence folders (comma-separated)")
    methods = [m.strip() for m in str(cfg.methods).split(",") if m.strip()] or None
    kw = dict(cfg[cfg.task])
    if cfg.task == "pck":
      kw["seed"] = cfg.seed
    if cfg.task == "sfm":
      kw["seed"] = cfg.seed
    model_spec = cfg.model
    if cfg.shift_average and (methods is None or "ddl" in methods):
      model_spec = E.describe_fns(["ddl"], cfg.model, shift_average=True)["ddl"]
    res = E.TASKS[cfg.task](seqs, methods=methods, model_spec=model_spec, workdir=workdir, **kw)
  except (E.EvalError, ValueError, FileNotFoundError, RuntimeError) as e:
    print(f"error: {e}", file=sys.stderr)
    sys.exit(2)
  E.write_results(
    workdir,
    cfg.task,
    res,
    extra={"model": cfg.model, "shift_average": bool(cfg.shift_average), "sequences": seqs},
  )
  print(E.markdown_table(cfg.task, res))


if __name__ == "__main__":
  app.run(main)
