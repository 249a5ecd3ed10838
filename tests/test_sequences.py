"""ddl_jax.sequences: one frame list for training and SfM, and errors that name the file."""

import ast
import re
import shutil
from pathlib import Path

import cv2
import h5py
import numpy as np
import pycolmap
import pytest
from data_helpers import make_sequence

import ddl_jax
from ddl_jax import sfm
from ddl_jax.data.colmap import load_sequence
from ddl_jax.errors import SequenceError
from ddl_jax.sequences import (
  find_sequence_dirs,
  image_size,
  list_frames,
  list_images,
  load_ground_truth,
  load_image,
  load_mask,
  natural_sort_key,
  read_image,
  read_mask,
  read_sparse_model,
)

# frames the COLMAP model registers: mixed-case extensions, a sub-folder
REGISTERED = ["00000000.png", "00000001.PNG", "00000002.Jpg", "left/00000000.png", "left/01.TIFF"]


def _write(path: Path, shape=(64, 96)):
  path.parent.mkdir(parents=True, exist_ok=True)
  img = np.random.default_rng(len(str(path))).integers(0, 256, (*shape, 3), dtype=np.uint8)
  assert cv2.imwrite(str(path), img)


def test_natural_order():
  names = ["frame10.PNG", "a.png", "1.png", "Frame2.png", "a/10.png", "01.png", "A.png", "a/9.png"]
  names.append("frame1.jpg")
  assert sorted(names, key=natural_sort_key) == [
    "01.png",
    "1.png",
    "a/9.png",
    "a/10.png",
    "A.png",
    "a.png",
    "frame1.jpg",
    "Frame2.png",
    "frame10.PNG",
  ]


def test_training_and_sfm_read_the_same_frames(tmp_path):
  gt = make_sequence(tmp_path, n_frames=5, image_names=REGISTERED, mask=None)
  d = gt["dir"]
  _write(d / "images" / "right" / "00000000.png")  # a frame COLMAP did not register
  _write(d / "images" / ".cache" / "00000009.png")  # hidden folder: not a frame
  (d / "images" / "._00000003.png").write_bytes(b"resource fork")  # hidden file: not a frame
  (d / "images" / "notes.txt").write_text("not an image")
  frames = list_frames(d)
  assert frames == REGISTERED[:3] + ["left/00000000.png", "left/01.TIFF", "right/00000000.png"]
  # the listing the SfM stages and evaluation use (with its completeness checks) is the same
  assert list_images(d) == frames
  # training: the registered frames, in that order, numbered by their rank in it
  seq = load_sequence(d)
  assert list(seq.names) == [n for n in frames if n in REGISTERED]
  assert [frames[k] for k in seq.frame_numbers] == list(seq.names)
  # an SfM stage processes exactly those frames
  kp = sfm.extract_keypoints(d, tmp_path / "kp.h5")
  stored = []
  with h5py.File(kp, "r") as f:
    f.visititems(
      lambda k, v: stored.append(k[: -len("/keypoints")]) if k.endswith("/keypoints") else None
    )
  assert sorted(stored, key=natural_sort_key) == frames


def test_corrupt_image_names_the_file(tmp_path):
  gt = make_sequence(tmp_path, n_frames=3, mask=None)
  d, name = gt["dir"], gt["names"][1]
  bad = d / "images" / name
  bad.write_bytes(b"not a png")
  assert list_frames(d) == gt["names"]  # listed: it has an image's name
  for read in (lambda: read_image(bad), lambda: load_image(d, name), lambda: load_sequence(d)):
    with pytest.raises(SequenceError, match=re.escape(str(bad))) as err:
      read()
    assert "corrupt" in str(err.value)
  bad.unlink()
  with pytest.raises(SequenceError, match=re.escape(str(bad))) as err:
    load_image(d, name)
  assert "no such file" in str(err.value)


def test_missing_images_folder_names_it(tmp_path):
  gt = make_sequence(tmp_path, n_frames=2, mask=None)
  d = gt["dir"]
  shutil.rmtree(d / "images")
  for read in (
    lambda: list_frames(d),
    lambda: list_images(d),
    lambda: load_sequence(d),
    lambda: sfm.extract_keypoints(d, tmp_path / "kp.h5"),
  ):
    with pytest.raises(SequenceError, match=re.escape(str(d / "images"))):
      read()
  (d / "images").mkdir()
  (d / "images" / "readme.txt").write_text("no frames here")
  with pytest.raises(SequenceError, match="contains no images"):
    list_frames(d)


def test_frame_of_another_size_names_the_file(tmp_path):
  gt = make_sequence(tmp_path, n_frames=3, mask=None)
  d, names = gt["dir"], gt["names"]
  odd = d / "images" / names[2]
  cv2.imwrite(str(odd), np.zeros((32, 48, 3), np.uint8))
  with pytest.raises(SequenceError, match=re.escape(str(odd))):
    load_sequence(d)  # not the first frame: caught when it is loaded
  shape = image_size(d, names)
  assert shape == (64, 96) and load_image(d, names[0], shape).shape == (64, 96, 3)
  with pytest.raises(SequenceError, match=re.escape(str(odd)) + ".* 48x32 .* 96x64"):
    load_image(d, names[2], shape)


def test_gaps_are_checked_per_folder(tmp_path):
  d = tmp_path / "seq"
  for n in ("a/0001.png", "a/0002.png", "b/0001.png", "b/0003.png", "b/0005.png", "c/0004.png"):
    _write(d / "images" / n, (8, 8))
  assert list_images(d) == list_frames(d)  # b: a regular step of 2 is no gap
  _write(d / "images" / "a" / "0004.png", (8, 8))
  with pytest.raises(SequenceError, match=re.escape(str(d / "images" / "a")) + ".*0003.png"):
    list_images(d)
  assert list_images(d, allow_gaps=True) == list_frames(d)
  assert len(list_frames(d)) == 7


def test_ground_truth(tmp_path):
  path = tmp_path / "ground_truth.npz"
  assert load_ground_truth(tmp_path) is None
  with pytest.raises(SequenceError, match=re.escape(str(path))):
    load_ground_truth(tmp_path, required=True)
  poses = np.tile(np.eye(3, 4), (2, 1, 1))
  np.savez(path, K=np.eye(3), cam_from_world=poses, names=np.array(["a.png", "b.png"]))
  gt = load_ground_truth(tmp_path)
  assert gt["names"] == ["a.png", "b.png"] and gt["K"].shape == (3, 3)
  np.testing.assert_array_equal(gt["cam_from_world"], poses)
  np.savez(path, K=np.eye(3), cam_from_world=poses[:1], names=np.array(["a.png", "b.png"]))
  with pytest.raises(SequenceError, match=r"\(2, 3, 4\)"):
    load_ground_truth(tmp_path)
  np.savez(path, cam_from_world=poses, names=np.array(["a.png", "b.png"]))
  with pytest.raises(SequenceError, match="no 'K'"):
    load_ground_truth(tmp_path)
  path.write_bytes(b"garbage")
  with pytest.raises(SequenceError, match=re.escape(str(path))):
    load_ground_truth(tmp_path)
  # SfM's completeness check reads the same file
  _write(tmp_path / "images" / "a.png", (8, 8))
  with pytest.raises(SequenceError, match=re.escape(str(path))):
    list_images(tmp_path)


def test_mask(tmp_path):
  assert read_mask(tmp_path) is None and load_mask(tmp_path, (4, 6)).all()
  m = np.zeros((4, 6), np.uint8)
  m[1:3, 2:5] = 255
  cv2.imwrite(str(tmp_path / "mask.png"), m)
  np.testing.assert_array_equal(read_mask(tmp_path, (4, 6)), m // 255)
  np.testing.assert_array_equal(load_mask(tmp_path, (4, 6)), m > 0)
  with pytest.raises(SequenceError, match="mask.png"):
    read_mask(tmp_path, (5, 6))
  (tmp_path / "mask.png").write_bytes(b"garbage")
  with pytest.raises(SequenceError, match="mask.png"):
    load_mask(tmp_path, (4, 6))


def test_sparse_model_errors(tmp_path):
  with pytest.raises(SequenceError, match="does not exist"):
    read_sparse_model(tmp_path / "nope")
  empty = tmp_path / "sparse" / "0"
  empty.mkdir(parents=True)
  pycolmap.Reconstruction().write(str(empty))
  with pytest.raises(SequenceError, match=re.escape(str(empty)) + ".*no registered image"):
    read_sparse_model(empty)


def test_find_sequence_dirs(tmp_path):
  for name in ("s10", "s2", "notes"):
    (tmp_path / name).mkdir()
  for name in ("s10", "s2"):
    (tmp_path / name / "images").mkdir()
  assert [p.name for p in find_sequence_dirs(tmp_path)] == ["s2", "s10"]
  assert find_sequence_dirs(tmp_path / "s2") == [tmp_path / "s2"]
  with pytest.raises(SequenceError, match="no sequence folder"):
    find_sequence_dirs(tmp_path / "notes")


def test_sequences_and_geometry_are_leaves():
  """They import no ddl_jax module but ddl_jax.errors (function-level imports included)."""
  pkg = Path(ddl_jax.__file__).parent
  for module in ("sequences.py", "geometry.py"):
    found = set()
    for node in ast.walk(ast.parse((pkg / module).read_text())):
      if isinstance(node, ast.Import):
        found |= {a.name for a in node.names}
      elif isinstance(node, ast.ImportFrom):
        found.add("." * node.level + (node.module or ""))
    assert {m for m in found if m.startswith(("ddl_jax", "."))} == {"ddl_jax.errors"}, module


def test_model_without_points_is_read_but_not_trained_on(tmp_path):
  gt = make_sequence(tmp_path, n_frames=2, mask=None)
  model = gt["dir"] / "sparse" / "0"
  rec = pycolmap.Reconstruction(str(model))
  for pid in list(rec.points3D):
    rec.delete_point3D(pid)
  rec.write(str(model))
  assert read_sparse_model(model).num_reg_images() == 2  # known poses and cameras only
  with pytest.raises(SequenceError, match=re.escape(str(model)) + ".*no 3D point"):
    load_sequence(gt["dir"])
