r"""Train on generated synthetic endoscopy sequences: no user data at all.

  python train.py --config=configs/synthetic.py --workdir=runs/synthetic
  python train.py --config=configs/synthetic.py:quick --workdir=/tmp/run     # CPU smoke run

Sequences are rendered on first use into WORKDIR/synthetic_data (or
--config.data.synthetic.out_dir) with seeds seed0, seed0+1, ... (training) and the
following num_val seeds (validation). Homographic pairs of photographs can be mixed in:
--config.data.homography_prob=0.2 --config.data.homography_photos=DIR.

Variants as in configs/default.py (quick, natural, loss=NAME), plus:
  cpu128   the budget the shipped model was trained with on a 2-core CPU: 128x160 frames,
           12 training sequences of 40 frames, batch 2, 64 correspondences per pair
           (more supervision per step than the paper's 10, since steps are expensive here).
           Launch command and timing: see README ("The shipped model").
  gpu128   a longer run for an accelerator, fine-tuning the shipped model: its 128x160 frames
           and pairs at most 6 frames apart, 48 training sequences of 40 frames rendered by 16
           processes, batch 8, 64 correspondences per pair, checkpoints every 500 steps:
             python train.py --config=configs/synthetic.py:gpu128 --workdir=runs/gpu128
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import default  # noqa: E402  (sibling config module)


def get_config(arg: str | None = None):
  c = default.base_config()
  c.data.source = "synthetic"
  c.data.downsample = 1
  c.data.adjacent_range = (1, 20)
  c.data.val_adjacent_range = (1, 10)
  c.num_steps = 20_000
  c.eval_every = 1_000
  c.checkpoint_every = 1_000
  c.image_every = 1_000
  tokens = [t.strip() for t in (arg or "").split(",") if t.strip()]
  if "cpu128" in tokens:
    tokens.remove("cpu128")
    c.num_steps = 500
    c.log_every = 25
    c.eval_every = 100
    c.checkpoint_every = 50
    c.keep_checkpoints = 20
    c.image_every = 100
    c.optim.half_cycle_steps = 100
    d = c.data
    d.image_height, d.image_width = 128, 160
    d.batch_size = 2
    d.sampling_size = 64
    d.val_sampling_size = 50
    d.val_max_pairs = 40
    d.val_batch_size = 4
    d.synthetic.update(
      dict(num_train=12, num_val=2, frames=40, height=128, width=160, num_points=2000, seed0=1000)
    )
  if "gpu128" in tokens:
    tokens.remove("gpu128")
    c.num_steps = 20_000
    c.init_from = "pretrained"
    c.log_every = 100
    c.eval_every = 1_000
    c.checkpoint_every = 500
    c.keep_checkpoints = 3
    c.image_every = 1_000_000
    c.optim.half_cycle_steps = 1_000
    d = c.data
    d.image_height, d.image_width = 128, 160
    d.adjacent_range = (1, 6)
    d.val_adjacent_range = (1, 6)
    d.batch_size = 8
    d.sampling_size = 64
    d.val_sampling_size = 50
    d.val_max_pairs = 40
    d.val_batch_size = 8
    d.synthetic.update(
      dict(
        num_train=48,
        num_val=2,
        frames=40,
        height=128,
        width=160,
        num_points=2000,
        seed0=1000,
        workers=16,
      )
    )
  return default.apply_variant(c, ",".join(tokens))
