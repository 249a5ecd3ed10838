r"""Adapt the descriptor to your own videos, from their frames alone (`ddl_jax.adapt`).

  python train.py --config=configs/adapt.py --workdir=runs/adapt \
      --config.adapt.sequences=/data/videos/v1,/data/videos/v2 --config.adapt.rounds=2

Each folder holds images/ (numbered frames) and optionally mask.png. Each round reconstructs
every sequence with the current model (dense SfM, the demo's settings), keeps the reliable
points (config.adapt.min_track_length, max_reprojection_error (px),
min_triangulation_angle (deg)) and fine-tunes on them for num_steps steps, validating on the
last val_fraction of each sequence's registered frames. Round 0 starts from
config.init_from (default: the shipped model). `ddl_jax.load(WORKDIR)` and
`eval.py --config.model=WORKDIR` give the last round's model.

Frames are cropped to multiples of the network stride (no resizing: downsample large videos
first, or set --config.data.downsample). Variants (comma-separated):
  quick   tiny fresh network, a few steps (CPU smoke runs, tests)
"""

import json
import os
import sys

import ml_collections

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import default  # noqa: E402  (sibling config module)

from ddl_jax.errors import ConfigError  # noqa: E402


def adapt_section() -> ml_collections.ConfigDict:
  return ml_collections.ConfigDict(
    dict(
      sequences="",  # comma-separated frames-only sequence folders
      rounds=2,
      sfm="video",  # the named SfM conf (ddl_jax.sfm.SfMConf.named)
      sfm_options="",  # JSON of flat SfM option names over it, e.g. '{"window": 5}'
      describe_batch_size=4,
      min_track_length=3,
      max_reprojection_error=1.0,
      min_triangulation_angle=2.0,
      val_fraction=0.2,
      min_val_frames=2,
      min_train_frames=2,
    )
  )


def get_config(arg: str | None = None):
  c = default.base_config()
  c.adapt = adapt_section()
  c.init_from = "pretrained"
  c.num_steps = 300  # per round
  c.log_every = 25
  c.eval_every = 100
  c.checkpoint_every = 50
  c.keep_checkpoints = 2
  c.image_every = 0
  c.optim.half_cycle_steps = 100
  d = c.data
  d.source = "sequences"
  d.downsample = 1
  d.image_height, d.image_width = 0, 0  # the frames, cropped to multiples of the stride
  d.inlier_percentage = 0.99  # the paper's depth^2 x brightness outlier pruning
  d.adjacent_range = (1, 10)
  d.val_adjacent_range = (1, 5)
  d.batch_size = 2
  d.sampling_size = 64
  d.val_sampling_size = 50
  d.val_max_pairs = 40
  d.val_batch_size = 4
  tokens = [t.strip() for t in (arg or "").split(",") if t.strip()]
  for token in tokens:
    if token == "quick":
      default.apply_variant(c, "quick")
      c.init_from = ""  # a fresh tiny network (the shipped model does not fit it)
      c.progress = False
      d.source = "sequences"
      d.image_height, d.image_width = 0, 0
      d.adjacent_range = (1, 3)
      d.val_adjacent_range = (1, 2)
      d.inlier_percentage = 0.0
      c.adapt.describe_batch_size = 8
      c.adapt.sfm_options = json.dumps(
        {"matcher": "exhaustive", "verification_options": {"ransac.max_num_trials": 500}}
      )
    else:
      raise ConfigError(f"unknown config variant {token!r} (quick)")
  return c
