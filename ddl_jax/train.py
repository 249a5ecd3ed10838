"""Training: data-parallel jitted steps over all devices, Orbax checkpoints, validation PCK.

Entry point: `train_and_evaluate(config, workdir)` (called by the top-level `train.py`).
Library pieces, usable on their own:

* `create_train_state(config, model)`
* `make_train_step(config, mesh) -> train_step(state, batch) -> (state, metrics)`
  (one jitted program, state donated, batch sharded on the mesh axis `data`)
* `make_eval_step(config, mesh) -> eval_step(state, batch) -> (pck counts, count)`

Data parallelism is written with `jax.shard_map` over a 1-D `Mesh(('data',))`:
parameters replicated, the batch sharded, BatchNorm statistics synchronised with
`axis_name='data'`, and the loss reduced over the *global* batch (numerator and
denominator `psum`-ed). On a single device the same function runs under plain `jit`
(no collectives). Its gradient is then the global-batch gradient: under
`shard_map` (default `check_vma=True`) the gradient of replicated parameters is
already summed over devices, so no `pmean(grads)` is applied (that would scale it
by the number of devices).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any

import flax
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from ddl_jax import losses as losses_lib
from ddl_jax import metrics as metrics_lib
from ddl_jax.checkpoints import (
  checkpoint_managers,
  load_checkpoint_variables,  # noqa: F401  (moved to ddl_jax.checkpoints)
  restore_train_state,
  save_train_state,
)
from ddl_jax.errors import ConfigError
from ddl_jax.model import FCDenseNet, init_variables, model_from_config, preprocess

AXIS = "data"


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
    cycle_pos = jnp.mod(step.astype(jnp.float32) / half_cycle_steps, 2.0)
    frac = 1.0 - jnp.abs(cycle_pos - 1.0)  # 0 at the cycle ends, 1 in the middle
    return lr_min + (lr_max - lr_min) * frac

  return schedule


def make_optimizer(optim: ml_collections.ConfigDict) -> optax.GradientTransformation:
  """SGD with momentum, a triangular cyclic learning rate and global-norm clipping."""
  schedule = cyclic_lr(optim.lr_min, optim.lr_max, optim.half_cycle_steps)
  chain = []
  if optim.grad_clip_norm:
    chain.append(optax.clip_by_global_norm(optim.grad_clip_norm))
  if optim.get("weight_decay", 0.0):
    chain.append(optax.add_decayed_weights(optim.weight_decay))
  chain.append(optax.sgd(schedule, momentum=optim.momentum or None))
  return optax.chain(*chain)


def make_model(config, axis_name: str | None = None) -> FCDenseNet:
  kw = dict(config.model)
  return dataclasses.replace(model_from_config(kw), axis_name=axis_name)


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

  spec: anything `ddl_jax.load` accepts ("pretrained", an original
  `.pt`, a converted model dir, a training workdir[@STEP]). The step and the optimizer
  state stay fresh (a new optimizer's state does not depend on the parameter values).
  ConfigError naming `spec` when its variables do not fit `config.model`.
  """
  from ddl_jax.checkpoints import load

  _, variables = load(spec)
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


def make_mesh(devices=None) -> Mesh:
  """1-D mesh over all devices (all hosts) with axis name `data`."""
  devices = np.asarray(devices if devices is not None else jax.devices())
  return Mesh(devices.reshape(-1), (AXIS,))


def _tree_select(ok, new, old):
  return jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, old)


def _step_key(config, mesh: Mesh, kind: str):
  sub = {
    k: config[k].to_dict() if hasattr(config[k], "to_dict") else config[k]
    for k in ("model", "loss", "optim")
  }
  return kind, json.dumps(sub, sort_keys=True, default=str), tuple(d.id for d in mesh.devices.flat)


_STEP_CACHE: dict = {}


def make_train_step(config, mesh: Mesh):
  """Build (or reuse, for the same model/loss/optim config and mesh) the jitted step.

  Build the jitted, donated `train_step(state, batch) -> (state, metrics)`.

  `batch` is the CONVENTIONS.md training batch with the global batch size, sharded
  (or shardable) along its first axis over `mesh`. Metrics: `loss`, `grad_norm`, `lr`,
  `skipped` (1 when the loss or gradients were not finite: then parameters, optimizer
  state and BN statistics are left unchanged and `nan_skips` is incremented) and
  `valid_fraction`.
  """
  single = mesh.devices.size == 1  # plain jit: same math, no collectives
  axis = None if single else AXIS
  model = make_model(config, axis_name=axis)
  loss_core = losses_lib.LOSSES[config.loss.name].core
  hyper = dict(config.loss.get("hparams", {}))
  tx = make_optimizer(config.optim)
  schedule = cyclic_lr(config.optim.lr_min, config.optim.lr_max, config.optim.half_cycle_steps)

  def per_shard(state: TrainState, batch):
    b = batch["image_src"].shape[0]
    images = preprocess(jnp.concatenate([batch["image_src"], batch["image_tgt"]], 0))
    ps = batch["points_src"].astype(jnp.float32)
    pt = batch["points_tgt"].astype(jnp.float32)
    valid = batch["valid"].astype(jnp.float32)

    def loss_fn(params):
      desc, new_vars = model.apply(
        {"params": params, "batch_stats": state.batch_stats},
        images,
        train=True,
        mutable=["batch_stats"],
      )
      ds, dt = desc[:b], desc[b:]
      loss = 0.5 * (
        loss_core(ds, dt, ps, pt, valid, axis_name=axis, **hyper)
        + loss_core(dt, ds, pt, ps, valid, axis_name=axis, **hyper)
      )
      return loss, new_vars["batch_stats"]

    (loss, new_bs), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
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
    if axis is not None:
      n_valid, n_total = jax.lax.psum((n_valid, n_total), axis)
    metrics = {
      "loss": loss,
      "grad_norm": grad_norm,
      "lr": schedule(state.step),
      "skipped": 1 - ok.astype(jnp.int32),
      "valid_fraction": n_valid / n_total,
    }
    return new_state, metrics

  key = _step_key(config, mesh, "train")
  if key not in _STEP_CACHE:
    fn = (
      per_shard
      if single
      else jax.shard_map(per_shard, mesh=mesh, in_specs=(P(), P(AXIS)), out_specs=(P(), P()))
    )
    _STEP_CACHE[key] = jax.jit(fn, donate_argnums=(0,))
  return _STEP_CACHE[key]


def make_eval_step(config, mesh: Mesh, thresholds=metrics_lib.DEFAULT_PCK_THRESHOLDS):
  """Jitted `eval_step(state, batch) -> (correct (T,), count)` of heatmap arg-max PCK.

  For each valid correspondence, the source descriptor's heatmap over the target map
  is computed and its arg-max compared with the ground-truth target (the paper's
  Table 1 protocol). Counts are `psum`-ed over devices.
  """
  model = make_model(config)

  def per_shard(variables, batch):
    b = batch["image_src"].shape[0]
    images = preprocess(jnp.concatenate([batch["image_src"], batch["image_tgt"]], 0))
    desc = model.apply(variables, images, train=False)
    heat = losses_lib._heatmaps(desc[:b], desc[b:], batch["points_src"].astype(jnp.float32))
    pred = metrics_lib.heatmap_argmax_points(heat)
    correct, count = metrics_lib.pck_counts(pred, batch["points_tgt"], batch["valid"], thresholds)
    return jax.lax.psum(correct, AXIS), jax.lax.psum(count, AXIS)

  key = _step_key(config, mesh, "eval")
  if key not in _STEP_CACHE:
    sharded = jax.shard_map(per_shard, mesh=mesh, in_specs=(P(), P(AXIS)), out_specs=(P(), P()))
    _STEP_CACHE[key] = jax.jit(sharded)
  jitted = _STEP_CACHE[key]
  return lambda state, batch: jitted(state.variables(), batch)


def replicate(tree, mesh: Mesh):
  """Place a pytree (e.g. the train state) replicated on every device of `mesh`.

  Always pass the state through this before the first step: the step's outputs are
  replicated `NamedSharding`s, and an input placed differently would make the second
  call compile the step again.
  """
  return jax.device_put(jax.tree_util.tree_map(jnp.asarray, tree), NamedSharding(mesh, P()))


def shard_batch(batch: dict, mesh: Mesh) -> dict:
  """Host-local numpy batch -> global arrays sharded along axis 0 over `mesh`."""
  sharding = NamedSharding(mesh, P(AXIS))
  if jax.process_count() == 1:
    return {k: jax.device_put(np.asarray(v), sharding) for k, v in batch.items()}
  return {
    k: jax.make_array_from_process_local_data(sharding, np.asarray(v)) for k, v in batch.items()
  }


def evaluate(eval_step, state, val_batches, mesh, thresholds=metrics_lib.DEFAULT_PCK_THRESHOLDS):
  """PCK over an iterable of validation batches: `{"pck@5": ..., ...}`.

  Every process iterates the same global batches (`(B, ...)` each); with several processes
  each passes on only its own `B / process_count` rows, so every pair is counted once.
  """
  total = np.zeros(len(thresholds))
  count = 0.0
  n_proc, pid = jax.process_count(), jax.process_index()
  for batch in val_batches:
    if n_proc > 1:
      rows = len(next(iter(batch.values()))) // n_proc
      batch = {k: np.asarray(v)[pid * rows : (pid + 1) * rows] for k, v in batch.items()}
    c, n = eval_step(state, shard_batch(batch, mesh))
    total += np.asarray(c)
    count += float(n)
  return {
    f"pck@{t:g}": float(total[k] / count) if count else float("nan")
    for k, t in enumerate(thresholds)
  }


# ----------------------------------------------------------------------------- config checks


def validate_config(config, workdir=None) -> None:
  """Fail fast (before any compile or data loading) with a message naming the bad key."""

  def need(cond, key, msg):
    if not cond:
      raise ConfigError(f"config.{key}: {msg}")

  need(
    config.loss.name in losses_lib.LOSSES,
    "loss.name",
    f"unknown loss {config.loss.name!r}; choose one of {sorted(losses_lib.LOSSES)}",
  )
  m = config.model
  need(
    len(m.down_blocks) == len(m.up_blocks) and len(m.down_blocks) > 0,
    "model.up_blocks",
    f"needs as many up blocks as down blocks, got {tuple(m.down_blocks)} / {tuple(m.up_blocks)}",
  )
  stride = 2 ** len(m.down_blocks)
  d = config.data
  for key in ("image_height", "image_width"):
    v = d.get(key)
    if v:
      need(
        int(v) % stride == 0,
        f"data.{key}",
        f"{v} is not divisible by the network stride {stride} (2**len(model.down_blocks)); "
        f"nearest valid: {max(stride, round(int(v) / stride) * stride)}",
      )
  if d.source == "synthetic":
    for key in ("height", "width"):
      v = int(d.synthetic[key])
      need(
        v % stride == 0,
        f"data.synthetic.{key}",
        f"{v} is not divisible by the network stride {stride}",
      )
  need(
    d.source in ("synthetic", "sequences", "tfds"),
    "data.source",
    f"unknown source {d.source!r}; choose synthetic, sequences or tfds",
  )
  if d.source == "sequences":
    dirs = [t.strip() for t in str(d.get("train_dirs", "")).split(",") if t.strip()]
    need(dirs, "data.train_dirs", "no training sequence folder given")
    for t in dirs + [t.strip() for t in str(d.get("val_dirs", "")).split(",") if t.strip()]:
      need(Path(t).expanduser().is_dir(), "data.train_dirs/val_dirs", f"{t}: no such directory")
  if d.source == "tfds":
    need(
      d.get("tfds_data_dir") and Path(d.tfds_data_dir).is_dir(),
      "data.tfds_data_dir",
      f"{d.get('tfds_data_dir')!r}: no such directory",
    )
  if d.get("homography_prob"):
    need(
      Path(str(d.get("homography_photos", ""))).is_dir(),
      "data.homography_photos",
      f"{d.get('homography_photos')!r}: no such directory",
    )
  n_dev = jax.device_count()
  need(
    int(d.batch_size) >= 1 and int(d.batch_size) % n_dev == 0,
    "data.batch_size",
    f"{d.batch_size} must be a positive multiple of the {n_dev} devices",
  )
  need(
    int(d.val_batch_size) % n_dev == 0,
    "data.val_batch_size",
    f"{d.val_batch_size} must be a multiple of the {n_dev} devices",
  )
  need(int(d.sampling_size) >= 1, "data.sampling_size", "must be >= 1")
  need(
    float(d.get("rim_band", 0.0)) >= 0,
    "data.rim_band",
    f"must be >= 0 (px), got {d.get('rim_band')}",
  )
  need(
    float(d.get("rim_weight", 1.0)) > 0,
    "data.rim_weight",
    f"must be > 0, got {d.get('rim_weight')}",
  )
  need(
    0 <= float(d.get("zoom_prob", 0.0)) <= 1,
    "data.zoom_prob",
    f"must be in [0, 1], got {d.get('zoom_prob')}",
  )
  need(
    float(d.get("zoom_max", 1.0)) >= 1, "data.zoom_max", f"must be >= 1, got {d.get('zoom_max')}"
  )
  o = config.optim
  need(
    0 < o.lr_min <= o.lr_max,
    "optim.lr_min",
    f"need 0 < lr_min <= lr_max, got {o.lr_min}, {o.lr_max}",
  )
  need(int(o.half_cycle_steps) >= 1, "optim.half_cycle_steps", "must be >= 1")
  need(int(config.num_steps) >= 1, "num_steps", "must be >= 1")


# ----------------------------------------------------------------------------- logging


def _summary_writer_class():
  """tensorboardX's SummaryWriter, imported without PyTorch.

  tensorboardX imports torch whenever it is installed (only for type hints of its
  torch-tensor inputs; we log numpy values), which costs seconds at start-up. Unless
  torch is already loaded, its import is blocked while tensorboardX loads, then unblocked.
  """
  import sys

  if "tensorboardX" in sys.modules or "torch" in sys.modules:
    from tensorboardX import SummaryWriter

    return SummaryWriter
  sys.modules["torch"] = None  # `import torch` raises ImportError meanwhile
  try:
    from tensorboardX import SummaryWriter
  finally:
    if sys.modules.get("torch", 0) is None:
      del sys.modules["torch"]
  return SummaryWriter


class Writer:
  """TensorBoard (tensorboardX, no TensorFlow) + JSON lines; a no-op except on process 0."""

  def __init__(self, workdir: Path, resume_step: int):
    self.active = jax.process_index() == 0
    self.jsonl = workdir / "metrics.jsonl"
    self.tb = None
    if not self.active:
      return
    if self.jsonl.exists():  # drop lines from after the checkpoint we resume from
      keep = [
        l
        for l in self.jsonl.read_text().splitlines()
        if l.strip() and json.loads(l).get("step", 0) <= resume_step
      ]
      self.jsonl.write_text("".join(k + "\n" for k in keep))
    self.tb = _summary_writer_class()(str(workdir / "tensorboard"), purge_step=resume_step + 1)

  def scalars(self, step: int, values: dict, prefix: str = ""):
    if not self.active:
      return
    with self.jsonl.open("a") as f:
      f.write(
        json.dumps({"step": int(step), **{prefix + k: float(v) for k, v in values.items()}}) + "\n"
      )
    for k, v in values.items():
      self.tb.add_scalar(prefix + k, float(v), int(step))

  def image(self, step: int, tag: str, image_rgb: np.ndarray):
    if self.active:
      self.tb.add_image(tag, image_rgb, int(step), dataformats="HWC")

  def close(self):
    if self.tb is not None:
      self.tb.close()


def heatmap_figure(config, state, batch, rows: int = 2) -> np.ndarray:
  """Paper Fig. 3 style panel (source, target, heatmap) for the first valid correspondences."""
  from ddl_jax import viz

  model = make_model(config)
  b = min(rows, batch["image_src"].shape[0])
  imgs = np.concatenate([batch["image_src"][:b], batch["image_tgt"][:b]])
  desc = jax.jit(lambda v, x: model.apply(v, x, train=False))(
    jax.device_get(state.variables()), preprocess(imgs)
  )
  out = []
  for r in range(b):
    s = int(np.argmax(batch["valid"][r])) if batch["valid"][r].any() else 0
    ps, pt = batch["points_src"][r, s], batch["points_tgt"][r, s]
    heat = np.asarray(
      losses_lib._heatmaps(
        desc[r : r + 1], desc[b + r : b + r + 1], jnp.asarray(ps[None, None], jnp.float32)
      )
    )[0, 0]
    out.append(
      viz.heatmap_panel(
        batch["image_src"][r],
        batch["image_tgt"][r],
        ps,
        pt,
        heat,
        scale=float(config.loss.get("hparams", {}).get("scale", 20.0)),
      )
    )
  return np.concatenate(out, axis=0)


# ----------------------------------------------------------------------------- checkpoints


def _data_state(it):
  st = it.get_state()
  return st if isinstance(st, dict) else {"bytes": list(st)}


def _set_data_state(it, st):
  it.set_state(bytes(st["bytes"]) if set(st) == {"bytes"} else st)


_CLUSTER_ENV = (
  "JAX_COORDINATOR_ADDRESS",
  "COORDINATOR_ADDRESS",
  "SLURM_JOB_NUM_NODES",
  "OMPI_COMM_WORLD_SIZE",
  "TPU_WORKER_HOSTNAMES",
)


def maybe_initialize_distributed(config) -> bool:
  """`jax.distributed.initialize()` when configured or when a cluster environment says so.

  `config.distributed`: "auto" (initialise when `config.coordinator_address` is set or the
  environment names a cluster: SLURM with more than one node, Open MPI, TPU pods,
  `JAX_COORDINATOR_ADDRESS`), true, or false. `config.coordinator_address` ("host:port"),
  `config.num_processes` (0: from the environment) and `config.process_id` (-1: from the
  environment) are passed on to JAX, for clusters it cannot detect. Must run before anything
  else touches JAX's devices. Returns whether JAX runs distributed after the call.
  """
  want = str(config.get("distributed", "auto")).strip().lower()
  if want not in ("auto", "true", "false"):
    raise ConfigError(f"config.distributed: {config.get('distributed')!r}; use auto, true or false")
  addr = str(config.get("coordinator_address", "") or "") or None
  nproc = int(config.get("num_processes", 0) or 0) or None
  pid = int(config.get("process_id", -1))
  pid = pid if pid >= 0 else None
  if jax.distributed.is_initialized():
    return True
  if want == "false":
    return False
  if want == "auto":
    env = [k for k in _CLUSTER_ENV if k in os.environ]
    if os.environ.get("SLURM_JOB_NUM_NODES") == "1":  # one SLURM node: an ordinary process
      env.remove("SLURM_JOB_NUM_NODES")
    if not (env or addr):
      return False
  try:
    jax.distributed.initialize(coordinator_address=addr, num_processes=nproc, process_id=pid)
  except (ValueError, TypeError) as e:
    raise ConfigError(
      f"config.distributed={want}: jax.distributed.initialize() could not work out the cluster "
      f"({e}); where JAX does not detect it (SLURM, Open MPI, TPU pods), set "
      "config.coordinator_address=HOST:PORT, config.num_processes and config.process_id"
    ) from e
  return True


# ----------------------------------------------------------------------------- the loop


def train_and_evaluate(config, workdir) -> dict:
  """Train `config.num_steps` steps in `workdir`, resuming from its latest checkpoint.

  Writes `checkpoints/` (last `keep_checkpoints`), `checkpoints_best/` (best
  validation PCK@5), `metrics.jsonl`, `tensorboard/` and `config.json`. Returns the
  final metrics dict (last training metrics, last validation PCK, nan_skips, params).
  """
  from tqdm import tqdm

  from ddl_jax.inputs import make_inputs

  maybe_initialize_distributed(config)
  validate_config(config, workdir)
  workdir = Path(workdir).absolute()
  inputs = make_inputs(config, workdir)  # bad data fails here, before the workdir is made
  workdir.mkdir(parents=True, exist_ok=True)
  mesh = make_mesh()
  state = create_train_state(config)
  latest, best = checkpoint_managers(workdir, int(config.keep_checkpoints))
  start = 0
  try:
    if latest.latest_step() is None and config.get("init_from"):
      state = init_from_model(state, str(config.init_from))
    if latest.latest_step() is not None:
      start = int(latest.latest_step())
      abstract = jax.tree_util.tree_map(np.asarray, jax.device_get(state))
      state, data_state = restore_train_state(latest, start, abstract)
      _set_data_state(inputs.train_iter, data_state)
    if jax.process_index() == 0:
      (workdir / "config.json").write_text(config.to_json_best_effort(indent=2))
    train_step = make_train_step(config, mesh)
    eval_step = make_eval_step(config, mesh)
    writer = Writer(workdir, start)
    state = replicate(state, mesh)
    val_pck, last = {}, {}
    bar = tqdm(
      total=int(config.num_steps),
      initial=start,
      desc="train",
      unit="step",
      disable=jax.process_index() != 0 or not config.get("progress", True),
    )
    t0, n0 = time.perf_counter(), start
    for step in range(start + 1, int(config.num_steps) + 1):
      batch = next(inputs.train_iter)
      state, m = train_step(state, shard_batch(batch, mesh))
      if step % int(config.log_every) == 0 or step == int(config.num_steps):
        last = {k: float(v) for k, v in jax.device_get(m).items()}
        last["nan_skips"] = float(state.nan_skips)
        rate = (step - n0) / max(time.perf_counter() - t0, 1e-9)
        t0, n0 = time.perf_counter(), step
        last["steps_per_s"] = rate
        writer.scalars(step, last, "train/")
        bar.set_postfix(loss=f"{last['loss']:.4f}", lr=f"{last['lr']:.2e}", sps=f"{rate:.2f}")
        if last["skipped"] and jax.process_index() == 0:
          bar.write(
            f"step {step}: non-finite loss/gradients, update skipped "
            f"({int(last['nan_skips'])} so far)"
          )
      bar.update(1)
      if config.image_every and step % int(config.image_every) == 0 and jax.process_index() == 0:
        writer.image(step, "heatmaps", heatmap_figure(config, state, batch))
      do_eval = inputs.val_pairs is not None and (
        step % int(config.eval_every) == 0 or step == int(config.num_steps)
      )
      if do_eval:
        val_pck = evaluate(
          eval_step, state, inputs.val_pairs.batches(int(config.data.val_batch_size)), mesh
        )
        writer.scalars(step, val_pck, "val/")
        if jax.process_index() == 0:
          bar.write(
            f"step {step}: validation " + ", ".join(f"{k}={v:.3f}" for k, v in val_pck.items())
          )
      if step % int(config.checkpoint_every) == 0 or step == int(config.num_steps):
        save_train_state(latest, step, state, _data_state(inputs.train_iter))
      if do_eval and np.isfinite(val_pck.get("pck@5", np.nan)):
        save_train_state(best, step, state, _data_state(inputs.train_iter), metrics=val_pck)
    bar.close()
    writer.close()
  finally:
    latest.wait_until_finished()
    best.wait_until_finished()
    latest.close()
    best.close()
  return {
    "train": last,
    "val": val_pck,
    "nan_skips": int(state.nan_skips),
    "step": int(state.step),
    "state": jax.device_get(state),
  }
