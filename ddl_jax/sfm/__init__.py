"""Dense-matching-to-COLMAP SfM pipeline (paper: Experiments, SfM evaluation, Tables 2 and 4).

Stages (each returns the Path it wrote and skips work already on disk):
  extract_keypoints -> make_pairs -> match_dense | match_sift -> [refine_matches] -> build_database
  -> verify_database -> run_mapping -> reconstruction_stats; `run_sfm` runs them all.

    from ddl_jax import sfm
    from ddl_jax.describers import describe_fns
    ddl = describe_fns(["ddl"], "pretrained")["ddl"]
    stats = sfm.run_sfm("SEQ", "OUT", "dense", sfm.SfMConf.named("video"), describe_fn=ddl)

Options: `SfMConf` (per-stage confs, `ddl_jax.sfm.conf`). Errors in the input:
`SequenceError` naming the file or folder. The stage modules (`keypoints`, `pairs`, `dense`
with its pair `schedule`, `sift`, `refine`, `refine_stage`, `database`, `verify`, `mapping`,
`evaluate`) hold the helpers; `refine_matches` (featuremetric keypoint adjustment) runs
when `conf.refine.enabled`;
`adjust_model` (`refine_model`) adjusts a finished model's tracks and bundle-adjusts it.
"""

from ddl_jax.errors import SequenceError

from .conf import (
  CONFS,
  METHODS,
  ColmapSiftConf,
  DatabaseConf,
  KeypointConf,
  MappingConf,
  MatchConf,
  PairConf,
  RefineConf,
  SfMConf,
)
from .database import build_database
from .dense import match_dense
from .evaluate import reconstruction_stats
from .keypoints import extract_keypoints
from .mapping import run_mapping
from .pairs import make_pairs
from .pipeline import run_sfm
from .refine_model import adjust_model
from .refine_stage import refine_matches
from .sift import colmap_sift_database, match_sift
from .verify import verify_database

__all__ = [
  "run_sfm",
  "extract_keypoints",
  "make_pairs",
  "match_dense",
  "match_sift",
  "refine_matches",
  "adjust_model",
  "colmap_sift_database",
  "build_database",
  "verify_database",
  "run_mapping",
  "reconstruction_stats",
  "SfMConf",
  "KeypointConf",
  "PairConf",
  "MatchConf",
  "RefineConf",
  "DatabaseConf",
  "MappingConf",
  "ColmapSiftConf",
  "CONFS",
  "METHODS",
  "SequenceError",
]
