"""ddl-jax: dense descriptor learning with the Relative Response loss, in JAX/Flax.

Functional API (arrays NHWC; points are (x, y) pixel coordinates, nearest-pixel
sampling): see README.md for shapes.
"""
import zlib  # noqa: F401  (load libz before pycolmap can: see ddl_jax/sfm/common.py)

from ddl_jax import metrics
from ddl_jax.convert import load_model, load_torch_checkpoint, save_model
from ddl_jax.losses import (LOSSES, poi_heatmaps, relative_response_loss, sample_descriptors,
                            soft_response, symmetric_loss)
from ddl_jax.matching import dense_match, dense_match_batched
from ddl_jax.model import (FCDenseNet, count_params, describe, init_variables, model_from_config,
                           preprocess)
from ddl_jax.pretrained import load_pretrained

__version__ = "0.1.0"

__all__ = [
    "FCDenseNet", "preprocess", "describe", "init_variables", "count_params",
    "model_from_config", "poi_heatmaps", "sample_descriptors", "soft_response",
    "relative_response_loss", "symmetric_loss", "LOSSES", "dense_match",
    "dense_match_batched", "metrics", "load_torch_checkpoint", "save_model", "load_model",
    "load_pretrained",
]
