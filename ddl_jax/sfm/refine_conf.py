"""Options of the featuremetric keypoint adjustment (`ddl_jax.sfm.refine`): `RefineConf`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ddl_jax.errors import ConfigError

_CHOICES = dict(
  strategy=("edges", "reference"),
  verify=("merged", "refined"),
  loss=("cauchy", "huber", "l2"),
  interpolation=("bilinear", "bicubic"),
  dtype=("float32", "bfloat16", "float16"),
)
_POSITIVE = ("max_shift", "loss_scale", "spacing")
_INTEGERS = dict(patch=1, iterations=0, cg_iterations=1, chunk_nodes=2, chunk_edges=2)


@dataclass(frozen=True)
class RefineConf:
  """Options of `refine_keypoints` (module docs).

  enabled: run it as a stage of `run_sfm` (between matching and the database; the functions
  here ignore it); strategy: "edges" or "reference"; max_shift: px an observation may move from its input
  position (Euclidean); loss, loss_scale: robust loss of the squared feature distance s
  ("cauchy": a^2 log(1 + s / a^2), "huber", "l2"; a = loss_scale); weight_by_score: the match
  scores weight the edges; patch, spacing: patch x patch samples `spacing` px apart per
  feature (1: the descriptor alone); channels: principal directions kept (None: all);
  interpolation: "bicubic" (Catmull-Rom) or "bilinear"; iterations: LM iterations;
  cg_iterations: conjugate-gradient iterations per step; damping: initial LM damping
  (relative to the diagonal); dtype: the maps' dtype on the device (bfloat16 or float16
  halve their memory; the arithmetic is float32); chunk_nodes, chunk_edges: per compiled chunk;
  verify: the keypoints `run_sfm`'s geometric verification sees ("merged": the ones before the
  adjustment, so the verified pairs and their two-view geometry are the unrefined run's, and
  the mapper then gets the refined keypoints of the same inlier matches; "refined": the
  adjusted ones for both).
  """

  enabled: bool = False
  strategy: str = "edges"
  max_shift: float = 2.0
  loss: str = "cauchy"
  loss_scale: float = 0.25
  weight_by_score: bool = True
  patch: int = 3
  spacing: float = 3.0
  channels: int | None = 16
  interpolation: str = "bicubic"
  iterations: int = 6
  cg_iterations: int = 5
  damping: float = 1e-3
  dtype: str = "float32"
  chunk_nodes: int = 2048
  chunk_edges: int = 4096
  verify: str = "merged"

  def __post_init__(self):
    def number(v):
      return isinstance(v, (int, float)) and not isinstance(v, bool) and bool(np.isfinite(v))

    def integer(v, lowest):
      return isinstance(v, int) and not isinstance(v, bool) and v >= lowest

    v = self.__dict__
    rules = [(n, v[n] in c, f"one of {c}") for n, c in _CHOICES.items()]
    rules += [(n, number(v[n]) and v[n] > 0, "a number > 0") for n in _POSITIVE]
    rules += [(n, integer(v[n], low), f"an integer >= {low}") for n, low in _INTEGERS.items()]
    rules += [("damping", number(self.damping) and self.damping >= 0, "a number >= 0")]
    rules += [("channels", v["channels"] is None or integer(v["channels"], 1), "None or >= 1")]
    rules += [(n, isinstance(v[n], bool), "True or False") for n in ("enabled", "weight_by_score")]
    for name, ok, what in rules:
      if not ok:
        raise ConfigError(f"refine.{name} must be {what}, got {v[name]!r}")
