"""SfM options, one small frozen dataclass per stage (in the style of hloc's confs).

    conf = SfMConf()                                   # run_sfm's defaults
    conf = SfMConf.named("video")                      # the settings for a video (dense method)
    conf = dataclasses.replace(conf, seed=3)
    conf = conf.replace(pairs=dict(window=5))          # a stage's fields, by name
    conf = SfMConf.from_flat({"window": 5, "keypoints": "grid", "grid_step": 2})

`SfMConf` groups `KeypointConf`, `PairConf`, `MatchConf`, `RefineConf` (featuremetric keypoint
adjustment, `ddl_jax.sfm.refine`; off unless `enabled`), `DatabaseConf`, `MappingConf` and
`ColmapSiftConf` (COLMAP's own SIFT pipeline, method 'colmap_sift'), plus the seed, the thread
count and whether frames may have gaps. Every conf checks its values when it is made
(ConfigError naming the field). `SfMConf.to_dict()` is what `run_sfm` records in stats.json.

Named confs (`CONFS`, `SfMConf.named(name, method)`):

* `"video"`: the settings for a video (the default of the demo, `ddl_jax.reconstruct` and
  `eval.py --config.task=sfm`): a 2-px grid of source points, pairs at most 19 frames apart,
  both ways, with `window_falloff` 0.6 for the dense methods (4 for SIFT).
* `"paper"`: the paper's protocol (`eval.py --config=configs/eval.py:sfm,paper`): DoG
  keypoints, every pair at most 30 frames apart, COLMAP's SIFT with the paper's DoG settings.

Flat names (`SfMConf.from_flat`, `SfMConf.flat`): every stage field by its own name, except
`keypoints` (KeypointConf.method), `mapping_retries` (MappingConf.retries) and
`colmap_matcher` / `colmap_preset` / `colmap_extraction` (ColmapSiftConf.matcher / preset /
extraction), `refine` (RefineConf.enabled) and `refine_NAME` (RefineConf.NAME, e.g.
`refine_max_shift`); `seed`, `num_threads`, `allow_gaps` for the top level.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping

from ddl_jax.errors import ConfigError
from ddl_jax.sfm.refine import RefineConf

#: mapping engines of `run_mapping`
MAPPERS = ("incremental", "global")
#: dense matchers of `match_dense` (`ddl_jax.fast_dense_match`, `ddl_jax.dense_match`)
MATCHERS = ("fast", "exhaustive")
#: product precisions (`ddl_jax.ops.PRECISIONS`; kept here so confs load without jax)
PRECISIONS = ("auto", "highest", "high", "default")
#: methods of `run_sfm`
METHODS = ("dense", "dense_sift", "sift", "colmap_sift")


def _check(ok: bool, name: str, value, what: str) -> None:
  if not ok:
    raise ConfigError(f"{name} must be {what}, got {value!r}")


def _is_int(v) -> bool:
  return isinstance(v, int) and not isinstance(v, bool)


def _check_int(name: str, value, lowest: int) -> None:
  _check(_is_int(value) and value >= lowest, name, value, f"an integer >= {lowest}")


@dataclass(frozen=True)
class KeypointConf:
  """Stage 1 (`extract_keypoints`): source points of every frame.

  method: "dog" (the paper's DoG detector) or "grid" (every `grid_step` px); mask_margin:
  points at least that many px inside mask.png; max_keypoints: the strongest DoG keypoints
  per frame (None: all); dog_params: overrides of `keypoints.DOG_PARAMS`.
  """

  method: str = "dog"
  grid_step: int = 4
  mask_margin: int = 3
  max_keypoints: int | None = None
  dog_params: Mapping[str, float] | None = None

  def __post_init__(self):
    _check(self.method in ("dog", "grid"), "keypoints.method", self.method, "'dog' or 'grid'")
    _check_int("keypoints.grid_step", self.grid_step, 1)
    _check_int("keypoints.mask_margin", self.mask_margin, 0)
    _check(
      self.max_keypoints is None or (_is_int(self.max_keypoints) and self.max_keypoints > 0),
      "keypoints.max_keypoints",
      self.max_keypoints,
      "None or an integer > 0",
    )


@dataclass(frozen=True)
class PairConf:
  """Stage 2 (`make_pairs`): every pair of frames at most `window` apart; bidirectional:
  each pair also reversed (the dense methods then match the later frame's points back).

  keyframes (dense methods): also pair keyframes chosen from the images, so that slow
  camera motion still gives pairs with parallax. A frame becomes a keyframe when the median
  displacement of a probe grid (every `probe_step` px) matched from the last keyframe
  reaches `keyframe_motion` (a fraction of the image diagonal), or when fewer than
  `min_overlap` of the probe points still match (cycle-consistently); each keyframe is
  paired with the next `keyframe_window` keyframes, and every other frame with the keyframes
  before and after it (`pairs.keyframe_pairs`).
  """

  window: int = 30
  bidirectional: bool = False
  keyframes: bool = False
  keyframe_motion: float = 0.03
  keyframe_window: int = 2
  min_overlap: float = 0.3
  probe_step: int = 16

  def __post_init__(self):
    _check_int("pairs.window", self.window, 1)
    _check_int("pairs.keyframe_window", self.keyframe_window, 1)
    _check_int("pairs.probe_step", self.probe_step, 1)
    _check(0 < self.keyframe_motion < 1, "pairs.keyframe_motion", self.keyframe_motion, "in (0, 1)")
    _check(0 <= self.min_overlap < 1, "pairs.min_overlap", self.min_overlap, "in [0, 1)")


@dataclass(frozen=True)
class MatchConf:
  """Stage 3 (`match_dense`, `match_sift`): matching of the pairs.

  Dense: matcher: 'fast' (`ddl_jax.fast_dense_match`: exhaustive matching's answers for
  a fraction of the work, `benchmarks/sfm_matching.py`) or 'exhaustive' (`dense_match`);
  precision: the matrix products' ('auto': float32 on the CPU, TF32/bf16 on GPU/TPU;
  'highest', 'high', 'default'); cycle_threshold (px, strict) of the cycle-consistency
  check; subpixel: targets refined to sub-pixel precision; target_mask_margin: drop
  matches whose target lies within that many px of the field-of-view rim; adaptive (+
  adaptive_max_extra): the authors' search for further frames beyond the window;
  window_falloff (0: off): each frame's pairs end at the first target, nearest first, whose
  cycle-consistent share is below that fraction of the nearest target's (`match_dense`), so
  a window is as long as the frames still overlap (the full window on slow or planar
  footage), and not across a cut (a side none of whose targets reaches that fraction of the
  other side's nearest is left out), nor at a single bad frame (a sudden drop with good
  frames beyond it is skipped; skipped from both sides, it is left out); saturation (0:
  off): pixels whose every channel reaches it, grown by 2 px (over-exposed: highlights,
  glare), are neither source points nor targets, and count as failed matches. Speed and
  memory only (the matches do not depend on them): pair_batch_size, describe_batch_size,
  storage_dtype, match_dtype, point_bucket, cache_size; match_kwargs go to the matcher (e.g.
  {'compute_dtype': 'bfloat16'}). SIFT: sift_ratio (Lowe's ratio test on top of the mutual
  nearest neighbour).
  """

  matcher: str = "fast"
  precision: str = "auto"
  cycle_threshold: float = 3.0
  subpixel: bool = False
  target_mask_margin: int = 0
  adaptive: bool = False
  adaptive_max_extra: int = 30
  window_falloff: float = 0.0
  saturation: int = 250
  pair_batch_size: int = 2
  describe_batch_size: int = 4
  storage_dtype: str | None = "float16"
  match_dtype: str | None = None
  point_bucket: int = 512
  cache_size: int | None = None
  match_kwargs: Mapping[str, Any] | None = None
  sift_ratio: float | None = None

  def __post_init__(self):
    _check(self.matcher in MATCHERS, "matching.matcher", self.matcher, f"one of {MATCHERS}")
    _check(
      self.precision in PRECISIONS, "matching.precision", self.precision, f"one of {PRECISIONS}"
    )
    _check(self.cycle_threshold > 0, "matching.cycle_threshold", self.cycle_threshold, "> 0")
    _check_int("target_mask_margin", self.target_mask_margin, 0)
    _check_int("matching.adaptive_max_extra", self.adaptive_max_extra, 0)
    _check(
      isinstance(self.window_falloff, (int, float)) and 0 <= self.window_falloff < 1,
      "matching.window_falloff",
      self.window_falloff,
      "in [0, 1)",
    )
    _check_int("matching.saturation", self.saturation, 0)
    _check(self.saturation <= 255, "matching.saturation", self.saturation, "<= 255")
    _check_int("matching.pair_batch_size", self.pair_batch_size, 1)
    _check_int("matching.describe_batch_size", self.describe_batch_size, 1)
    _check_int("matching.point_bucket", self.point_bucket, 0)


@dataclass(frozen=True)
class DatabaseConf:
  """Stage 4 (`build_database`): the COLMAP database from the matches.

  intrinsics: 'auto' (ground_truth.npz's K, else sparse/0's camera), 'ground_truth',
  'sparse' or 'none' (estimated); quantize: merge keypoints per pixel (None: for dense
  matches, not for SIFT); merge=False keeps every match's points apart (ablation);
  min_matches: pairs with fewer one-to-one matches are left out.
  """

  intrinsics: str = "auto"
  quantize: bool | None = None
  merge: bool = True
  min_matches: int = 0

  def __post_init__(self):
    _check(
      self.intrinsics in ("auto", "ground_truth", "sparse", "none"),
      "database.intrinsics",
      self.intrinsics,
      "'auto', 'ground_truth', 'sparse' or 'none'",
    )


@dataclass(frozen=True)
class MappingConf:
  """Stage 5 (`verify_database`, `run_mapping`): geometric verification and COLMAP's mapper.

  mapper: "incremental" or "global" (GLOMAP); threshold_scale: COLMAP's pixel thresholds
  scaled to the image size ("auto"), by a number, or unchanged ("colmap"; see
  `mapping.pixel_thresholds`); retries: when the mapper makes no model, or its largest
  registers fewer than `retry_below` of the images, run it again with seed+1, ... and a
  relaxed initial pair (at most that many times; the best attempt is kept); min_motion:
  share of the image diagonal the matched points must move (median over a pair's inlier
  matches) in at least one verified pair, else the run stops before mapping with an error
  saying the camera does not move (`ddl_jax.sfm.motion`; 0: no check); motion_probe: the dense
  methods also measure it on a few frame pairs before matching and stop there (the same
  floor; `motion.probe_motion`); refine_intrinsics:
  refine known intrinsics too; mapper_options / verification_options:
  dotted-name overrides of pycolmap's IncrementalPipelineOptions (GlobalPipelineOptions) /
  TwoViewGeometryOptions, which win over the scaled thresholds (e.g.
  {'mapper.init_min_tri_angle': 8.0}).
  """

  mapper: str = "incremental"
  threshold_scale: str | float | None = "auto"
  retries: int = 2
  retry_below: float = 0.5
  min_motion: float = 0.007
  motion_probe: bool = True
  refine_intrinsics: bool = False
  mapper_options: Mapping[str, Any] | None = None
  verification_options: Mapping[str, Any] | None = None

  def __post_init__(self):
    _check(self.mapper in MAPPERS, "mapper", self.mapper, f"one of {MAPPERS}")
    _check_int("mapping retries", self.retries, 0)
    _check(
      isinstance(self.retry_below, (int, float)) and 0 <= self.retry_below <= 1,
      "mapping.retry_below",
      self.retry_below,
      "in [0, 1]",
    )
    m = self.min_motion
    _check(
      isinstance(m, (int, float)) and not isinstance(m, bool) and 0 <= m < 1,
      "mapping.min_motion",
      m,
      "a number in [0, 1)",
    )
    _check(isinstance(self.motion_probe, bool), "mapping.motion_probe", self.motion_probe, "a bool")
    s = self.threshold_scale
    _check(
      s in (None, "auto", "colmap") or (not isinstance(s, (str, bool)) and s > 0),
      "threshold_scale",
      s,
      "'auto', 'colmap' or a number > 0",
    )


@dataclass(frozen=True)
class ColmapSiftConf:
  """Method 'colmap_sift': COLMAP's own SIFT extraction, matching and verification.

  matcher: 'sequential' (overlap = the pair window) or 'exhaustive'; preset: 'default'
  (COLMAP's SIFT settings) or 'paper_dog' (the paper's DoG settings); extraction:
  dotted-name overrides of FeatureExtractionOptions (e.g. {'sift.peak_threshold': 1e-3}).
  """

  matcher: str = "sequential"
  preset: str = "default"
  max_num_features: int = 8192
  extraction: Mapping[str, Any] | None = None

  def __post_init__(self):
    _check(
      self.matcher in ("sequential", "exhaustive"),
      "colmap_sift.matcher",
      self.matcher,
      "'sequential' or 'exhaustive'",
    )
    _check(
      self.preset in ("default", "paper_dog"),
      "colmap_sift.preset",
      self.preset,
      "'default' or 'paper_dog'",
    )


_STAGES = {
  "keypoints": KeypointConf,
  "pairs": PairConf,
  "matching": MatchConf,
  "refine": RefineConf,
  "database": DatabaseConf,
  "mapping": MappingConf,
  "colmap_sift": ColmapSiftConf,
}
#: flat names that differ from the field's own: flat name -> (stage, field)
_RENAMED = {
  "keypoints": ("keypoints", "method"),
  "mapping_retries": ("mapping", "retries"),
  "colmap_matcher": ("colmap_sift", "matcher"),
  "colmap_preset": ("colmap_sift", "preset"),
  "colmap_extraction": ("colmap_sift", "extraction"),
  "refine": ("refine", "enabled"),
  **{
    f"refine_{f.name}": ("refine", f.name)
    for f in dataclasses.fields(RefineConf)
    if f.name != "enabled"
  },
}
_TOP = ("seed", "num_threads", "allow_gaps")
_NAMED = ("paper", "video")


def _flat_names() -> dict[str, tuple[str | None, str]]:
  """flat name -> (stage or None for the top level, field)."""
  renamed = {v: k for k, v in _RENAMED.items()}
  out: dict[str, tuple[str | None, str]] = {k: (None, k) for k in _TOP}
  for stage, cls in _STAGES.items():
    for f in dataclasses.fields(cls):
      out[renamed.get((stage, f.name), f.name)] = (stage, f.name)
  return out


@dataclass(frozen=True)
class SfMConf:
  """Every option of `run_sfm`, by stage; the defaults are `run_sfm`'s (see the module docs).

  seed: RANSAC, mapper and COLMAP's SIFT; num_threads: COLMAP's; allow_gaps: accept
  numbered frames with gaps (a subsampled sequence).
  """

  keypoints: KeypointConf = field(default_factory=KeypointConf)
  pairs: PairConf = field(default_factory=PairConf)
  matching: MatchConf = field(default_factory=MatchConf)
  refine: RefineConf = field(default_factory=RefineConf)
  database: DatabaseConf = field(default_factory=DatabaseConf)
  mapping: MappingConf = field(default_factory=MappingConf)
  colmap_sift: ColmapSiftConf = field(default_factory=ColmapSiftConf)
  seed: int = 0
  num_threads: int = 2
  allow_gaps: bool = False

  def __post_init__(self):
    for stage, cls in _STAGES.items():
      v = getattr(self, stage)
      if isinstance(v, Mapping):  # a dict of the stage's fields
        object.__setattr__(self, stage, _make(cls, v, stage))
      elif not isinstance(v, cls):
        raise ConfigError(f"SfMConf.{stage} must be a {cls.__name__} or a dict, got {v!r}")
    _check(_is_int(self.seed), "seed", self.seed, "an integer")
    _check_int("num_threads", self.num_threads, 1)

  def replace(self, **changes) -> SfMConf:
    """A copy with some fields changed; a stage given as a dict changes only those fields."""
    for stage, v in list(changes.items()):
      if stage in _STAGES and isinstance(v, Mapping):
        changes[stage] = _make(_STAGES[stage], v, stage, base=getattr(self, stage))
    return dataclasses.replace(self, **changes)

  def to_dict(self) -> dict:
    """Nested plain dict (by stage), as recorded in stats.json."""
    return dataclasses.asdict(self)

  def flat(self) -> dict:
    """Every option by its flat name (see the module docs)."""
    return {
      k: getattr(self, f) if stage is None else getattr(getattr(self, stage), f)
      for k, (stage, f) in _flat_names().items()
    }

  @classmethod
  def from_flat(cls, options: Mapping[str, Any], base: SfMConf | None = None) -> SfMConf:
    """`base` (default `SfMConf()`) with the options given by flat name (e.g. `window`,
    `keypoints`, `grid_step`, `mapping_retries`: `run_sfm`'s former keyword arguments)."""
    names = _flat_names()
    bad = sorted(k for k in options if k not in names)
    if bad:
      raise ConfigError(f"unknown SfM option(s) {bad}; known: {sorted(names)}")
    base = base or cls()
    top, stages = {}, {}
    for k, v in options.items():
      stage, f = names[k]
      if stage is None:
        top[f] = v
      else:
        stages.setdefault(stage, {})[f] = v
    return base.replace(**top, **stages)

  @classmethod
  def named(cls, name: str, method: str = "dense") -> SfMConf:
    """The named conf `name` (`CONFS`) for `method` (its pair window may depend on it)."""
    if name not in _NAMED:
      raise ConfigError(f"SfM conf {name!r}: choose one of {sorted(_NAMED)}")
    if method not in METHODS:
      raise ConfigError(f"method must be one of {METHODS}, got {method!r}")
    return getattr(cls, name)(method)

  @classmethod
  def paper(cls, method: str = "dense") -> SfMConf:
    """The paper's protocol (`eval.py`'s `:sfm,paper`): run_sfm's defaults, and COLMAP's
    SIFT with the paper's DoG settings (its defaults find almost no features on
    texture-scarce frames)."""
    return cls(colmap_sift=ColmapSiftConf(preset="paper_dog"))

  @classmethod
  def video(cls, method: str = "dense") -> SfMConf:
    """Videos (the demo's, the one-command reconstruction's settings): a 2-px grid of source
    points, pairs at most 19 frames apart matched both ways (dense methods), each frame's
    ending where its matches fall below 0.6 of the nearest pair's (`window_falloff`): a
    slowly moving camera keeps the whole window, so the mapper's initial pair has parallax,
    and a fast one only the frames it still overlaps (`benchmarks/sfm_geometry.py`). SIFT
    keeps its DoG keypoints, pairs at most 4 apart."""
    if method in ("dense", "dense_sift"):
      return cls.paper(method).replace(
        keypoints=dict(method="grid", grid_step=2),
        pairs=dict(window=19, bidirectional=True),
        matching=dict(window_falloff=0.6),
      )
    return cls.paper(method).replace(pairs=dict(window=4))


def _make(cls, values: Mapping[str, Any], stage: str, base=None):
  names = {f.name for f in dataclasses.fields(cls)}
  bad = sorted(k for k in values if k not in names)
  if bad:
    raise ConfigError(f"{stage}: unknown option(s) {bad}; {cls.__name__} has {sorted(names)}")
  return dataclasses.replace(base, **values) if base is not None else cls(**values)


#: the named confs of the dense method (`SfMConf.named(name, method)` for another method)
CONFS = {"paper": SfMConf.paper(), "video": SfMConf.video()}
