r"""The paper's sinus-endoscopy setting (Liu et al., CVPR 2020, Sec. 4).

Launch on your own COLMAP sequences (one folder per video: images/, sparse/0, mask.png):

  python train.py --config=configs/default.py --workdir=runs/endo \
      --config.data.train_dirs=/data/endo/train --config.data.val_dirs=/data/endo/val

Variants (`--config=configs/default.py:VARIANT`, comma-separated):
  quick            tiny model, 64x80 synthetic data, a few steps (CPU smoke runs, tests)
  natural          the paper's larger natural-scene model (growth rate 16, 1.26 M params)
  loss=NAME        one of the paper's ablation losses: softargmax, softargmax_bce,
                   softmax_bce, rr_softargmax, contrastive, hardest_contrastive (or rr)
"""

import ml_collections

from ddl_jax.configs import TINY_MODEL
from ddl_jax.errors import ConfigError

LOSS_HPARAMS = {
  "rr": {"scale": 20.0, "threshold": 0.9},
  "softargmax": {"scale": 20.0},
  "softargmax_bce": {"scale": 20.0, "sigma": 5.0, "bce_weight": 1.0},
  "softmax_bce": {"scale": 20.0, "sigma": 5.0},
  "rr_softargmax": {"scale": 20.0, "threshold": 0.9, "softargmax_weight": 0.1},
  "contrastive": {"pos_margin": 0.1, "neg_margin": 1.4, "neg_radius": 5.0},
  "hardest_contrastive": {"pos_margin": 0.1, "neg_margin": 1.4, "diameter": 10.0},
}


def base_config() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.seed = 0
  c.num_steps = 200_000
  c.log_every = 50
  c.eval_every = 2_000
  c.checkpoint_every = 2_000
  c.keep_checkpoints = 3
  c.image_every = 2_000
  c.progress = True
  c.init_from = ""  # fine-tune: start from "pretrained", a .pt, a model dir or a workdir[@STEP]
  c.distributed = "auto"  # "auto": jax.distributed.initialize() when a cluster env is found
  c.coordinator_address = ""  # clusters JAX does not detect: "host:port" of process 0,
  c.num_processes = 0  #   the number of processes (0: from the environment)
  c.process_id = -1  #   and this one's index (-1: from the environment)

  c.model = ml_collections.ConfigDict(
    dict(
      down_blocks=(3, 3, 3, 3, 3),
      up_blocks=(3, 3, 3, 3, 3),
      bottleneck_layers=4,
      growth_rate=10,
      first_conv_channels=16,
      feature_length=256,
      conv_impl="auto",  # "custom" on the CPU, "xla" elsewhere (speed only; see ddl_jax.ops)
      precision="auto",  # products: float32 on the CPU, TF32/bf16 on GPU/TPU (ddl_jax.ops)
    )
  )

  c.loss = ml_collections.ConfigDict()
  c.loss.name = "rr"
  c.loss.hparams = dict(LOSS_HPARAMS["rr"])

  c.optim = ml_collections.ConfigDict(
    dict(
      momentum=0.9,
      lr_min=1.0e-4,
      lr_max=1.0e-3,
      half_cycle_steps=2_000,
      grad_clip_norm=10.0,
      weight_decay=0.0,
    )
  )

  d = c.data = ml_collections.ConfigDict()
  d.source = "sequences"  # sequences | tfds | synthetic
  d.train_dirs = ""  # comma-separated sequence folders, or a root folder of them
  d.val_dirs = ""
  d.tfds_data_dir = ""
  d.tfds_config_name = "default"
  d.downsample = 4  # paper: 1024x1280 video frames -> 256x320
  d.image_height = 256  # crop (multiple of the network stride)
  d.image_width = 320
  d.inlier_percentage = 0.0  # > 0 enables the authors' depth^2 x brightness pruning
  d.adjacent_range = (1, 50)
  d.sampling_size = 10
  d.batch_size = 8  # global, over all devices and hosts
  d.num_workers = 0
  d.augment = True
  d.homography_prob = 0.0
  d.homography_photos = ""
  d.rim_band = 0.0  # px; > 0 with rim_weight != 1: correspondences within rim_band of the
  d.rim_weight = 1.0  #   field-of-view rim (source or target) drawn rim_weight x as often
  d.zoom_prob = 0.0  # scale augmentation: with this probability the target frame is
  d.zoom_max = 1.0  #   magnified by [1, zoom_max] (log-uniform), the rim kept in place
  d.val_adjacent_range = (1, 20)  # the paper's PCK protocol
  d.val_sampling_size = 100
  d.val_max_pairs = 200
  d.val_batch_size = 8
  d.synthetic = ml_collections.ConfigDict(
    dict(
      out_dir="",
      num_train=16,
      num_val=2,
      frames=60,
      height=256,
      width=320,
      seed0=1000,
      extra_train=0,
      extra_seed0=2000,
      workers=1,
      texture_scarcity_min=0.4,
      texture_scarcity_max=0.95,
      num_points=3000,
    )
  )
  return c


def apply_variant(c: ml_collections.ConfigDict, arg: str | None) -> ml_collections.ConfigDict:
  for token in [t.strip() for t in (arg or "").split(",") if t.strip()]:
    if token == "quick":
      c.num_steps = 8
      c.log_every = 2
      c.eval_every = 4
      c.checkpoint_every = 4
      c.image_every = 8
      # stride 4, 16-d descriptors: the smallest network that still has the skip connections
      c.model.update(dict(TINY_MODEL))
      c.optim.half_cycle_steps = 4
      c.optim.lr_min, c.optim.lr_max = 1e-3, 1e-2
      d = c.data
      d.source = "synthetic"
      d.downsample = 1
      d.image_height = 64
      d.image_width = 80
      d.batch_size = 2
      d.val_batch_size = 2
      d.sampling_size = 10  # also under another variant (e.g. gpu128,quick): the same compiled step
      d.val_sampling_size = 20
      d.val_max_pairs = 4
      d.augment = False
      d.synthetic.update(
        dict(num_train=2, num_val=1, frames=6, height=64, width=80, num_points=300)
      )
    elif token == "natural":
      c.model.growth_rate = 16  # paper Sec. 4 (MVS 2008): 32 layers, growth 16, 1.26 M params
    elif token.startswith("loss="):
      name = token.split("=", 1)[1]
      if name not in LOSS_HPARAMS:
        raise ConfigError(
          f"config variant {token!r}: unknown loss; choose one of {sorted(LOSS_HPARAMS)}"
        )
      c.loss.name = name
      c.loss.hparams = dict(LOSS_HPARAMS[name])
    else:
      raise ConfigError(f"unknown config variant {token!r} (quick, natural, loss=NAME)")
  return c


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  return apply_variant(base_config(), arg)
