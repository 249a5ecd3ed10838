"""ddl_jax.torch_pickle: PyTorch files read without torch, checked against torch.load itself."""

import collections
import os
import pickle
import zipfile

import numpy as np
import pytest
import torch

from ddl_jax import torch_pickle as TP


def _same(ref, got, path="obj"):
  """Structure and values of torch.load's result equal the numpy reader's; returns #tensors."""
  if isinstance(ref, torch.Tensor):
    assert isinstance(got, np.ndarray), path
    r = ref.detach()
    if r.dtype == torch.bfloat16:
      assert got.dtype.name == "bfloat16", path
      r, got = r.float(), got.astype(np.float32)
    r = r.numpy()
    assert r.dtype == got.dtype and r.shape == got.shape and got.flags.c_contiguous, path
    np.testing.assert_array_equal(got, r, err_msg=path)
    return 1
  if isinstance(ref, dict):
    assert type(got) is type(ref) and list(got) == list(ref), path
    return sum(_same(ref[k], got[k], f"{path}[{k!r}]") for k in ref)
  if isinstance(ref, (list, tuple)):
    assert type(got) is type(ref) and len(got) == len(ref), path
    return sum(_same(a, b, f"{path}[{i}]") for i, (a, b) in enumerate(zip(ref, got)))
  assert got == ref and type(got) is type(ref), (path, got, ref)
  return 0


def test_reads_the_original_checkpoint_as_torch_does(parity_dir):
  f = parity_dir / "fcdensenet_checkpoint.pt"
  ref = torch.load(f, map_location="cpu", weights_only=True)
  assert _same(ref, TP.load(f)) >= 287  # the state dict (and the optimizer's tensors)


@pytest.mark.parametrize("zip_format", [True, False], ids=["zip", "legacy"])
def test_both_file_formats_views_and_dtypes(tmp_path, zip_format):
  g = torch.Generator().manual_seed(0)
  base = torch.randn(6, 5, generator=g)
  obj = {
    "model": collections.OrderedDict(
      w=base,
      wt=base.t(),
      part=base[1:4, 2:],
      row=base[2],
      h=base.half(),
      bf=base.bfloat16(),
      d=base.double(),
      i=torch.arange(7),
      i32=torch.arange(4, dtype=torch.int32),
      u8=torch.arange(5, dtype=torch.uint8),
      b=base > 0,
      p=torch.nn.Parameter(torch.ones(3)),
      scalar=torch.tensor(3),
      empty=torch.zeros(0, 4),
    ),
    "epoch": 3,
    "history": [1.5, "x", (2, None)],
    "flag": True,
  }
  f = tmp_path / "c.pt"
  torch.save(obj, f, _use_new_zipfile_serialization=zip_format)
  assert zipfile.is_zipfile(f) == zip_format
  got = TP.load(f)
  assert _same(torch.load(f, weights_only=True), got) == 14
  # views of one storage are read once and stay consistent
  np.testing.assert_array_equal(got["model"]["wt"], got["model"]["w"].T)


def test_bad_files_are_clear_errors_and_run_no_code(tmp_path):
  with pytest.raises(FileNotFoundError, match="missing.pt"):
    TP.load(tmp_path / "missing.pt")
  good = tmp_path / "good.pt"
  torch.save({"w": torch.ones(100, 100)}, good)
  raw = good.read_bytes()
  for name, data in [
    ("truncated.pt", raw[: len(raw) // 2]),
    ("noise.pt", b"\x80\x04junk" * 50),
    ("empty.pt", b""),
  ]:
    (tmp_path / name).write_bytes(data)
    with pytest.raises(TP.TorchFileError, match=name):
      TP.load(tmp_path / name)
  # a storage shorter than its tensor (rewritten archive): refused, naming the file
  with zipfile.ZipFile(good) as z, zipfile.ZipFile(tmp_path / "short.pt", "w") as out:
    for n in z.namelist():
      data = z.read(n)
      out.writestr(n, data[:400] if n.endswith("/data/0") else data)
  with pytest.raises(
    TP.TorchFileError, match="short.pt: tensor .* reaches past its storage of 100"
  ):
    TP.load(tmp_path / "short.pt")
  legacy = tmp_path / "legacy.pt"
  torch.save({"w": torch.ones(100, 100)}, legacy, _use_new_zipfile_serialization=False)
  (tmp_path / "legacy_cut.pt").write_bytes(legacy.read_bytes()[:-100])
  with pytest.raises(TP.TorchFileError, match="legacy_cut.pt: truncated"):
    TP.load(tmp_path / "legacy_cut.pt")
  # a pickle that would run code when unpickled is refused before anything runs
  marker = tmp_path / "ran"

  class Evil:
    def __reduce__(self):
      return (os.system, (f"touch {marker}",))

  with zipfile.ZipFile(tmp_path / "evil.pt", "w") as z:
    z.writestr("archive/data.pkl", pickle.dumps({"w": Evil()}, protocol=2))
  with pytest.raises(TP.TorchFileError, match=r"refuses to load the global (posix|os)\.system"):
    TP.load(tmp_path / "evil.pt")
  assert not marker.exists()
  module = tmp_path / "module.pt"
  torch.save(torch.nn.Linear(2, 2), module)
  with pytest.raises(TP.TorchFileError, match="torch.nn.modules.linear.Linear"):
    TP.load(module)
