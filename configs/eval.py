r"""Evaluation: the paper's PCK, dense-flow and SfM tables for any model and the SIFT baselines.

  python eval.py --config=configs/eval.py --config.task=pck  --config.sequences=SEQ1,SEQ2 --workdir=out/pck
  python eval.py --config=configs/eval.py --config.task=flow --config.sequences=SYNTH_SEQ  --workdir=out/flow
  python eval.py --config=configs/eval.py --config.task=sfm  --config.sequences=SEQ        --workdir=out/sfm

--config.model: "pretrained" (the shipped model), an original PyTorch .pt checkpoint, a
converted model directory (python -m ddl_jax.convert) or a training workdir; "A+B": an ensemble
(descriptors concatenated / sqrt 2: a response is the mean of the models' responses).
--config.shift_average=True: ddl descriptors averaged over 1-px input shifts
(`ddl_jax.describe(..., shift_average=True)`; removes the network's pixel-parity bias).
--config.methods: comma-separated subset of ddl, sift, dense_sift, colmap_sift (default:
every method that applies to the task).
"""

import ml_collections


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.task = arg or "pck"  # pck | flow | sfm
  c.sequences = ""  # comma-separated sequence folders
  c.model = "pretrained"
  c.shift_average = False  # ddl: average descriptors over 1-px input shifts (4x compute)
  c.methods = ""  # "" = all that apply
  c.seed = 0
  c.pck = ml_collections.ConfigDict(dict(interval=20, max_pairs=100, max_points=500, downsample=1))
  c.flow = ml_collections.ConfigDict(
    dict(gaps=(1, 5, 10), num_sources=3, step=2, cycle_threshold=6.0, inlier_threshold=10.0)
  )
  c.sfm = ml_collections.ConfigDict(
    dict(
      window=30,
      cycle_threshold=3.0,
      num_threads=2,
      keypoints="dog",
      grid_step=4,
      colmap_preset="paper_dog",
      max_keypoints=0,
      subpixel=False,
      threshold_scale="auto",
      ddl_window=0,  # > 0: ddl's own pair window
      bidirectional=False,  # ddl: match each pair both ways
      mapper="incremental",  # or "global" (GLOMAP)
      mapping_retries=2,
    )
  )  # no model: rerun with seed+1, ...
  return c
