"""Training: data-parallel jitted steps over all devices, Orbax checkpoints, validation PCK.

Entry point: `train_and_evaluate(config, workdir)` (called by the top-level `train.py`).
The pieces, in the shape of the flax examples:

* `create_train_state(config, model)`: fresh variables and optimizer state;
* `train_step(state, batch, *, model, tx, loss_fn) -> (state, metrics)`;
* `eval_step(variables, batch, *, model, thresholds) -> (pck counts, count)`;
* `train_and_evaluate` binds the steps' keyword arguments with `functools.partial` and jits
  each once (`ddl_jax.parallel.data_parallel`: state donated, batch sharded on the mesh
  axis `data`).

Data parallelism is written with `jax.shard_map` over a 1-D `Mesh(('data',))`:
parameters replicated, the batch sharded, BatchNorm statistics synchronised with
`axis_name='data'` (the model's `axis_name`), and the loss reduced over the *global* batch
(numerator and denominator `psum`-ed). On a single device the same function runs under
plain `jit` (no collectives). Its gradient is then the global-batch gradient: under
`shard_map` (default `check_vma=True`) the gradient of replicated parameters is
already summed over devices, so no `pmean(grads)` is applied (that would scale it
by the number of devices).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path
from typing import Any, Callable

import flax
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from ddl_jax import checkpoints, losses, parallel
from ddl_jax import metrics as metrics_lib
from ddl_jax.configs import validate_config
from ddl_jax.errors import ConfigError
from ddl_jax.model import FCDenseNet, init_variables, model_from_config, preprocess
from ddl_jax.summaries import MetricWriter, last_metrics

# ----------------------------------------------------------------------------- state


@flax.struct.dataclass
class TrainState:
  step: jax.Array
  params: Any
  batch_stats: Any
  opt_state: Any
  nan_skips: jax.Array

  def variables(self):
    return {"params": self.params, "batch_stats": self.batch_stats}


def cyclic_lr(lr_min: float, lr_max: float, half_cycle_steps: int):
  """Triangular cyclical learning rate (Smith 2017): min -> max -> min every 2 half cycles."""

  def schedule(step):
    cycle_pos = jnp.mod(jnp.asarray(step).astype(jnp.float32) / half_cycle_steps, 2.0)
    frac = 1.0 - jnp.abs(cycle_pos - 1.0)  # 0 at the cycle ends, 1 in the middle
    return lr_min + (lr_max - lr_min) * frac

  return schedule


def _schedule(optim: ml_collections.ConfigDict):
  return cyclic_lr(optim.lr_min, optim.lr_max, optim.half_cycle_steps)


def make_optimizer(optim: ml_collections.ConfigDict) -> optax.GradientTransformation:
  """SGD with momentum, a triangular cyclic learning rate and global-norm clipping."""
  chain = []
  if optim.grad_clip_norm:
    chain.append(optax.clip_by_global_norm(optim.grad_clip_norm))
  if optim.get("weight_decay", 0.0):
    chain.append(optax.add_decayed_weights(optim.weight_decay))
  chain.append(optax.sgd(_schedule(optim), momentum=optim.momentum or None))
  return optax.chain(*chain)


def make_model(config, axis_name: str | None = None) -> FCDenseNet:
  """The network of `config.model` (its `conv_impl` included); `axis_name` syncs BatchNorm."""
  return dataclasses.replace(model_from_config(dict(config.model)), axis_name=axis_name)


def make_loss_fn(config, axis_name: str | None = None) -> Callable:
  """`loss_fn(desc_src, desc_tgt, points_src, points_tgt, valid) -> scalar` of `config.loss`.

  The loss in both directions, averaged (`losses.symmetric_loss`), reduced over the global
  batch when `axis_name` is given.
  """
  core = losses.LOSSES[config.loss.name].core
  hyper = dict(config.loss.get("hparams", {}))
  return functools.partial(losses.symmetric_loss, core, axis_name=axis_name, **hyper)


def create_train_state(config, model: FCDenseNet | None = None) -> TrainState:
  """Fresh state: Kaiming-initialised variables (seed `config.seed`) and optimizer state."""
  model = model or make_model(config)
  variables = init_variables(model, seed=int(config.seed))
  tx = make_optimizer(config.optim)
  params = jax.tree_util.tree_map(jnp.asarray, variables["params"])
  # one jitted call instead of an eager (separately compiled) op per optimizer-state leaf
  return TrainState(
    step=jnp.zeros((), jnp.int32),
    params=params,
    batch_stats=jax.tree_util.tree_map(jnp.asarray, variables["batch_stats"]),
    opt_state=jax.jit(tx.init)(params),
    nan_skips=jnp.zeros((), jnp.int32),
  )


def init_from_model(state: TrainState, spec: str) -> TrainState:
  """`state` with its params and batch statistics taken from a trained model (fine-tuning).

  spec: anything `ddl_jax.load` accepts ("pretrained", an original `.pt`, a converted model
  dir, a training workdir[@STEP]). The step and the optimizer state stay fresh (a new
  optimizer's state does not depend on the parameter values). ConfigError naming `spec`
  when its variables do not fit `config.model`.
  """
  _, variables = checkpoints.load(spec)
  new = {}
  for group in ("params", "batch_stats"):
    ours = jax.tree_util.tree_flatten_with_path(getattr(state, group))
    theirs = {
      jax.tree_util.keystr(k): v
      for k, v in jax.tree_util.tree_flatten_with_path(variables.get(group, {}))[0]
    }
    names = [jax.tree_util.keystr(k) for k, _ in ours[0]]
    bad = [
      n
      for n, (_, v) in zip(names, ours[0])
      if n not in theirs or np.shape(theirs[n]) != np.shape(v)
    ]
    extra = sorted(set(theirs) - set(names))
    if bad or extra:
      raise ConfigError(
        f"config.init_from: the {group} of {spec!r} do not fit config.model: "
        f"{len(bad)} missing or differently shaped (e.g. {group}{(bad or extra)[0]}), "
        f"{len(extra)} unexpected"
      )
    leaves = [jnp.asarray(theirs[n], v.dtype) for n, (_, v) in zip(names, ours[0])]
    new[group] = jax.tree_util.tree_unflatten(ours[1], leaves)
  return state.replace(params=new["params"], batch_stats=new["batch_stats"])


# ----------------------------------------------------------------------------- steps


def _tree_select(ok, new, old):
  return jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, old)


def _images(batch):
  return preprocess(jnp.concatenate([batch["image_src"], batch["image_tgt"]], 0))


def train_step(state: TrainState, batch: dict, *, model: FCDenseNet, tx, loss_fn: Callable):
  """One SGD step on `batch` (the CONVENTIONS.md training batch): `(new state, metrics)`.

  `model`: the network (its `axis_name` names the data axis under `shard_map`, else None);
  `tx`: the optimizer; `loss_fn`: `make_loss_fn(config, model.axis_name)`. Metrics: `loss`,
  `grad_norm`, `skipped` (1 when the loss or gradients were not finite: then parameters,
  optimizer state and BN statistics are left unchanged and `nan_skips` is incremented) and
  `valid_fraction`.
  """
  b = batch["image_src"].shape[0]
  images = _images(batch)
  ps = batch["points_src"].astype(jnp.float32)
  pt = batch["points_tgt"].astype(jnp.float32)
  valid = batch["valid"].astype(jnp.float32)

  def objective(params):
    desc, new_vars = model.apply(
      {"params": params, "batch_stats": state.batch_stats},
      images,
      train=True,
      mutable=["batch_stats"],
    )
    return loss_fn(desc[:b], desc[b:], ps, pt, valid), new_vars["batch_stats"]

  (loss, new_bs), grads = jax.value_and_grad(objective, has_aux=True)(state.params)
  grad_norm = optax.tree.norm(grads)
  ok = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
  updates, new_opt = tx.update(grads, state.opt_state, state.params)
  new_params = optax.apply_updates(state.params, updates)
  new_state = TrainState(
    step=state.step + 1,
    params=_tree_select(ok, new_params, state.params),
    batch_stats=_tree_select(ok, new_bs, state.batch_stats),
    opt_state=_tree_select(ok, new_opt, state.opt_state),
    nan_skips=state.nan_skips + (1 - ok.astype(jnp.int32)),
  )
  n_valid, n_total = jnp.sum(valid), jnp.asarray(valid.size, jnp.float32)
  if model.axis_name is not None:
    n_valid, n_total = jax.lax.psum((n_valid, n_total), model.axis_name)
  metrics = {
    "loss": loss,
    "grad_norm": grad_norm,
    "skipped": 1 - ok.astype(jnp.int32),
    "valid_fraction": n_valid / n_total,
  }
  return new_state, metrics


def eval_step(
  variables, batch: dict, *, model: FCDenseNet, thresholds=metrics_lib.DEFAULT_PCK_THRESHOLDS
):
  """Heatmap arg-max PCK counts of a validation batch: `(correct (T,), count)`.

  For each valid correspondence, the source descriptor's heatmap over the target map is
  computed and its arg-max compared with the ground-truth target (the paper's Table 1
  protocol). Counts are `psum`-ed over `model.axis_name` when it is set.
  """
  b = batch["image_src"].shape[0]
  desc = model.apply(variables, _images(batch), train=False)
  heat = losses.poi_heatmaps(desc[:b], desc[b:], batch["points_src"].astype(jnp.float32))
  pred = metrics_lib.heatmap_argmax_points(heat)
  correct, count = metrics_lib.pck_counts(pred, batch["points_tgt"], batch["valid"], thresholds)
  if model.axis_name is not None:
    correct, count = jax.lax.psum((correct, count), model.axis_name)
  return correct, count


def evaluate(
  p_eval_step, state, val_batches, mesh, thresholds=metrics_lib.DEFAULT_PCK_THRESHOLDS
) -> dict:
  """PCK over an iterable of validation batches: `{"pck@5": ..., ...}`.

  `p_eval_step(variables, sharded batch)` is the jitted `eval_step`. Every process iterates
  the same global batches; each is padded (`valid` False) to a multiple of the device count,
  and with several processes each passes on only its own share of rows, so every pair is
  counted once.
  """
  total = np.zeros(len(thresholds))
  count = 0.0
  n_proc, pid = jax.process_count(), jax.process_index()
  for batch in val_batches:
    batch = parallel.pad_batch(batch, mesh.devices.size)
    if n_proc > 1:
      rows = len(next(iter(batch.values()))) // n_proc
      batch = {k: np.asarray(v)[pid * rows : (pid + 1) * rows] for k, v in batch.items()}
    c, n = p_eval_step(state.variables(), parallel.shard_batch(batch, mesh))
    total += np.asarray(c)
    count += float(n)
  return {
    f"pck@{t:g}": float(total[k] / count) if count else float("nan")
    for k, t in enumerate(thresholds)
  }


def make_steps(config, mesh):
  """`(p_train_step, p_eval_step)`: `train_step` and `eval_step` bound to `config`, jitted.

  `p_train_step(state, batch)` (state donated) and `p_eval_step(variables, batch)` take a
  replicated state and a batch sharded over `mesh` (`ddl_jax.parallel`). Each call builds
  and jits them afresh; `train_and_evaluate` calls it once.
  """
  axis = parallel.axis_name(mesh)
  model = make_model(config, axis_name=axis)
  step = functools.partial(
    train_step, model=model, tx=make_optimizer(config.optim), loss_fn=make_loss_fn(config, axis)
  )
  p_train_step = parallel.data_parallel(step, mesh, donate_state=True)
  p_eval_step = parallel.data_parallel(functools.partial(eval_step, model=model), mesh)
  return p_train_step, p_eval_step


# ----------------------------------------------------------------------------- the loop


def _data_state(it):
  st = it.get_state()
  return st if isinstance(st, dict) else {"bytes": list(st)}


def _set_data_state(it, st):
  it.set_state(bytes(st["bytes"]) if set(st) == {"bytes"} else st)


def _say(text: str) -> None:
  if jax.process_index() == 0:
    print(text, flush=True)


def _result(train, val, state) -> dict:
  return {
    "train": train,
    "val": val,
    "nan_skips": int(state.nan_skips),
    "step": int(state.step),
    "state": jax.device_get(state),
  }


def _already_complete(config, workdir: Path, step: int) -> dict:
  """The result of a run whose latest checkpoint is at (or past) `config.num_steps`."""
  abstract = jax.tree_util.tree_map(np.asarray, jax.device_get(create_train_state(config)))
  latest, _ = checkpoints.checkpoint_managers(workdir, int(config.keep_checkpoints))
  try:
    state, _ = checkpoints.restore_train_state(latest, step, abstract)
  finally:
    latest.close()
  train, val = last_metrics(workdir, step)
  shown = [f"{k}={v:.4g}" for k, v in train.items() if k in ("loss", "nan_skips")]
  shown += [f"val {k}={v:.3f}" for k, v in val.items()]
  _say(
    f"{workdir}: already complete (step {step}, num_steps {int(config.num_steps)}); "
    f"last metrics: {', '.join(shown) or 'none logged'}"
  )
  return _result(train, val, state)


def train_and_evaluate(config, workdir) -> dict:
  """Train `config.num_steps` steps in `workdir`, resuming from its latest checkpoint.

  Writes `checkpoints/` (last `keep_checkpoints`), `checkpoints_best/` (best
  validation PCK@5), `metrics.jsonl`, `tensorboard/` and `config.json`. Returns the
  final metrics dict (last training metrics, last validation PCK, nan_skips, step, state).
  A run resumed prints `resuming WORKDIR from step N (CHECKPOINT)`; one already at
  `num_steps` says so and returns its last logged metrics.
  """
  from tqdm import tqdm

  from ddl_jax.inputs import make_inputs

  parallel.maybe_initialize_distributed(config)
  validate_config(config)
  workdir = Path(workdir).absolute()
  num_steps = int(config.num_steps)
  saved = checkpoints.saved_steps(workdir / "checkpoints")
  if saved and saved[-1] >= num_steps:
    return _already_complete(config, workdir, saved[-1])
  inputs = make_inputs(config, workdir)  # bad data fails here, before the workdir is made
  workdir.mkdir(parents=True, exist_ok=True)
  mesh = parallel.make_mesh()
  schedule = _schedule(config.optim)
  state = create_train_state(config)
  latest, best = checkpoints.checkpoint_managers(workdir, int(config.keep_checkpoints))
  main = jax.process_index() == 0
  try:
    start = int(latest.latest_step() or 0)
    if start:
      abstract = jax.tree_util.tree_map(np.asarray, jax.device_get(state))
      state, data_state = checkpoints.restore_train_state(latest, start, abstract)
      _set_data_state(inputs.train_iter, data_state)
      _say(f"resuming {workdir} from step {start} ({workdir / 'checkpoints' / str(start)})")
    elif config.get("init_from"):
      state = init_from_model(state, str(config.init_from))
    if main:
      (workdir / "config.json").write_text(config.to_json_best_effort(indent=2))
    p_train_step, p_eval_step = make_steps(config, mesh)
    writer = MetricWriter(workdir, start, active=main)
    state = parallel.replicate(state, mesh)
    val_pck, last = {}, {}
    bar = tqdm(
      total=num_steps,
      initial=start,
      desc="train",
      unit="step",
      disable=not main or not config.get("progress", True),
    )
    t0, n0 = time.perf_counter(), start
    for step in range(start + 1, num_steps + 1):
      batch = next(inputs.train_iter)
      state, m = p_train_step(state, parallel.shard_batch(batch, mesh))
      if step % int(config.log_every) == 0 or step == num_steps:
        m = {k: float(v) for k, v in jax.device_get(m).items()}
        last = {"loss": m["loss"], "grad_norm": m["grad_norm"], "lr": float(schedule(step - 1))}
        last |= {k: m[k] for k in ("skipped", "valid_fraction")}
        last["nan_skips"] = float(state.nan_skips)
        rate = (step - n0) / max(time.perf_counter() - t0, 1e-9)
        t0, n0 = time.perf_counter(), step
        last["steps_per_s"] = rate
        writer.scalars(step, last, "train/")
        bar.set_postfix(loss=f"{last['loss']:.4f}", lr=f"{last['lr']:.2e}", sps=f"{rate:.2f}")
        if last["skipped"] and main:
          bar.write(
            f"step {step}: non-finite loss/gradients, update skipped "
            f"({int(last['nan_skips'])} so far)"
          )
      bar.update(1)
      if config.image_every and step % int(config.image_every) == 0 and main:
        from ddl_jax.viz import heatmap_figure

        scale = float(config.loss.get("hparams", {}).get("scale", 20.0))
        variables = jax.device_get(state.variables())
        fig = heatmap_figure(make_model(config), variables, batch, scale=scale)
        writer.image(step, "heatmaps", fig)
      do_eval = inputs.val_pairs is not None and (
        step % int(config.eval_every) == 0 or step == num_steps
      )
      if do_eval:
        val_batches = inputs.val_pairs.batches(int(config.data.val_batch_size))
        val_pck = evaluate(p_eval_step, state, val_batches, mesh)
        writer.scalars(step, val_pck, "val/")
        if main:
          bar.write(
            f"step {step}: validation " + ", ".join(f"{k}={v:.3f}" for k, v in val_pck.items())
          )
      if step % int(config.checkpoint_every) == 0 or step == num_steps:
        checkpoints.save_train_state(latest, step, state, _data_state(inputs.train_iter))
      if do_eval and np.isfinite(val_pck.get("pck@5", np.nan)):
        checkpoints.save_train_state(
          best, step, state, _data_state(inputs.train_iter), metrics=val_pck
        )
    bar.close()
    writer.close()
  finally:
    latest.wait_until_finished()
    best.wait_until_finished()
    latest.close()
    best.close()
  return _result(last, val_pck, state)
