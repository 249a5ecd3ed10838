"""What the evaluation tasks share: their methods, the method check, progress bars, caches."""

from __future__ import annotations

import numpy as np

from ddl_jax.describers import DescriptorCache
from ddl_jax.errors import EvalError

TASK_METHODS = {
  "pck": ("ddl", "sift", "dense_sift"),
  "flow": ("ddl", "dense_sift"),
  "sfm": ("ddl", "sift", "colmap_sift"),
}


def check_methods(task: str, methods) -> tuple[str, ...]:
  """`methods` (all that apply to `task` when empty) checked against `TASK_METHODS`."""
  methods = tuple(methods) if methods else TASK_METHODS[task]
  bad = [m for m in methods if m not in TASK_METHODS[task]]
  if bad:
    raise EvalError(
      f"methods {bad} do not apply to task {task!r}; choose from {TASK_METHODS[task]}"
    )
  return methods


def progress(it, **kw):
  from tqdm import tqdm

  return tqdm(it, **kw)


def frame_cache(describe_fn, image_fn, num_frames: int, capacity: int) -> DescriptorCache:
  """Host (numpy) descriptor maps of single frames, `capacity` most recently used kept."""

  def describe_on_host(images):
    return np.asarray(describe_fn(images))

  return DescriptorCache(describe_on_host, image_fn, num_frames, capacity, batch_size=1, dtype=None)
