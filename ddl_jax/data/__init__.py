"""Training data: COLMAP sequences -> pairs -> TFDS (ArrayRecord) -> Grain batches.

Light modules are imported eagerly; ``pipeline`` (grain) and ``tfds_sfm_pairs``
(tensorflow_datasets) are imported on first attribute access.
"""

from ddl_jax.data.augment import AugmentConfig, Augmenter, augment_image
from ddl_jax.data.colmap import ProcessingConfig, SfmSequence, load_sequence, load_sequences
from ddl_jax.data.pairs import (
  ValidationPairs,
  build_pair_list,
  common_points,
  make_pair_example,
  round_points,
  sample_correspondences,
)

__all__ = [
  "AugmentConfig",
  "Augmenter",
  "augment_image",
  "ProcessingConfig",
  "SfmSequence",
  "load_sequence",
  "load_sequences",
  "ValidationPairs",
  "build_pair_list",
  "common_points",
  "make_pair_example",
  "round_points",
  "sample_correspondences",
]

_LAZY = {
  "PipelineConfig": "pipeline",
  "train_dataset": "pipeline",
  "train_loader": "pipeline",
  "HomographyPairs": "pipeline",
  "PairExampleFn": "pipeline",
  "SfmPairs": "tfds_sfm_pairs",
  "SfmPairsConfig": "tfds_sfm_pairs",
  "build_tfds": "tfds_sfm_pairs",
  "load_tfds_sequences": "tfds_sfm_pairs",
}


def __getattr__(name):
  if name in _LAZY:
    import importlib

    return getattr(importlib.import_module(f"ddl_jax.data.{_LAZY[name]}"), name)
  raise AttributeError(f"module 'ddl_jax.data' has no attribute {name!r}")
