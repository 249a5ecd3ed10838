"""The paper's three kinds of evaluation, for any model and the SIFT baselines.

    from ddl_jax.evaluation import evaluate, get_config
    config = get_config("sfm")          # or "pck", "flow"; "sfm,paper": the paper protocol
    config.sequences = "data/seq1,data/seq2"
    results = evaluate(config, "out/sfm")   # = out/sfm/results.json

* `pck_task` (`evaluation.pck`): Table 1, PCK@5/10/20 on the ground-truth correspondences of
  a reconstruction (SEQ/sparse/0), for `ddl`, `dense_sift` and `sift`.
* `flow_task` (`evaluation.flow`): Table 3, putative match ratio, precision and matching
  score on dense (synthetic) ground truth, for `ddl` and `dense_sift`.
* `sfm_task` (`evaluation.sfm`): Tables 2/4, dense matches of the learned descriptor into
  COLMAP (`ddl_jax.sfm.run_sfm`) next to DoG+SIFT+MNN (`sift`) and COLMAP's own SIFT
  (`colmap_sift`) through the same mapper.

Every task returns `{method: {metric: value}}` and writes figures into its work dir;
`evaluate` runs the one its config names and writes WORKDIR/results.json and results.md.
Errors in the input are `ddl_jax.errors.EvalError` (a `DDLError`) naming it.
"""

from __future__ import annotations

from ddl_jax.describers import describe_fns, weights_digest
from ddl_jax.errors import EvalError

from .common import TASK_METHODS
from .config import get_config
from .flow import flow_task
from .pck import pck_task
from .report import RESULTS_VERSION, markdown_table, results_payload, write_results
from .sfm import COLMAP_SEQUENTIAL_OVERLAP, method_conf, sfm_options, sfm_task

TASKS = {"pck": pck_task, "flow": flow_task, "sfm": sfm_task}

__all__ = [
  "evaluate",
  "get_config",
  "TASKS",
  "TASK_METHODS",
  "pck_task",
  "flow_task",
  "sfm_task",
  "sfm_options",
  "method_conf",
  "markdown_table",
  "write_results",
  "results_payload",
  "describe_fns",
  "weights_digest",
  "EvalError",
  "COLMAP_SEQUENTIAL_OVERLAP",
  "RESULTS_VERSION",
]


def _split(text) -> list[str]:
  return [s.strip() for s in str(text).split(",") if s.strip()]


def evaluate(config, workdir) -> dict:
  """Run the task of `config` (`get_config()`'s keys) and write WORKDIR/results.{json,md}.

  Returns what results.json holds: `{"task", "methods": {method: {metric: value}},
  "format_version", "model", "shift_average", "sequences"}`. EvalError (or another
  `DDLError`) naming the bad input; nothing is written then.
  """
  task = config.task
  if task not in TASKS:
    raise EvalError(f"config.task={task!r}: choose one of {sorted(TASKS)}")
  seqs = _split(config.sequences)
  if not seqs:
    raise EvalError("config.sequences: give one or more sequence folders (comma-separated)")
  methods = _split(config.methods) or None
  options = dict(config[task])
  if task in ("pck", "sfm"):
    options["seed"] = config.seed
  if task == "sfm":
    options["verbose"] = bool(config.get("verbose", False))
  model_spec = config.model
  if config.shift_average and (methods is None or "ddl" in methods):
    model_spec = describe_fns(["ddl"], config.model, shift_average=True)["ddl"]
  res = TASKS[task](seqs, methods=methods, model_spec=model_spec, workdir=workdir, **options)
  extra = {"model": config.model, "shift_average": bool(config.shift_average), "sequences": seqs}
  write_results(workdir, task, res, extra=extra)
  return results_payload(task, res, extra)
