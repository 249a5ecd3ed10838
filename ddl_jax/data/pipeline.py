"""Grain input pipeline: random SfM pairs with sampled correspondences, in fixed-shape batches.

The pipeline works on a list of :class:`~ddl_jax.data.colmap.SfmSequence` objects, whether
they come from sequence folders in memory (:func:`ddl_jax.data.colmap.load_sequences`) or
from the TFDS ``sfm_pairs`` dataset (:func:`ddl_jax.data.tfds_sfm_pairs.load_tfds_sequences`,
frames decoded lazily from ArrayRecord files).

Structure (``grain`` 0.2.x)::

    MapDataset.range(num_pairs).seed(seed).shuffle()     # a new permutation every epoch
      .random_map(PairExampleFn)                         # rng from (seed, global index)
      .repeat(num_epochs)                                # None = forever
      [shard_index::shard_count]                         # per-host sharding
      .batch(B, drop_remainder=True).to_iter_dataset()
      .mp_prefetch(num_workers)                          # optional worker processes

Every element's randomness (pair choice through the shuffle, correspondence sampling,
source/target swap, zoom, augmentation, homography mixing) depends only on the seed and the
element's global index, so the stream is identical for any number of workers, and host
``h`` of ``n`` sees global elements ``h, h + n, h + 2n, ...``. The iterator of the returned
``IterDataset`` supports ``get_state()`` / ``set_state()`` for exact resume.

Grain worker processes need absl flags to be parsed: run under ``absl.app.run`` or call
``absl.flags.FLAGS.mark_as_parsed()``; :func:`train_loader` does the latter when
``num_workers > 0`` and flags are not parsed yet.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import grain
import numpy as np

from ddl_jax.data.augment import AugmentConfig, Augmenter
from ddl_jax.data.colmap import SfmSequence
from ddl_jax.data.pairs import (
  EXAMPLE_KEYS,
  build_pair_list,
  check_example,
  common_points,
  make_pair_example,
  rim_distance,
  rim_weights,
  round_points,
  sample_correspondences,
  zoom_about_centre,
  zoom_points,
)
from ddl_jax.errors import SequenceError


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
  """Training input options.

  Attributes:
    batch_size: examples per batch (per host).
    sampling_size: correspondences per pair per step (paper: 10), padded with ``valid=False``.
    adjacent_range: inclusive frame-interval range of pairs (paper: 1 to 50).
    min_common: minimum common points for a pair to be used.
    random_swap: randomly exchange source and target.
    augment: photometric augmentation options, ``None`` = off.
    homography_prob: probability that an element is a homographic pair from
      ``homography_fn`` instead of an SfM pair.
    rim_band, rim_weight: correspondences of an SfM pair whose source or target lies less
      than ``rim_band`` px from the field-of-view rim (the sequence's mask; see
      :func:`~ddl_jax.data.pairs.rim_distance`) are drawn ``rim_weight`` times as often as
      the others. ``rim_band = 0`` (default) = uniform sampling.
    zoom_prob, zoom_max: with probability ``zoom_prob`` the target frame of an SfM pair is
      magnified about its centre by a factor drawn log-uniformly in ``[1, zoom_max]`` with the
      rim kept in place (:func:`~ddl_jax.data.pairs.zoom_about_centre`); its correspondences
      move with it and those pushed out of the field of view are dropped (scale
      augmentation; default off).
    num_workers: grain worker processes (0 = in the main process).
    worker_buffer_size: batches buffered per worker.
    read_threads: threads of the in-process prefetch.
  """

  batch_size: int = 8
  sampling_size: int = 10
  adjacent_range: tuple[int, int] = (1, 50)
  min_common: int = 1
  random_swap: bool = True
  augment: AugmentConfig | None = None
  homography_prob: float = 0.0
  rim_band: float = 0.0
  rim_weight: float = 1.0
  zoom_prob: float = 0.0
  zoom_max: float = 1.0
  num_workers: int = 0
  worker_buffer_size: int = 2
  read_threads: int = 2

  @classmethod
  def from_config(cls, data, **override) -> PipelineConfig:
    """The options from a training config's `config.data` (a mapping, e.g. a ConfigDict).

    Every field of this class that `data` has is taken from it, cast to the field's type;
    `augment` may be a bool (`AugmentConfig()` or off) or a dict of `AugmentConfig` fields.
    Fields `data` lacks keep their defaults; `override` (e.g. a per-host `batch_size`) wins.
    """
    kw = {}
    for f in dataclasses.fields(cls):
      if f.name not in data:
        continue
      v = data[f.name]
      if f.name == "augment":
        if isinstance(v, AugmentConfig) or v is None:
          kw[f.name] = v
        elif isinstance(v, bool):
          kw[f.name] = AugmentConfig() if v else None
        else:
          kw[f.name] = AugmentConfig(**dict(v))
      elif isinstance(f.default, tuple):
        kw[f.name] = tuple(int(x) for x in v)
      else:
        kw[f.name] = type(f.default)(v)
    kw.update(override)
    return cls(**kw)


def check_same_size(sequences: Sequence[SfmSequence]) -> tuple[int, int]:
  """Common ``(H, W)`` of the sequences; raises :class:`SequenceError` if they differ."""
  sizes = {(s.height, s.width) for s in sequences}
  if len(sizes) != 1:
    detail = ", ".join(f"{s.name}: {s.height}x{s.width}" for s in sequences)
    raise SequenceError(
      f"sequences have different frame sizes ({detail}); process them with "
      "ProcessingConfig(target_size=(H, W)) to batch them together"
    )
  return sizes.pop()


class PairExampleFn:
  """Picklable grain ``random_map`` transform: pair-table index -> example dict.

  Args:
    sequences: the sequences; pairs: ``(K, 4)`` rows ``(seq, i, j, n_common)``.
    config: pipeline options.
    homography_fn: optional ``rng -> example`` producing a homographic pair (one example,
      no batch axis, same H, W and sampling size).
  """

  def __init__(
    self,
    sequences: Sequence[SfmSequence],
    pairs: np.ndarray,
    config: PipelineConfig,
    homography_fn: Callable[[np.random.Generator], dict] | None = None,
  ):
    self.sequences = list(sequences)
    self.pairs = np.asarray(pairs, np.int64)
    self.config = config
    self.homography_fn = homography_fn
    self.augment = Augmenter(config.augment) if config.augment is not None else None
    self.height, self.width = check_same_size(self.sequences)
    if config.homography_prob > 0 and homography_fn is None:
      raise SequenceError("homography_prob > 0 needs a homography_fn")
    if not (config.rim_band >= 0 and config.rim_weight > 0):
      raise SequenceError(
        f"rim_band must be >= 0 and rim_weight > 0, got {config.rim_band!r} "
        f"and {config.rim_weight!r}"
      )
    if not (0 <= config.zoom_prob <= 1 and config.zoom_max >= 1):
      raise SequenceError(
        f"zoom_prob must be in [0, 1] and zoom_max >= 1, got {config.zoom_prob!r} "
        f"and {config.zoom_max!r}"
      )
    self.rim_dist = None
    if config.rim_band > 0 and config.rim_weight != 1:
      self.rim_dist = [rim_distance(s.mask) for s in self.sequences]

  def __call__(self, index, rng: np.random.Generator) -> dict:
    cfg = self.config
    use_h = cfg.homography_prob > 0 and rng.random() < cfg.homography_prob
    if use_h:
      ex = self.homography_fn(rng)
      ex = {k: np.asarray(ex[k]) for k in EXAMPLE_KEYS if k in ex}
      check_example(ex, self.height, self.width, cfg.sampling_size, "homography_fn output")
      return ex
    s, i, j, _ = (int(v) for v in self.pairs[int(index) % len(self.pairs)])
    if cfg.random_swap and rng.random() < 0.5:
      i, j = j, i
    seq = self.sequences[s]
    xy_i, xy_j, _ = common_points(seq, i, j)
    zoom = 1.0
    if cfg.zoom_prob > 0 and cfg.zoom_max > 1 and rng.random() < cfg.zoom_prob:
      zoom = float(np.exp(rng.uniform(0.0, np.log(cfg.zoom_max))))
      moved = zoom_points(xy_j, self.height, self.width, zoom)
      q = round_points(moved)
      keep = (q >= 0).all(1) & (q[:, 0] < self.width) & (q[:, 1] < self.height)
      keep[keep] = seq.mask[q[keep, 1], q[keep, 0]] > 0
      if keep.any():
        xy_i, xy_j = xy_i[keep], moved[keep]
      else:  # every correspondence would leave the field of view: no zoom for this pair
        zoom = 1.0
    weights = None
    if self.rim_dist is not None:
      weights = rim_weights(self.rim_dist[s], xy_i, xy_j, cfg.rim_band, cfg.rim_weight)
    pts = sample_correspondences(xy_i, xy_j, cfg.sampling_size, rng, weights)
    ex = make_pair_example(seq, i, j, cfg.sampling_size, rng, augment=self.augment, points=pts)
    if zoom > 1.0:
      ex["image_tgt"] = zoom_about_centre(ex["image_tgt"], seq.mask, zoom)
    return ex


class HomographyPairs:
  """Picklable ``rng -> example`` drawing a random photo and a homographic pair of it.

  Uses ``ddl_jax.data.homography.sample_homographic_pair(image, rng, height, width,
  sampling_size)`` unless ``sample_fn`` (same signature) is given.

  Args:
    images: list of ``(h, w, 3)`` uint8 RGB photos (any sizes).
    height, width: output size; sampling_size: S.
  """

  def __init__(
    self,
    images: Sequence[np.ndarray],
    height: int,
    width: int,
    sampling_size: int,
    sample_fn: Callable | None = None,
  ):
    if len(images) == 0:
      raise SequenceError("HomographyPairs needs at least one image")
    self.images = list(images)
    self.height, self.width, self.sampling_size = int(height), int(width), int(sampling_size)
    self.sample_fn = sample_fn

  def __call__(self, rng: np.random.Generator) -> dict:
    fn = self.sample_fn
    if fn is None:
      from ddl_jax.data.homography import sample_homographic_pair as fn  # lazy: other module
    image = self.images[int(rng.integers(len(self.images)))]
    return fn(image, rng, self.height, self.width, self.sampling_size)


def _default_shard(shard_index: int | None, shard_count: int | None) -> tuple[int, int]:
  if shard_index is None or shard_count is None:
    import jax

    shard_index = jax.process_index() if shard_index is None else shard_index
    shard_count = jax.process_count() if shard_count is None else shard_count
  if not 0 <= shard_index < shard_count:
    raise SequenceError(f"bad shard {shard_index} of {shard_count}")
  return int(shard_index), int(shard_count)


def train_dataset(
  sequences: Sequence[SfmSequence],
  config: PipelineConfig = PipelineConfig(),
  *,
  seed: int = 0,
  num_epochs: int | None = None,
  shard_index: int | None = None,
  shard_count: int | None = None,
  homography_fn: Callable[[np.random.Generator], dict] | None = None,
  pairs: np.ndarray | None = None,
) -> grain.MapDataset:
  """Unbatched stream of training examples (this host's shard).

  Args:
    sequences: processed sequences (same frame size).
    config: pipeline options.
    seed: the single seed of the whole stream (0 <= seed < 2**32).
    num_epochs: passes over the pair list; ``None`` = infinite.
    shard_index, shard_count: host shard; default ``jax.process_index()`` / ``process_count()``.
    homography_fn: optional ``rng -> example`` mixed in with ``config.homography_prob``.
    pairs: optional precomputed pair table from :func:`build_pair_list`.
  Returns:
    ``grain.MapDataset`` of example dicts (see CONVENTIONS.md, without the batch axis).
  Raises:
    SequenceError: no candidate pair, different frame sizes, bad shard.
  """
  if pairs is None:
    pairs = build_pair_list(sequences, config.adjacent_range, config.min_common)
  if len(pairs) == 0:
    names = ", ".join(s.name for s in sequences)
    raise SequenceError(
      f"no frame pair with common points within adjacent_range "
      f"{config.adjacent_range} in sequences [{names}]"
    )
  fn = PairExampleFn(sequences, pairs, config, homography_fn)
  shard_index, shard_count = _default_shard(shard_index, shard_count)
  ds = grain.MapDataset.range(len(pairs)).seed(int(seed)).shuffle().random_map(fn)
  ds = ds.repeat(num_epochs)
  if shard_count > 1:
    ds = ds[shard_index::shard_count]
  return ds


def train_loader(
  sequences: Sequence[SfmSequence],
  config: PipelineConfig = PipelineConfig(),
  *,
  seed: int = 0,
  num_epochs: int | None = None,
  shard_index: int | None = None,
  shard_count: int | None = None,
  homography_fn: Callable[[np.random.Generator], dict] | None = None,
  pairs: np.ndarray | None = None,
) -> grain.IterDataset:
  """Batched, optionally multi-process, checkpointable training input.

  ``it = iter(train_loader(...))``; ``next(it)`` is a dict of ``(B, ...)`` arrays in the
  CONVENTIONS.md batch format; ``it.get_state()`` / ``it.set_state(state)`` save and restore
  the exact position. Arguments as :func:`train_dataset`.

  The batch stream is the same for any ``num_workers``, but the iterator state's format
  depends on it: restore a state with the same ``num_workers`` (and seed, sequences, config).
  """
  ds = train_dataset(
    sequences,
    config,
    seed=seed,
    num_epochs=num_epochs,
    shard_index=shard_index,
    shard_count=shard_count,
    homography_fn=homography_fn,
    pairs=pairs,
  )
  # Batch on the MapDataset: worker processes then receive whole batches (round robin),
  # so the batch stream does not depend on the number of workers.
  ds = ds.batch(config.batch_size, drop_remainder=True)
  it = ds.to_iter_dataset(
    grain.ReadOptions(
      num_threads=max(1, config.read_threads), prefetch_buffer_size=max(1, 2 * config.read_threads)
    )
  )
  if config.num_workers > 0:
    from absl import flags

    if not flags.FLAGS.is_parsed():
      flags.FLAGS.mark_as_parsed()
    it = it.mp_prefetch(
      grain.MultiprocessingOptions(
        num_workers=config.num_workers, per_worker_buffer_size=config.worker_buffer_size
      )
    )
  return it
