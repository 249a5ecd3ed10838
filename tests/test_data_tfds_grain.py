"""TFDS ``sfm_pairs`` build/read round trip and the Grain pipeline (determinism, resume,
sharding, workers, homography mixing, batch contents)."""

import dataclasses

import numpy as np
import pytest
from absl import flags
from data_helpers import expected_observations, make_sequence

from ddl_jax.data import build
from ddl_jax.data.augment import AugmentConfig
from ddl_jax.data.colmap import load_sequence, load_sequences
from ddl_jax.data.pipeline import PipelineConfig, train_dataset, train_loader
from ddl_jax.data.tfds_sfm_pairs import load_tfds_sequences
from ddl_jax.errors import SequenceError

flags.FLAGS.mark_as_parsed()  # grain worker processes need parsed absl flags

CFG = PipelineConfig(batch_size=3, sampling_size=12, adjacent_range=(1, 4), augment=AugmentConfig())


@pytest.fixture(scope="module")
def built(tmp_path_factory):
  root = tmp_path_factory.mktemp("tfds")
  gts = {
    name: make_sequence(root / "seqs", name, n_frames=n, seed=s, fmt=fmt)
    for name, n, s, fmt in (("alpha", 6, 1, "bin"), ("beta", 4, 2, "txt"), ("gamma", 5, 3, "bin"))
  }
  assert (
    build.main(
      [
        "--manual_dir",
        str(root / "seqs"),
        "--data_dir",
        str(root / "out"),
        "--validation_sequences",
        "beta",
      ]
    )
    == 0
  )
  return root, gts


def close(it):
  if hasattr(it, "close"):
    it.close()


def take(it, n):
  return [next(it) for _ in range(n)]


def assert_batches_equal(a, b):
  assert len(a) == len(b)
  for x, y in zip(a, b):
    assert x.keys() == y.keys()
    for k in x:
      np.testing.assert_array_equal(x[k], y[k], err_msg=k)


def batches_differ(a, b):
  return any(not np.array_equal(x[k], y[k]) for x, y in zip(a, b) for k in x)


def test_tfds_round_trip(built):
  root, gts = built
  train = load_tfds_sequences(root / "out", "train")
  val = load_tfds_sequences(root / "out", "validation")
  assert [s.name for s in train] == ["alpha", "gamma"] and [s.name for s in val] == ["beta"]
  for seq in train + val:
    ref = load_sequence(root / "seqs" / seq.name)
    assert seq.names == ref.names and seq.camera_models == ref.camera_models
    for field in (
      "frame_numbers",
      "cam_from_world",
      "K",
      "camera_params",
      "mask",
      "points3d",
      "point_ids",
      "obs_offsets",
      "obs_point",
      "obs_xy",
      "obs_depth",
    ):
      np.testing.assert_array_equal(getattr(seq, field), getattr(ref, field), err_msg=field)
    np.testing.assert_allclose(
      seq.cam_from_world, gts[seq.name]["poses"], atol=1e-12
    )  # via quaternions
    for k in range(seq.num_frames):
      np.testing.assert_array_equal(seq.image(k), gts[seq.name]["images"][k])
    assert seq.meta == ref.meta
  with pytest.raises(SequenceError, match="split"):
    load_tfds_sequences(root / "out", "test")
  # the same build again is reused; the same config name with other options is refused
  assert (
    build.main(
      [
        "--manual_dir",
        str(root / "seqs"),
        "--data_dir",
        str(root / "out"),
        "--validation_sequences",
        "beta",
      ]
    )
    == 0
  )
  with pytest.raises(SequenceError, match="other options"):
    build.main(
      ["--manual_dir", str(root / "seqs"), "--data_dir", str(root / "out"), "--downsample", "2"]
    )


def test_batches_fixed_shapes_and_correct_correspondences(built):
  root, gts = built
  seqs = load_tfds_sequences(root / "out", "train")
  cfg = PipelineConfig(
    batch_size=4, sampling_size=40, adjacent_range=(1, 4), augment=None, random_swap=True
  )
  it = iter(train_loader(seqs, cfg, seed=0, shard_index=0, shard_count=1))
  # Rounded expected projections of every sequence: {(seq, frame, pid): (x, y)}.
  exp = {}
  for s in seqs:
    for (k, pid), xy in expected_observations(gts[s.name], 64, 96, gts[s.name]["mask"]).items():
      exp[(s.name, k, pid)] = tuple(int(v) for v in np.floor(np.array(xy) + 0.5))
  images = {
    (s.name, k): gts[s.name]["images"][k].tobytes() for s in seqs for k in range(s.num_frames)
  }
  for batch in take(it, 4):
    assert batch["image_src"].shape == batch["image_tgt"].shape == (4, 64, 96, 3)
    assert batch["points_src"].shape == batch["points_tgt"].shape == (4, 40, 2)
    assert batch["valid"].shape == (4, 40) and batch["mask_src"].shape == (4, 64, 96)
    assert batch["image_src"].dtype == np.uint8 and batch["points_src"].dtype == np.int32
    assert batch["valid"].dtype == bool and batch["mask_tgt"].dtype == np.uint8
    for b in range(4):
      src = [key for key, v in images.items() if v == batch["image_src"][b].tobytes()]
      tgt = [key for key, v in images.items() if v == batch["image_tgt"][b].tobytes()]
      assert len(src) == len(tgt) == 1 and src[0][0] == tgt[0][0]
      (name, i), (_, j) = src[0], tgt[0]
      assert 1 <= abs(i - j) <= 4
      pids = {pid for (n, k, pid) in exp if n == name and k == i} & {
        pid for (n, k, pid) in exp if n == name and k == j
      }
      truth = {(exp[(name, i, p)], exp[(name, j, p)]) for p in pids}
      v = batch["valid"][b]
      assert v.sum() == min(40, len(pids)) > 0
      got = {
        (tuple(p), tuple(q))
        for p, q in zip(batch["points_src"][b][v].tolist(), batch["points_tgt"][b][v].tolist())
      }
      assert got <= truth
      assert not batch["points_src"][b][~v].any()
  close(it)


@pytest.fixture(scope="module")
def memory_seqs(built):
  root, _ = built
  return load_sequences([root / "seqs" / "alpha", root / "seqs" / "gamma"])


def test_grain_determinism(memory_seqs):
  def run(seed):
    it = iter(train_loader(memory_seqs, CFG, seed=seed, shard_index=0, shard_count=1))
    out = take(it, 4)
    close(it)
    return out

  a, b, c = run(0), run(0), run(1)
  assert_batches_equal(a, b)
  assert batches_differ(a, c)


def test_grain_resume_from_state(memory_seqs):
  it = iter(train_loader(memory_seqs, CFG, seed=5, shard_index=0, shard_count=1))
  take(it, 3)
  state = it.get_state()
  rest = take(it, 9)  # crosses epoch boundaries (few pairs)
  close(it)
  it2 = iter(train_loader(memory_seqs, CFG, seed=5, shard_index=0, shard_count=1))
  it2.set_state(state)
  assert_batches_equal(take(it2, 9), rest)
  close(it2)


def test_multiworker_stream_equals_in_process(built):
  """Worker processes (frames read lazily from ArrayRecord in each worker) yield exactly the
  in-process stream; the state of a multi-worker iterator is its own (restore it with the
  same num_workers)."""
  root, _ = built
  seqs = load_tfds_sequences(root / "out", "train")
  it0 = iter(train_loader(seqs, CFG, seed=2, shard_index=0, shard_count=1))
  ref = take(it0, 5)
  close(it0)
  cfg = dataclasses.replace(CFG, num_workers=2, worker_buffer_size=1)
  it = iter(train_loader(seqs, cfg, seed=2, shard_index=0, shard_count=1))
  got = take(it, 5)
  state = it.get_state()
  close(it)
  assert_batches_equal(got, ref)
  assert {"iterators_in_use_states"} <= set(state)


def test_per_host_sharding(memory_seqs):
  cfg = dataclasses.replace(CFG, augment=None)
  full = train_dataset(memory_seqs, cfg, seed=3, shard_index=0, shard_count=1)
  s0 = train_dataset(memory_seqs, cfg, seed=3, shard_index=0, shard_count=2)
  s1 = train_dataset(memory_seqs, cfg, seed=3, shard_index=1, shard_count=2)
  for k in range(6):
    assert_batches_equal([s0[k]], [full[2 * k]])
    assert_batches_equal([s1[k]], [full[2 * k + 1]])
  with pytest.raises(SequenceError, match="shard"):
    train_dataset(memory_seqs, cfg, seed=3, shard_index=2, shard_count=2)


def test_homography_mixing(memory_seqs):
  h, w, s = 64, 96, CFG.sampling_size

  def fake_homography(rng):
    img = np.full((h, w, 3), 7, np.uint8)
    pts = rng.integers(0, [w, h], size=(s, 2)).astype(np.int32)
    return {
      "image_src": img,
      "image_tgt": img,
      "points_src": pts,
      "points_tgt": pts,
      "valid": np.ones(s, bool),
      "mask_src": np.ones((h, w), np.uint8),
      "mask_tgt": np.ones((h, w), np.uint8),
      "homography": np.eye(3),
    }

  cfg = dataclasses.replace(CFG, homography_prob=0.5, augment=None)
  ds = train_dataset(
    memory_seqs, cfg, seed=0, shard_index=0, shard_count=1, homography_fn=fake_homography
  )
  kinds = [bool((ds[k]["image_src"] == 7).all()) for k in range(40)]
  assert 5 < sum(kinds) < 35
  assert kinds == [bool((ds[k]["image_src"] == 7).all()) for k in range(40)]
  assert "homography" not in ds[kinds.index(True)]

  def bad(rng):
    out = fake_homography(rng)
    out["points_src"] = out["points_src"][:3]
    return out

  cfg1 = dataclasses.replace(CFG, homography_prob=1.0)
  ds = train_dataset(memory_seqs, cfg1, seed=0, shard_index=0, shard_count=1, homography_fn=bad)
  with pytest.raises(SequenceError, match="points_src"):
    ds[0]


def test_pipeline_input_errors(built, memory_seqs, tmp_path):
  root, _ = built
  with pytest.raises(SequenceError, match="no frame pair"):
    train_dataset(
      memory_seqs, PipelineConfig(adjacent_range=(40, 50)), shard_index=0, shard_count=1
    )
  make_sequence(tmp_path, "big", n_frames=3, height=96, width=128)
  other = load_sequence(tmp_path / "big")
  with pytest.raises(SequenceError, match="different frame sizes"):
    train_dataset(memory_seqs + [other], CFG, shard_index=0, shard_count=1)
  with pytest.raises(SequenceError, match="sfm_pairs"):
    load_tfds_sequences(root / "out", "train", config_name="nope")


def test_build_cli_bad_sequence_is_a_clear_error_and_leaves_nothing(
  built, tmp_path, capsys, monkeypatch
):
  import shutil
  import tempfile

  root, _ = built
  scratch = tmp_path / "scratch"  # the process's temporary folder: nothing may stay there
  scratch.mkdir()
  monkeypatch.setattr(tempfile, "tempdir", str(scratch))
  seqs = tmp_path / "seqs"
  shutil.copytree(root / "seqs", seqs)
  frame = sorted((seqs / "gamma" / "images").iterdir())[1]
  frame.write_bytes(frame.read_bytes()[:50])
  fresh = tmp_path / "fresh"
  assert build.cli(["--manual_dir", str(seqs), "--data_dir", str(fresh)]) == 2
  err = capsys.readouterr().err
  assert f"cannot read image file {frame}" in err and "Traceback" not in err
  assert not fresh.exists()
  # into a data dir that holds another build: that build is kept, the failed one leaves no folder
  before = sorted(p.relative_to(root / "out") for p in (root / "out").rglob("*"))
  assert (
    build.cli(
      ["--manual_dir", str(seqs), "--data_dir", str(root / "out"), "--config_name", "broken"]
    )
    == 2
  )
  assert sorted(p.relative_to(root / "out") for p in (root / "out").rglob("*")) == before
  assert [s.name for s in load_tfds_sequences(root / "out", "train")] == ["alpha", "gamma"]
  assert list(scratch.iterdir()) == []
