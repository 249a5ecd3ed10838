r"""The evaluation's configuration: the paper's PCK, dense-flow and SfM tables.

  python eval.py --config=configs/eval.py --config.task=pck  --config.sequences=SEQ1,SEQ2 --workdir=out/pck
  python eval.py --config=configs/eval.py --config.task=flow --config.sequences=SYNTH_SEQ  --workdir=out/flow
  python eval.py --config=configs/eval.py --config.task=sfm  --config.sequences=SEQ        --workdir=out/sfm

Variants (`--config=configs/eval.py:VARIANT`, comma-separated): a task (`pck`, `flow`,
`sfm`) and/or a named SfM conf for `config.sfm` (`ddl_jax.sfm.CONFS`): `video` (the default, the
settings of the demo and `ddl_jax.reconstruct`: a 2-px grid of source points, pairs at most
19 frames apart for ddl, matched both ways, each frame's ending where its matches fall off
(`window_falloff` 0.6), and 4 for SIFT) or `paper` (the paper's protocol: DoG keypoints,
pairs at most 30 frames apart), e.g. `--config=configs/eval.py:sfm,paper`.

--config.model: "pretrained" (the shipped model), an original PyTorch .pt checkpoint, a
NAME.msgpack, a converted model directory (python -m ddl_jax.convert) or a training workdir
(WORKDIR@STEP for a step); "A+B": an ensemble (descriptors concatenated / sqrt 2: a response
is the mean of the models' responses).
--config.shift_average=True: ddl descriptors averaged over 1-px input shifts
(`ddl_jax.describe(..., shift_average=True)`; removes the network's pixel-parity bias).
--config.methods: comma-separated subset of ddl, sift, dense_sift, colmap_sift (default:
every method that applies to the task).
--config.verbose=True: COLMAP's output on the terminal instead of in each SfM run's colmap.log.
"""

from __future__ import annotations

import ml_collections

from ddl_jax.errors import ConfigError
from ddl_jax.sfm.conf import CONFS

from .common import TASK_METHODS
from .sfm import sfm_options


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  """The evaluation config; `arg`: comma-separated variants (see the module docs)."""
  task, sfm_conf = "pck", "video"
  for v in [v.strip() for v in (arg or "").split(",") if v.strip()]:
    if v in TASK_METHODS:
      task = v
    elif v in CONFS:
      sfm_conf = v
    else:
      raise ConfigError(
        f"eval config variant {v!r}: give a task {sorted(TASK_METHODS)} and/or an SfM conf "
        f"{sorted(CONFS)}"
      )
  c = ml_collections.ConfigDict()
  c.task = task  # pck | flow | sfm
  c.sequences = ""  # comma-separated sequence folders
  c.model = "pretrained"
  c.shift_average = False  # ddl: average descriptors over 1-px input shifts (4x compute)
  c.methods = ""  # "" = all that apply
  c.seed = 0
  c.verbose = False  # sfm: COLMAP's output on the terminal (else WORKDIR/sfm/SEQ/METHOD/colmap.log)
  c.pck = ml_collections.ConfigDict(dict(interval=20, max_pairs=100, max_points=500, downsample=1))
  c.flow = ml_collections.ConfigDict(
    dict(gaps=(1, 5, 10), num_sources=3, step=2, cycle_threshold=6.0, inlier_threshold=10.0)
  )
  # window: the pair window (SIFT's; ddl_window > 0: ddl's own), keypoints: "dog" | "grid"
  # (ddl), bidirectional: ddl matches each pair both ways, mapper: "incremental" | "global"
  # (GLOMAP), mapping_retries: no model -> rerun with seed+1, ...; ddl_jax.evaluation.sfm
  c.sfm = ml_collections.ConfigDict(sfm_options(sfm_conf))
  return c
