"""Training and validation inputs from a config (`config.data`).

Sources (`config.data.source`):

* `sequences`: COLMAP sequence folders (`config.data.train_dirs`, comma-separated folders
  or a root of sequence folders; `config.data.val_dirs` likewise, optional).
* `tfds`: the `sfm_pairs` TFDS dataset built by `python -m ddl_jax.data.build`
  (`config.data.tfds_data_dir`, `config.data.tfds_config_name`).
* `synthetic`: synthetic endoscopy sequences generated on first use into
  `config.data.synthetic.out_dir` (default `WORKDIR/synthetic_data`), then read as
  `sequences`; seeds `seed0 .. seed0 + n - 1` for training and the next ones for
  validation, plus `extra_train` more training sequences seeded `extra_seed0 ..` (to grow
  the training set while the validation sequences stay the same); `workers` > 1 renders
  that many sequences at a time in separate processes (same files as one at a time).

Homographic photo pairs are mixed in with probability `config.data.homography_prob`
from the photos in `config.data.homography_photos`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from ddl_jax.errors import ConfigError


@dataclasses.dataclass
class Inputs:
  train_iter: object  # iterator of host-local batches, with get_state/set_state
  val_pairs: object | None  # ddl_jax.data.pairs.ValidationPairs
  height: int
  width: int


def _dirs(text: str) -> list[Path]:
  return [Path(t.strip()).expanduser() for t in str(text).split(",") if t.strip()]


def _render(todo: list, workers: int) -> None:
  """Render `(folder, generate_sequence kwargs)` jobs, in `workers` processes if > 1."""
  from ddl_jax.data import synthetic

  if workers > 1 and len(todo) > 1:
    # separate (spawned) processes: rendering is numpy on the CPU, one sequence per process;
    # each sequence is written to a temporary folder and renamed, so a crash leaves none half-made
    import concurrent.futures
    import multiprocessing

    with concurrent.futures.ProcessPoolExecutor(
      min(workers, len(todo)), mp_context=multiprocessing.get_context("spawn")
    ) as pool:
      for f in [pool.submit(synthetic.generate_sequence, d, **kw) for d, kw in todo]:
        f.result()
  else:
    for d, kw in todo:
      synthetic.generate_sequence(d, **kw)


def synthetic_dirs(config, workdir: Path) -> tuple[list[Path], list[Path]]:
  """Generate (once) the synthetic training/validation sequences; return their folders."""
  sc = config.data.synthetic
  root = Path(sc.out_dir) if sc.get("out_dir") else Path(workdir) / "synthetic_data"
  root.mkdir(parents=True, exist_ok=True)
  n_train, n_val = int(sc.num_train), int(sc.num_val)
  n_extra = int(sc.get("extra_train", 0) or 0)
  scarcities = np.linspace(sc.texture_scarcity_min, sc.texture_scarcity_max, max(n_train, 1))
  extra = np.linspace(sc.texture_scarcity_min, sc.texture_scarcity_max, max(n_extra, 1))
  jobs = [(int(sc.seed0) + k, float(scarcities[k]), True) for k in range(n_train)]
  jobs += [(int(sc.seed0) + n_train + k, float(np.mean(scarcities)), False) for k in range(n_val)]
  jobs += [(int(sc.extra_seed0) + k, float(extra[k]), True) for k in range(n_extra)]
  seeds = [j[0] for j in jobs]
  if len(set(seeds)) != len(seeds):
    raise ConfigError(
      f"config.data.synthetic: extra_seed0={sc.extra_seed0} makes the extra "
      f"training sequences overlap seeds {int(sc.seed0)}..{int(sc.seed0) + n_train + n_val - 1}"
    )
  out_train, out_val, todo = [], [], []
  for seed, ts, is_train in jobs:
    d = root / f"synth_{seed:05d}"
    if not (d / "meta.json").exists():
      todo.append(
        (
          d,
          dict(
            seed=seed,
            frames=int(sc.frames),
            height=int(sc.height),
            width=int(sc.width),
            texture_scarcity=ts,
            num_points=int(sc.num_points),
            overwrite=True,
          ),
        )
      )
    (out_train if is_train else out_val).append(d)
  workers = int(sc.get("workers", 1) or 1)
  import jax

  # (is_initialized first: a single process that only renders data then never starts
  # a JAX backend here)
  if jax.distributed.is_initialized() and jax.process_count() > 1:
    # several hosts: process 0 renders, the others wait (a shared file system then has each
    # sequence once) and render whatever they still do not see (hosts with local disks)
    from jax.experimental import multihost_utils

    if jax.process_index() == 0:
      _render(todo, workers)
    multihost_utils.sync_global_devices("ddl_jax.inputs.synthetic_dirs")
    if jax.process_index() != 0:
      _render([(d, kw) for d, kw in todo if not (d / "meta.json").exists()], workers)
  else:
    _render(todo, workers)
  return out_train, out_val


def _processing(config):
  from ddl_jax.data.colmap import ProcessingConfig

  d = config.data
  stride = 2 ** len(config.model.down_blocks)
  target = (int(d.image_height), int(d.image_width)) if d.get("image_height") else None
  return ProcessingConfig(
    downsample=int(d.downsample),
    stride=stride,
    target_size=target,
    inlier_percentage=d.get("inlier_percentage") or None,
  )


def _load(dirs, config):
  from ddl_jax.data.colmap import load_sequences

  if len(dirs) == 1 and not (dirs[0] / "images").is_dir():
    return load_sequences(dirs[0], _processing(config), progress=True)
  return load_sequences(dirs, _processing(config), progress=True)


def _homography_fn(config, height, width):
  d = config.data
  if not d.get("homography_prob"):
    return None
  from ddl_jax.data.homography import list_photos, load_photo
  from ddl_jax.data.pipeline import HomographyPairs

  photos = list_photos(d.homography_photos)
  if not photos:
    raise ConfigError(f"config.data.homography_photos={d.homography_photos!r}: no usable photos")
  return HomographyPairs([load_photo(p) for p in photos], height, width, int(d.sampling_size))


def make_inputs(config, workdir) -> Inputs:
  """Build this host's training iterator and the validation pairs from `config.data`."""
  import jax

  from ddl_jax.data.pairs import ValidationPairs
  from ddl_jax.data.pipeline import PipelineConfig, check_same_size, train_loader

  d = config.data
  if d.source == "synthetic":
    train_dirs, val_dirs = synthetic_dirs(config, Path(workdir))
    train_seqs, val_seqs = _load(train_dirs, config), (_load(val_dirs, config) if val_dirs else [])
  elif d.source == "sequences":
    train_seqs = _load(_dirs(d.train_dirs), config)
    val_seqs = _load(_dirs(d.val_dirs), config) if d.get("val_dirs") else []
  elif d.source == "tfds":
    from ddl_jax.data.tfds_sfm_pairs import load_tfds_sequences

    train_seqs = load_tfds_sequences(d.tfds_data_dir, "train", d.tfds_config_name)
    try:
      val_seqs = load_tfds_sequences(d.tfds_data_dir, "validation", d.tfds_config_name)
    except Exception:  # a build without a validation split
      val_seqs = []
  else:  # validated earlier; kept for direct callers
    raise ConfigError(f"config.data.source={d.source!r}")
  height, width = check_same_size(train_seqs + val_seqs)
  n_proc = jax.process_count()
  if int(d.batch_size) % n_proc:
    raise ConfigError(
      f"config.data.batch_size={d.batch_size} is not divisible by the {n_proc} processes"
    )
  pc = PipelineConfig.from_config(d, batch_size=int(d.batch_size) // n_proc)
  loader = train_loader(
    train_seqs, pc, seed=int(config.seed), homography_fn=_homography_fn(config, height, width)
  )
  val = None
  if val_seqs:
    val = ValidationPairs.build(
      val_seqs,
      tuple(int(v) for v in d.val_adjacent_range),
      sampling_size=int(d.val_sampling_size),
      seed=0,
      max_pairs=int(d.val_max_pairs) or None,
    )
  return Inputs(train_iter=iter(loader), val_pairs=val, height=height, width=width)
