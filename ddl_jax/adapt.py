r"""Self-supervised adaptation to frames-only videos: reconstruct, keep the reliable part, fine-tune.

    python train.py --config=configs/adapt.py --workdir=W \
        --config.adapt.sequences=DIR1,DIR2 --config.adapt.rounds=2

Each sequence folder holds `images/` (numbered frames) and an optional `mask.png`; nothing
else in it is read (no reconstruction, no ground truth). Round k, from the current model
(round 0: `config.init_from`, or a fresh network when it is empty):

1. `reconstruct`: dense SfM of every sequence (`ddl_jax.sfm.run_sfm`, the named conf
   `adapt.sfm`, intrinsics estimated) -> `W/round_k/sfm/<seq>/`;
2. `ground_truth`: its reliable points (`ddl_jax.data.reliable`) as COLMAP sequences ->
   `W/round_k/data/{train,val}/<seq>/` and `W/round_k/data/summary.json`;
3. `finetune`: the training path on them (`ddl_jax.train.train_and_evaluate`, data source
   `sequences`, validation on the held-out last frames) -> `W/round_k/model/` (a workdir);
4. `round_record` -> `W/round_k/round.json`; `W/rounds.jsonl` has one line per finished
   round and `W/adapt.json` names the last round's model (`ddl_jax.load(W)` reads it).

What SfM sees is `W/frames/<seq>/` (a link to DIR/images and a copy of the mask). Every
stage skips what a previous run finished (its output file is written last), so a killed
run continues when the same command is run again. Outputs carry `format_version`.
"""

from __future__ import annotations

import copy
import functools
import json
import math
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from ddl_jax import checkpoints
from ddl_jax.data.reliable import ReliableConf, write_reliable_split
from ddl_jax.errors import ConfigError, SequenceError
from ddl_jax.sequences import list_images

FORMAT_VERSION = 1
ROUND_RECORD = "round.json"
ROUNDS_LOG = "rounds.jsonl"
SFM_KEYS = ("registered", "total", "points", "track_length", "mean_reprojection_error")


def _say(text: str) -> None:
  print(f"[adapt] {text}", flush=True)


def _write_json(path: Path, data) -> Path:
  """`data` as JSON at `path`, written to a temporary sibling first."""
  path.parent.mkdir(parents=True, exist_ok=True)
  fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
  with os.fdopen(fd, "w") as f:
    json.dump(data, f, indent=1, default=float)
  os.chmod(tmp, 0o644)
  os.replace(tmp, path)
  return path


def _finite(v):
  return None if v is None or (isinstance(v, float) and not math.isfinite(v)) else v


# ----------------------------------------------------------------------------- inputs


def sequence_dirs(text) -> dict[str, Path]:
  """`{name: folder}` of `config.adapt.sequences` (comma-separated), checked: SequenceError
  or ConfigError naming the bad folder."""
  dirs = [Path(t.strip()).expanduser().absolute() for t in str(text or "").split(",")]
  dirs = [d for d, t in zip(dirs, str(text or "").split(",")) if t.strip()]
  if not dirs:
    raise ConfigError("config.adapt.sequences: no sequence folder given (DIR1,DIR2,...)")
  out = {}
  for d in dirs:
    if not d.is_dir():
      raise SequenceError(f"config.adapt.sequences: {d}: no such directory")
    if len(list_images(d)) < 3:
      raise SequenceError(f"config.adapt.sequences: {d}: fewer than 3 frames in images/")
    if d.name in out:
      raise ConfigError(
        f"config.adapt.sequences: two folders named {d.name!r} ({out[d.name]}, {d})"
      )
    out[d.name] = d
  return out


def prepare_frames(src: Path, dst: Path) -> Path:
  """`dst` with `images/` linked to SRC/images and SRC/mask.png copied: what SfM reads."""
  if (dst / "images").exists():
    return dst
  dst.mkdir(parents=True, exist_ok=True)
  if (src / "mask.png").is_file():
    shutil.copy2(src / "mask.png", dst / "mask.png")
  os.symlink(src / "images", dst / "images", target_is_directory=True)
  return dst


def start_model(config, workdir: Path) -> str:
  """Round 0's model: `config.init_from`, or a fresh network (seed `config.seed`) saved once
  in `W/init_model/`."""
  if config.get("init_from"):
    return str(config.init_from)
  out = workdir / "init_model"
  if not (out / checkpoints.MODEL_CONFIG).is_file():
    from ddl_jax.model import init_variables
    from ddl_jax.train import make_model

    model = make_model(config)
    checkpoints.save_model(out, model, init_variables(model, seed=int(config.seed)))
  return str(out)


def _check_workdir(workdir: Path, seqs: dict[str, Path]) -> None:
  """ConfigError when W holds an adaptation to other sequences."""
  index = workdir / checkpoints.ADAPT_INDEX
  if not index.is_file():
    return
  before = json.loads(index.read_text()).get("sequences", {})
  now = {k: str(v) for k, v in seqs.items()}
  if before and before != now:
    raise ConfigError(
      f"{workdir} holds an adaptation to other sequences ({', '.join(before.values())}); "
      "use another --workdir"
    )


# ----------------------------------------------------------------------------- stages


def sfm_conf(config):
  """The SfM options of `config.adapt`: `SfMConf.named(adapt.sfm)`, intrinsics estimated, and
  `adapt.sfm_options` (a JSON object of flat option names, `SfMConf.from_flat`)."""
  from ddl_jax.sfm import SfMConf

  text = str(config.adapt.get("sfm_options", "") or "{}")
  try:
    options = json.loads(text)
  except ValueError as e:
    raise ConfigError(f"config.adapt.sfm_options: not a JSON object ({e}): {text!r}") from e
  if not isinstance(options, dict):
    raise ConfigError(f"config.adapt.sfm_options: not a JSON object: {text!r}")
  base = SfMConf.named(str(config.adapt.sfm)).replace(database=dict(intrinsics="none"))
  return SfMConf.from_flat(options, base=base)


def reconstruct(frames_dir: Path, out_dir: Path, describe_fn, conf, progress: bool) -> Path:
  """Dense SfM of `frames_dir` into `out_dir` (skipped when OUT/stats.json exists)."""
  from ddl_jax.sfm import run_sfm

  if not (out_dir / "stats.json").is_file():
    run_sfm(frames_dir, out_dir, "dense", conf, describe_fn, progress=progress)
  return out_dir


def ground_truth(round_dir: Path, frames: dict[str, Path], conf: ReliableConf) -> Path:
  """The reliable points of every sequence's reconstruction as training/validation
  sequences; writes and returns ROUND/data/summary.json (skipped when it exists).

  SequenceError when no sequence gives any training data."""
  data = round_dir / "data"
  summary = data / "summary.json"
  if summary.is_file():
    return summary
  per = {
    name: write_reliable_split(
      round_dir / "sfm" / name, frames[name], data / "train" / name, data / "val" / name, conf
    )
    for name in frames
  }
  if not any(s["train_dir"] for s in per.values()):
    why = "; ".join(
      f"{n}: {s['registered']} registered, {s['kept']} reliable points" for n, s in per.items()
    )
    raise SequenceError(
      f"{round_dir.name}: no sequence gave a usable reconstruction ({why}); see {round_dir / 'sfm'}"
    )
  return _write_json(summary, {"format_version": FORMAT_VERSION, "sequences": per})


def _split_dirs(summary: Path, split: str) -> list[str]:
  per = json.loads(summary.read_text())["sequences"]
  return [s[f"{split}_dir"] for s in per.values() if s[f"{split}_dir"]]


def training_config(config, init_spec: str, train_dirs: list[str], val_dirs: list[str]):
  """`config` for one round's fine-tuning: COLMAP sequences, starting from `init_spec`."""
  c = copy.deepcopy(config)
  c.init_from = init_spec
  c.data.source = "sequences"
  c.data.train_dirs = ",".join(train_dirs)
  c.data.val_dirs = ",".join(val_dirs)
  return c


def finetune(config, round_dir: Path, init_spec: str, summary: Path) -> Path:
  """Fine-tune `init_spec` on ROUND/data into ROUND/model (a training workdir; skipped
  when ROUND/model/result.json exists)."""
  from ddl_jax.train import train_and_evaluate

  wd = round_dir / "model"
  if (wd / "result.json").is_file():
    return wd
  c = training_config(config, init_spec, _split_dirs(summary, "train"), _split_dirs(summary, "val"))
  out = train_and_evaluate(c, wd)
  result = {k: out[k] for k in ("train", "val", "step", "nan_skips")}
  _write_json(wd / "result.json", {"format_version": FORMAT_VERSION, **result})
  return wd


@functools.cache
def _jitted_eval_step():
  """`ddl_jax.train.eval_step` jitted with the network static (flax modules hash by their
  fields): one compiled step per architecture, reused across rounds (jax imported lazily)."""
  import jax

  from ddl_jax.train import eval_step

  return jax.jit(eval_step, static_argnames=("model",))


def reconstruction_pck(spec: str, config, val_dirs: list[str]) -> dict:
  """PCK of model `spec` on the validation split of the reconstructions (heatmap arg-max,
  the training's validation protocol): `{"pck@5": ..., ...}`; empty without one."""
  if not val_dirs:
    return {}
  from ddl_jax import metrics as metrics_lib
  from ddl_jax.data.colmap import load_sequences
  from ddl_jax.data.pairs import ValidationPairs
  from ddl_jax.inputs import _processing

  model, variables = checkpoints.load(spec)
  d = config.data
  seqs = load_sequences([Path(v) for v in val_dirs], _processing(config))
  pairs = ValidationPairs.build(
    seqs,
    tuple(int(v) for v in d.val_adjacent_range),
    sampling_size=int(d.val_sampling_size),
    seed=0,
    max_pairs=int(d.val_max_pairs) or None,
  )
  thresholds = metrics_lib.DEFAULT_PCK_THRESHOLDS
  total, count = np.zeros(len(thresholds)), 0.0
  for batch in pairs.batches(int(d.val_batch_size)):
    c, n = _jitted_eval_step()(variables, batch, model=model)
    total, count = total + np.asarray(c), count + float(n)
  return {
    f"pck@{t:g}": float(total[k] / count) if count else None for k, t in enumerate(thresholds)
  }


def cycle_consistent_share(matches_h5: Path) -> float | None:
  """Share of the queried source points whose dense match was cycle-consistent."""
  import h5py

  if not matches_h5.is_file():
    return None
  n = np.zeros(2)
  with h5py.File(matches_h5, "r") as f:

    def visit(_, obj):
      if isinstance(obj, h5py.Group) and "n_query" in obj.attrs:
        n[:] += (float(obj.attrs["n_query"]), float(obj.attrs["n_valid"]))

    f.visititems(visit)
  return float(n[1] / n[0]) if n[0] else None


def _weighted(per: dict, key: str, weight: str) -> float | None:
  vals = [(s[key], s[weight]) for s in per.values() if s.get(key) is not None and s[weight]]
  w = sum(v[1] for v in vals)
  return float(sum(v * n for v, n in vals) / w) if w else None


def round_record(k: int, round_dir: Path, names: list[str], init_spec: str, config) -> Path:
  """Write ROUND/round.json: per sequence and in all, the reconstruction (registered views,
  points, track length, mean reprojection error, share of cycle-consistent matches), the
  reliable points kept, and the validation PCK against the reconstruction of the round's
  starting and fine-tuned models."""
  data = json.loads((round_dir / "data" / "summary.json").read_text())["sequences"]
  per = {}
  for name in names:
    stats = json.loads((round_dir / "sfm" / name / "stats.json").read_text())
    s = {key: _finite(stats.get(key)) for key in SFM_KEYS}
    s["cycle_consistent"] = cycle_consistent_share(round_dir / "sfm" / name / "dense_matches.h5")
    s.update({key: data[name][key] for key in ("kept", "train_frames", "val_frames")})
    s["n_query"] = 1  # equal weights for the cycle-consistency share
    per[name] = s
  val_dirs = _split_dirs(round_dir / "data" / "summary.json", "val")
  model = round_dir / "model"
  training = json.loads((model / "result.json").read_text())
  record = dict(
    format_version=FORMAT_VERSION,
    round=k,
    start_model=init_spec,
    model=str(model),
    registered=sum(s["registered"] or 0 for s in per.values()),
    total=sum(s["total"] or 0 for s in per.values()),
    points=sum(s["points"] or 0 for s in per.values()),
    track_length=_weighted(per, "track_length", "points"),
    mean_reprojection_error=_weighted(per, "mean_reprojection_error", "points"),
    cycle_consistent=_weighted(per, "cycle_consistent", "n_query"),
    kept_points=sum(s["kept"] for s in per.values()),
    val_pck_start=reconstruction_pck(init_spec, config, val_dirs),
    val_pck=reconstruction_pck(str(model), config, val_dirs),
    steps=training["step"],
    train_loss=training["train"].get("loss"),
    sequences={n: {key: v for key, v in s.items() if key != "n_query"} for n, s in per.items()},
  )
  return _write_json(round_dir / ROUND_RECORD, record)


def write_index(workdir: Path, seqs: dict[str, Path], rounds: int) -> list[dict]:
  """Rewrite W/rounds.jsonl (the finished rounds, in order) and W/adapt.json (the last
  round's model); returns the finished rounds' records."""
  records = []
  while (workdir / f"round_{len(records)}" / ROUND_RECORD).is_file():
    records.append(json.loads((workdir / f"round_{len(records)}" / ROUND_RECORD).read_text()))
  fd, tmp = tempfile.mkstemp(prefix=f".{ROUNDS_LOG}.", dir=workdir)
  with os.fdopen(fd, "w") as f:
    f.writelines(json.dumps(r, default=float) + "\n" for r in records)
  os.chmod(tmp, 0o644)
  os.replace(tmp, workdir / ROUNDS_LOG)
  index = dict(
    format_version=FORMAT_VERSION,
    rounds=rounds,
    rounds_done=len(records),
    model=f"round_{len(records) - 1}/model" if records else None,
    sequences={k: str(v) for k, v in seqs.items()},
  )
  _write_json(workdir / checkpoints.ADAPT_INDEX, index)
  return records


# ----------------------------------------------------------------------------- the loop


def _describer(spec: str, batch_size: int):
  """A function returning `spec`'s describe_fn, loading the model on first use."""
  cache = {}

  def get():
    if "fn" not in cache:
      from ddl_jax.describers import model_describe_fn

      model, variables = checkpoints.load(spec)
      cache["fn"] = model_describe_fn(model, variables, batch_size=batch_size, name=spec)
    return cache["fn"]

  return get


def adapt(config, workdir) -> dict:
  """Run `config.adapt.rounds` rounds of adaptation in `workdir` (resuming a previous run).

  Returns `{"rounds": [the rounds.jsonl records], "model": the last round's model dir}`.
  Bad input (config, sequences, frames, every reconstruction empty) raises a DDLError
  naming it.
  """
  from ddl_jax.configs import validate_config

  a = config.adapt
  rounds = int(a.rounds)
  if rounds < 1:
    raise ConfigError(f"config.adapt.rounds must be >= 1, got {a.rounds!r}")
  seqs = sequence_dirs(a.sequences)
  reliable = ReliableConf.from_config(a)
  conf = sfm_conf(config)
  workdir = Path(workdir).absolute()
  validate_config(training_config(config, "", [str(d) for d in seqs.values()], []))
  _check_workdir(workdir, seqs)
  workdir.mkdir(parents=True, exist_ok=True)
  frames = {n: prepare_frames(d, workdir / "frames" / n) for n, d in seqs.items()}
  spec = start_model(config, workdir)
  progress = bool(config.get("progress", True))
  write_index(workdir, seqs, rounds)
  for k in range(rounds):
    rd = workdir / f"round_{k}"
    if (rd / ROUND_RECORD).is_file():
      _say(f"round {k}: finished earlier ({rd / ROUND_RECORD})")
      spec = str(rd / "model")
      continue
    describe = _describer(spec, int(a.describe_batch_size))
    for name, fr in frames.items():
      out = rd / "sfm" / name
      done = (out / "stats.json").is_file()
      _say(f"round {k}: SfM of {name} " + ("(done)" if done else f"-> {out}"))
      reconstruct(fr, out, None if done else describe(), conf, progress)
    summary = ground_truth(rd, frames, reliable)
    _say(f"round {k}: fine-tuning {spec} -> {rd / 'model'}")
    finetune(config, rd, spec, summary)
    record = json.loads(round_record(k, rd, list(frames), spec, config).read_text())
    write_index(workdir, seqs, rounds)
    _say(round_line(record))
    spec = str(rd / "model")
  return {"rounds": write_index(workdir, seqs, rounds), "model": spec}


def round_line(r: dict) -> str:
  """One line of a round's record."""
  pck = r["val_pck"].get("pck@5")
  start = r["val_pck_start"].get("pck@5")
  return (
    f"round {r['round']}: {r['registered']}/{r['total']} views registered, {r['points']} points "
    f"({r['kept_points']} kept), track {r['track_length'] or 0:.2f}, reprojection "
    f"{r['mean_reprojection_error'] or 0:.2f} px, cycle-consistent "
    f"{r['cycle_consistent'] or 0:.3f}, val pck@5 "
    + (f"{start:.3f} -> {pck:.3f}" if pck is not None and start is not None else "n/a")
  )
