r"""Train on generated synthetic endoscopy sequences: no user data at all.

  python train.py --config=configs/synthetic.py --workdir=runs/synthetic
  python train.py --config=configs/synthetic.py:quick --workdir=/tmp/run     # CPU smoke run

Sequences are rendered on first use into WORKDIR/synthetic_data (or
--config.data.synthetic.out_dir) with seeds seed0, seed0+1, ... (training) and the
following num_val seeds (validation). Homographic pairs of photographs can be mixed in:
--config.data.homography_prob=0.3 --config.data.homography_photos=DIR.
Variants as in configs/default.py (quick, natural, loss=NAME).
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
  return default.apply_variant(c, arg)
