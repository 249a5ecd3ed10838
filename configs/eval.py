r"""Evaluation: the paper's PCK, dense-flow and SfM tables for any model and the SIFT baselines.

  python eval.py --config=configs/eval.py --config.task=pck --config.sequences=SEQ --workdir=out/pck
  python eval.py --config=configs/eval.py --config.task=sfm --config.sequences=SEQ --workdir=out/sfm
  python eval.py --config=configs/eval.py:sfm,paper --config.sequences=SEQ --workdir=out/paper

The config itself, its variants and keys: `ddl_jax.evaluation.config`.
"""

from ddl_jax.evaluation.config import get_config

__all__ = ["get_config"]
