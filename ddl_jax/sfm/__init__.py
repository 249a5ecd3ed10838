"""Dense-matching-to-COLMAP SfM pipeline (paper: Experiments, SfM evaluation, Tables 2 and 4).

Stages (each returns the Path it wrote and skips work already on disk):
  extract_keypoints -> make_pairs -> match_dense | match_sift -> build_database
  -> verify_database -> run_mapping -> reconstruction_stats; `run_sfm` runs them all.
"""

from .common import (
  FORMAT_VERSION,
  SfMInputError,
  known_camera,
  list_images,
  load_ground_truth,
  load_mask,
)
from .database import (
  build_database,
  check_database,
  database_summary,
  merge_points,
  one_to_one,
  open_database,
)
from .dense import (
  DescriptorCache,
  match_dense,
  numpy_dense_match,
  numpy_dense_match_batched,
  read_raw_matches,
)
from .evaluate import (
  camera_poses,
  export_ply,
  pose_errors,
  reconstruction_stats,
  save_reprojection_overlay,
  umeyama,
)
from .keypoints import DOG_PARAMS, detect_dog, extract_keypoints, grid_keypoints, opencv_sift
from .mapping import (
  MAPPERS,
  global_mapper_options,
  largest_model,
  load_model,
  mapper_options,
  mapping_info,
  pixel_thresholds,
  run_mapping,
  verify_database,
)
from .pairs import AdaptiveSearch, make_pairs, read_pairs, temporal_pairs
from .pipeline import METHODS, model_describe_fn, run_sfm
from .sift import (
  colmap_sift_database,
  dense_sift_describe_fn,
  dense_sift_descriptors,
  match_sift,
  mutual_nn,
  sift_descriptors,
)

__all__ = [
  "FORMAT_VERSION",
  "SfMInputError",
  "known_camera",
  "list_images",
  "load_ground_truth",
  "load_mask",
  "build_database",
  "check_database",
  "database_summary",
  "merge_points",
  "one_to_one",
  "open_database",
  "DescriptorCache",
  "match_dense",
  "numpy_dense_match",
  "numpy_dense_match_batched",
  "read_raw_matches",
  "camera_poses",
  "export_ply",
  "pose_errors",
  "reconstruction_stats",
  "save_reprojection_overlay",
  "umeyama",
  "DOG_PARAMS",
  "detect_dog",
  "extract_keypoints",
  "grid_keypoints",
  "opencv_sift",
  "MAPPERS",
  "global_mapper_options",
  "largest_model",
  "load_model",
  "mapper_options",
  "pixel_thresholds",
  "run_mapping",
  "verify_database",
  "mapping_info",
  "AdaptiveSearch",
  "make_pairs",
  "read_pairs",
  "temporal_pairs",
  "METHODS",
  "model_describe_fn",
  "run_sfm",
  "colmap_sift_database",
  "dense_sift_describe_fn",
  "dense_sift_descriptors",
  "match_sift",
  "mutual_nn",
  "sift_descriptors",
]
