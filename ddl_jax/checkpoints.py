"""Model I/O: every way a ddl_jax model is stored, and `load(spec)` for all of them.

Formats (the model formats carry `format_version` = `FORMAT_VERSION`):

* a **model directory** (`save_model` / `load_model`, `python -m ddl_jax.convert`):
  `variables/` (an Orbax checkpoint of `{'params', 'batch_stats'}`) and `model_config.json`;
* **`NAME.msgpack` + `NAME.json`** (`save_msgpack` / `load_msgpack`; the shipped model in
  `ddl_jax/pretrained/` is one): flax-serialised variables and the model config with
  provenance;
* a **training workdir** (`ddl_jax.train.train_and_evaluate`): `config.json`,
  `checkpoints/STEP` (the latest `keep_checkpoints`) and `checkpoints_best/STEP` (best
  validation PCK@5), Orbax checkpoints of the whole train state and the input position
  (`checkpoint_managers`, `save_train_state`, `restore_train_state`);
  `load_checkpoint_variables` reads a model from one without building a train state;
* an **adaptation workdir** (`ddl_jax.adapt`): `adapt.json` names its last finished round's
  training workdir (`adapted_model`);
* an **original PyTorch `.pt`** (`ddl_jax.torch_checkpoint.load_torch_checkpoint`).

`load(spec)` takes any of them (see there). Every unreadable input raises
`ddl_jax.errors.CheckpointError` naming the file or folder.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import jax
import ml_collections
import numpy as np

from ddl_jax.errors import CheckpointError
from ddl_jax.model import FCDenseNet, model_from_config, variable_shapes

FORMAT_VERSION = 1
MODEL_CONFIG = "model_config.json"  # a model directory's metadata file
_VARIABLES_DIR = "variables"
PRETRAINED_DIR = Path(__file__).resolve().parent / "pretrained"  # the shipped models' files
ADAPT_INDEX = "adapt.json"  # an adaptation workdir's index (`ddl_jax.adapt`)
SPECS = (
  "'pretrained', an original .pt checkpoint, NAME.msgpack (with NAME.json), a model directory, "
  "a training workdir or WORKDIR@STEP, an adaptation workdir"
)


def _reason(e: BaseException) -> str:
  return f"{type(e).__name__}: {str(e)[:300]}"


def _check_version(meta: dict, where) -> None:
  if meta.get("format_version") != FORMAT_VERSION:
    raise CheckpointError(
      f"{where}: unsupported format_version {meta.get('format_version')!r} "
      f"(this ddl_jax reads {FORMAT_VERSION})"
    )


def _model(config: dict, where) -> FCDenseNet:
  try:
    return model_from_config(config)
  except (TypeError, ValueError) as e:
    raise CheckpointError(f"{where}: not a readable model (bad model config: {e})") from e


def _variables_tree(variables) -> dict:
  """`{'params', 'batch_stats'}` as numpy arrays (host copies)."""
  tree = {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}
  return jax.tree_util.tree_map(np.asarray, jax.device_get(tree))


def _fit(model: FCDenseNet, tree, where) -> dict:
  """`tree`'s `params`/`batch_stats` checked against `model`'s variable names and shapes."""
  want = variable_shapes(model)
  out = {}
  for group in ("params", "batch_stats"):
    ref = jax.tree_util.tree_flatten_with_path(want[group])
    got = {
      jax.tree_util.keystr(k): v
      for k, v in jax.tree_util.tree_flatten_with_path(dict(tree).get(group, {}))[0]
    }
    names = [jax.tree_util.keystr(k) for k, _ in ref[0]]
    bad = [
      n for n, (_, s) in zip(names, ref[0]) if n not in got or np.shape(got[n]) != tuple(s.shape)
    ]
    extra = sorted(set(got) - set(names))
    if bad or extra:
      raise CheckpointError(
        f"{where}: the stored {group} do not fit its model config {model.config()}: "
        f"{len(bad)} missing or differently shaped (e.g. {group}{(bad or extra)[0]}), "
        f"{len(extra)} unexpected"
      )
    leaves = [np.asarray(got[n], s.dtype) for n, (_, s) in zip(names, ref[0])]
    out[group] = jax.tree_util.tree_unflatten(ref[1], leaves)
  return out


def _atomic_dir(out_dir: Path) -> Path:
  """A fresh temporary sibling of `out_dir` (renamed onto it when complete)."""
  out_dir.parent.mkdir(parents=True, exist_ok=True)
  return Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp", dir=out_dir.parent))


# ----------------------------------------------------------------------------- model directory


def require_empty_dir(out_dir) -> None:
  """FileExistsError unless `out_dir` is missing or an empty directory."""
  out_dir = Path(out_dir)
  if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
    raise FileExistsError(f"{out_dir} exists and is not an empty directory")


def save_model(out_dir, model: FCDenseNet, variables, extra: dict | None = None) -> Path:
  """Write `variables` as an Orbax checkpoint plus `model_config.json` into `out_dir`.

  Written to a temporary sibling and renamed, so a failure leaves no partial output.
  Refuses to overwrite an existing non-empty directory (FileExistsError). `extra`: more
  JSON metadata (e.g. the source file).
  """
  import orbax.checkpoint as ocp

  out_dir = Path(out_dir).absolute()
  require_empty_dir(out_dir)
  tmp = _atomic_dir(out_dir)
  try:
    with ocp.StandardCheckpointer() as ckptr:
      ckptr.save(tmp / _VARIABLES_DIR, _variables_tree(variables))
      ckptr.wait_until_finished()
    meta = {"format_version": FORMAT_VERSION, "model": model.config(), **(extra or {})}
    (tmp / MODEL_CONFIG).write_text(json.dumps(meta, indent=2))
    if out_dir.exists():
      out_dir.rmdir()
    os.replace(tmp, out_dir)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  return out_dir


def load_model(ckpt_dir) -> tuple[FCDenseNet, dict]:
  """`(model, variables)` from a directory written by `save_model` (or `python -m ddl_jax.convert`)."""
  import orbax.checkpoint as ocp

  ckpt_dir = Path(ckpt_dir).absolute()
  cfg_file = ckpt_dir / MODEL_CONFIG
  if not cfg_file.is_file():
    raise CheckpointError(f"{ckpt_dir}: no {MODEL_CONFIG}: not a ddl_jax model directory")
  try:
    meta = json.loads(cfg_file.read_text())
  except (OSError, ValueError) as e:
    raise CheckpointError(f"{cfg_file}: not a readable model config ({_reason(e)})") from e
  _check_version(meta, ckpt_dir)
  model = _model(meta.get("model", {}), cfg_file)
  target = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), variable_shapes(model))
  try:
    with ocp.StandardCheckpointer() as ckptr:
      tree = ckptr.restore(ckpt_dir / _VARIABLES_DIR, target)
  except Exception as e:
    raise CheckpointError(
      f"{ckpt_dir / _VARIABLES_DIR}: not a readable model (cannot restore the variables of "
      f"{meta['model']}: {_reason(e)})"
    ) from e
  return model, jax.tree_util.tree_map(np.asarray, dict(tree))


# ----------------------------------------------------------------------------- NAME.msgpack


def save_msgpack(path, model: FCDenseNet, variables, meta: dict | None = None) -> Path:
  """Write `NAME.msgpack` (flax-serialised variables) and `NAME.json` (model config + `meta`).

  `path` is the `.msgpack` file; both files are written to temporary names first, so a
  failure leaves neither half-written. Returns `path`.
  """
  from flax import serialization

  path = Path(path)
  if path.suffix != ".msgpack":
    raise ValueError(f"{path}: the model file must end in .msgpack")
  path.parent.mkdir(parents=True, exist_ok=True)
  info = {"format_version": FORMAT_VERSION, "model": model.config(), **(meta or {})}
  parts = [
    (path, serialization.to_bytes(_variables_tree(variables))),
    (path.with_suffix(".json"), json.dumps(info, indent=2).encode()),
  ]
  tmps = []
  try:
    for f, data in parts:
      fd, tmp = tempfile.mkstemp(prefix=f".{f.name}.", dir=f.parent)
      tmps.append(tmp)
      with os.fdopen(fd, "wb") as out:
        out.write(data)
    for (f, _), tmp in zip(parts, tmps):
      os.replace(tmp, f)
  finally:
    for tmp in tmps:
      if os.path.exists(tmp):
        os.unlink(tmp)
  return path


def msgpack_info(path) -> dict:
  """The metadata (`NAME.json`: model config, provenance) of `NAME.msgpack`."""
  path = Path(path)
  f = path.with_suffix(".json")
  if not f.is_file():
    raise CheckpointError(f"{path}: {f} not found (a NAME.msgpack model needs its NAME.json)")
  try:
    return json.loads(f.read_text())
  except (OSError, ValueError) as e:
    raise CheckpointError(f"{f}: not a readable model description ({_reason(e)})") from e


def load_msgpack(path) -> tuple[FCDenseNet, dict]:
  """`(model, variables)` from `NAME.msgpack` and its `NAME.json` (as `save_msgpack` writes)."""
  from flax import serialization

  path = Path(path)
  if not path.is_file():
    raise CheckpointError(f"{path}: no such model file")
  meta = msgpack_info(path)
  _check_version(meta, path.with_suffix(".json"))
  model = _model(meta.get("model", {}), path.with_suffix(".json"))
  try:
    tree = serialization.msgpack_restore(path.read_bytes())
  except Exception as e:  # truncated or corrupt: msgpack's "Unpack failed: incomplete input"
    raise CheckpointError(f"{path}: not a readable model file ({_reason(e)})") from e
  if not isinstance(tree, dict):
    raise CheckpointError(f"{path}: not a readable model file (no variables inside)")
  return model, _fit(model, tree, path)


# ----------------------------------------------------------------------------- training workdirs


def checkpoint_managers(workdir, keep: int):
  """`(latest, best)` Orbax managers of a training workdir.

  `latest` keeps the last `keep` steps in `checkpoints/`; `best` keeps the one step of
  highest validation `pck@5` in `checkpoints_best/`. Close both when done.
  """
  import orbax.checkpoint as ocp

  workdir = Path(workdir)
  # two managers save at the same steps: on several hosts their barriers need distinct names
  opts = ocp.CheckpointManagerOptions(
    max_to_keep=int(keep),
    create=True,
    multiprocessing_options=ocp.options.MultiprocessingOptions(barrier_sync_key_prefix="latest"),
  )
  best_opts = ocp.CheckpointManagerOptions(
    max_to_keep=1,
    best_fn=lambda m: m["pck@5"],
    best_mode="max",
    create=True,
    multiprocessing_options=ocp.options.MultiprocessingOptions(barrier_sync_key_prefix="best"),
  )
  latest = ocp.CheckpointManager(workdir / "checkpoints", options=opts)
  best = ocp.CheckpointManager(workdir / "checkpoints_best", options=best_opts)
  return latest, best


def save_train_state(manager, step: int, state, data_state: dict, metrics: dict | None = None):
  """Save the train state (a pytree) and the input iterator's state (JSON) at `step`."""
  import orbax.checkpoint as ocp

  args = ocp.args.Composite(
    state=ocp.args.StandardSave(jax.device_get(state)), data=ocp.args.JsonSave(data_state)
  )
  manager.save(int(step), args=args, metrics=metrics, force=True)


def restore_train_state(manager, step: int, abstract_state=None):
  """`(state, data_state)` saved at `step`; `state` has `abstract_state`'s structure.

  Without `abstract_state` the tree is restored as it was saved (nested dicts and lists of
  numpy arrays). CheckpointError naming the step's folder when it cannot be read.
  """
  import orbax.checkpoint as ocp

  try:
    out = manager.restore(
      int(step),
      args=ocp.args.Composite(
        state=ocp.args.StandardRestore(abstract_state), data=ocp.args.JsonRestore()
      ),
    )
  except Exception as e:
    where = Path(str(manager.directory)) / str(int(step))
    raise CheckpointError(f"{where}: not a readable training checkpoint ({_reason(e)})") from e
  return out["state"], out["data"]


def saved_steps(ckdir) -> list[int]:
  """The steps saved in an Orbax checkpoint folder (e.g. `WORKDIR/checkpoints`), ascending."""
  ckdir = Path(ckdir)
  if not ckdir.is_dir():
    return []
  return sorted(int(p.name) for p in ckdir.iterdir() if p.name.isdigit() and p.is_dir())


def load_checkpoint_variables(path, step: int | None = None, best: bool = False):
  """`(model, variables)` from a training workdir, without building a train state.

  `path`: the workdir (with `config.json`) or one of its `checkpoints*/` folders. The latest
  step, or with `best` the best one (the latest when no best was saved), or `step` (looked
  up in `checkpoints/`, then `checkpoints_best/`).
  """
  import orbax.checkpoint as ocp

  path = Path(path).absolute()
  workdir = path if (path / "config.json").is_file() else path.parent
  cfg_file = workdir / "config.json"
  if not cfg_file.is_file():
    raise CheckpointError(
      f"{path}: not a model: no {MODEL_CONFIG} (model directory) or config.json (training "
      f"workdir); a model is {SPECS}"
    )
  try:
    cfg = ml_collections.ConfigDict(json.loads(cfg_file.read_text()))
    model_cfg = {k: v for k, v in dict(cfg.model).items() if k not in ("conv_impl", "precision")}
  except (OSError, ValueError, AttributeError) as e:
    raise CheckpointError(f"{cfg_file}: not a readable training config ({_reason(e)})") from e
  model = _model(model_cfg, cfg_file)
  if path.name.startswith("checkpoints"):
    dirs = [path]
  else:
    dirs = [workdir / "checkpoints", workdir / "checkpoints_best"]
    if best and step is None:
      dirs.reverse()
  if step is None:
    ckdir = next((d for d in dirs if saved_steps(d)), None)
    if ckdir is None:
      raise CheckpointError(f"{workdir}: no checkpoint in {', '.join(d.name for d in dirs)}")
    step = saved_steps(ckdir)[-1]
  else:
    ckdir = next((d for d in dirs if int(step) in saved_steps(d)), None)
    if ckdir is None:
      have = sorted({s for d in dirs for s in saved_steps(d)})
      raise CheckpointError(f"{workdir}: no checkpoint of step {step} (steps: {have})")
  with ocp.CheckpointManager(ckdir, options=ocp.CheckpointManagerOptions(read_only=True)) as mgr:
    tree, _ = restore_train_state(mgr, step)
  if not isinstance(tree, dict):
    raise CheckpointError(f"{ckdir / str(step)}: not a readable training checkpoint")
  return model, _fit(model, tree, ckdir / str(step))


def adapted_model(workdir) -> Path:
  """The training workdir of an adaptation workdir's last finished round (its `adapt.json`)."""
  index = Path(workdir) / ADAPT_INDEX
  try:
    meta = json.loads(index.read_text())
  except (OSError, ValueError) as e:
    raise CheckpointError(f"{index}: not a readable adaptation index ({_reason(e)})") from e
  _check_version(meta, index)
  if not meta.get("model"):
    raise CheckpointError(f"{workdir}: no adaptation round has finished yet")
  return Path(workdir) / meta["model"]


# ----------------------------------------------------------------------------- any spec


def load(spec) -> tuple[FCDenseNet, dict]:
  """`(model, variables)` from any model spec:

  * `"pretrained"`: the shipped model (`ddl_jax/pretrained/default.msgpack`);
  * an original PyTorch checkpoint file (`.pt`, any name that is not `.msgpack`);
  * `NAME.msgpack` (with its `NAME.json` next to it);
  * a model directory (with `model_config.json`);
  * a training workdir: its best checkpoint (by validation PCK@5), else its latest;
  * `WORKDIR@STEP`: that step of a training workdir;
  * an adaptation workdir (`adapt.json`): its last finished round's model, as a workdir.

  CheckpointError naming the spec when it is none of these or cannot be read.
  """
  spec = str(spec)
  step = None
  head, _, tail = spec.rpartition("@")
  if head and tail.isdigit():  # WORKDIR@STEP
    spec, step = head, int(tail)
  if spec == "pretrained" and step is None:
    return load_msgpack(PRETRAINED_DIR / "default.msgpack")
  p = Path(spec).expanduser()
  if not p.exists():
    raise CheckpointError(f"model {spec!r}: no such file or directory (use {SPECS})")
  if p.is_file() and step is not None:
    raise CheckpointError(f"model {spec}@{step}: @STEP applies to a training workdir only")
  if p.is_file() and p.suffix == ".msgpack":
    return load_msgpack(p)
  if p.is_file():
    from ddl_jax.torch_checkpoint import load_torch_checkpoint

    return load_torch_checkpoint(p)
  if (p / MODEL_CONFIG).is_file() and step is None:
    return load_model(p)
  if (p / ADAPT_INDEX).is_file():
    p = adapted_model(p)
  if step is not None:
    return load_checkpoint_variables(p, step=step)
  return load_checkpoint_variables(p, best=True)
