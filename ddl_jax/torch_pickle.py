"""Read PyTorch `torch.save` files into numpy arrays, without torch.

Both of PyTorch's on-disk formats are understood:

* the zip format (PyTorch >= 1.6's default): `PREFIX/data.pkl` holds the pickled object,
  whose tensors name their storages `PREFIX/data/KEY` (raw bytes in the byte order of
  `PREFIX/byteorder`, little-endian when absent);
* the legacy format (older PyTorch, or `_use_new_zipfile_serialization=False`): a magic
  number, a protocol version and system info, the pickled object, the list of storage
  keys, then each storage as an int64 element count followed by its raw bytes.

The unpickler resolves only an allow-list of globals (containers, PyTorch's tensor and
storage rebuild functions, numpy scalars and arrays), like `torch.load(weights_only=True)`:
a file that names any other global is refused, so reading never runs code from it.
Tensors become C-contiguous numpy arrays of the storage's dtype (bfloat16 via ml_dtypes).
"""

from __future__ import annotations

import collections
import io
import pickle
import struct
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from ddl_jax.errors import CheckpointError

_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
_LEGACY_PROTOCOL = 1001


class TorchFileError(CheckpointError):
  """The file is not a PyTorch file this reader can (or may safely) read."""


def _bfloat16():
  import ml_dtypes  # a jax dependency

  return np.dtype(ml_dtypes.bfloat16)


_STORAGE_DTYPES = {
  "DoubleStorage": np.float64,
  "FloatStorage": np.float32,
  "HalfStorage": np.float16,
  "LongStorage": np.int64,
  "IntStorage": np.int32,
  "ShortStorage": np.int16,
  "CharStorage": np.int8,
  "ByteStorage": np.uint8,
  "BoolStorage": np.bool_,
  "BFloat16Storage": _bfloat16,
  "UntypedStorage": np.uint8,
}


def _rebuild_tensor(storage: np.ndarray, offset, size, stride, *unused) -> np.ndarray:
  """A tensor of `storage` (its elements, 1-D) as a C-contiguous copy."""
  if not isinstance(storage, np.ndarray) or storage.ndim != 1:
    raise TorchFileError(f"a tensor's storage is a {type(storage).__name__}")
  size, stride, offset = tuple(int(s) for s in size), tuple(int(s) for s in stride), int(offset)
  if len(size) != len(stride) or any(s < 0 for s in size) or any(s < 0 for s in stride):
    raise TorchFileError(f"malformed tensor: size {size}, stride {stride}")
  if 0 in size:
    return np.zeros(size, storage.dtype)
  last = offset + sum((n - 1) * s for n, s in zip(size, stride))
  if offset < 0 or last >= storage.size:
    raise TorchFileError(
      f"tensor (offset {offset}, size {size}, stride {stride}) reaches "
      f"past its storage of {storage.size} elements"
    )
  item = storage.itemsize
  view = np.lib.stride_tricks.as_strided(
    storage[offset:], shape=size, strides=tuple(s * item for s in stride)
  )
  return np.array(view, order="C")


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None, state=None):
  return data


def _rebuild_from_type_v2(func, new_type, args, state):
  return func(*args)


class _TensorType:
  """`torch.Tensor` / `torch.nn.Parameter` as the `new_type` of `_rebuild_from_type_v2`."""


_ALLOWED = {
  ("collections", "OrderedDict"): collections.OrderedDict,
  ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,
  ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor,
  ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
  ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter,
  ("torch._tensor", "_rebuild_from_type_v2"): _rebuild_from_type_v2,
  ("torch", "Tensor"): _TensorType,
  ("torch.nn.parameter", "Parameter"): _TensorType,
  ("torch", "Size"): tuple,
  ("builtins", "set"): set,
  ("builtins", "frozenset"): frozenset,
  ("builtins", "tuple"): tuple,
  ("builtins", "list"): list,
  ("builtins", "dict"): dict,
  ("builtins", "complex"): complex,
  ("builtins", "slice"): slice,
  ("numpy", "dtype"): np.dtype,
  ("numpy", "ndarray"): np.ndarray,
}
try:  # numpy >= 2
  from numpy._core import multiarray as _multiarray
except ImportError:  # pragma: no cover - numpy 1.x
  from numpy.core import multiarray as _multiarray
for _m in ("numpy.core.multiarray", "numpy._core.multiarray"):
  _ALLOWED[(_m, "scalar")] = _multiarray.scalar
  _ALLOWED[(_m, "_reconstruct")] = _multiarray._reconstruct
for _name in _STORAGE_DTYPES:
  _ALLOWED[("torch", _name)] = _name  # resolved by persistent_load
  _ALLOWED[("torch.storage", _name)] = _name


class _Unpickler(pickle.Unpickler):
  def __init__(self, f, source: str, load_storage):
    super().__init__(f, encoding="utf-8")
    self._source, self._load_storage = source, load_storage

  def find_class(self, module, name):
    found = _ALLOWED.get((module, name))
    if found is None:
      raise TorchFileError(
        f"{self._source}: refuses to load the global {module}.{name} "
        f"(only tensors, containers and numbers are read)"
      )
    return found

  def persistent_load(self, pid):
    if not isinstance(pid, tuple) or not pid:
      raise TorchFileError(f"{self._source}: unexpected persistent id {pid!r}")
    kind = pid[0].decode("ascii") if isinstance(pid[0], bytes) else pid[0]
    if kind != "storage":
      raise TorchFileError(f"{self._source}: unsupported persistent id type {kind!r}")
    return self._load_storage(*pid[1:])


def _storage_type(t) -> np.dtype:
  """The dtype of a storage class name (`find_class` maps `torch.FloatStorage` to its name)."""
  if isinstance(t, str) and t in _STORAGE_DTYPES:
    d = _STORAGE_DTYPES[t]
    return np.dtype(d() if d is _bfloat16 else d)
  raise TorchFileError(f"unsupported storage type {t!r}")


def _read_zip(path: Path, z: zipfile.ZipFile) -> Any:
  names = z.namelist()
  pkls = [n for n in names if n.endswith("data.pkl") and n.count("/") == 1]
  if len(pkls) != 1:
    raise TorchFileError(
      f"{path}: a zip file but not a PyTorch checkpoint (no single "
      f"PREFIX/data.pkl among {len(names)} entries)"
    )
  prefix = pkls[0][: -len("data.pkl")]
  order = "little"
  if prefix + "byteorder" in names:
    order = z.read(prefix + "byteorder").decode("ascii").strip()
  cache: dict[str, np.ndarray] = {}

  def load_storage(storage_type, key, location, numel, *unused):
    dtype = _storage_type(storage_type)
    key = str(key)
    if key not in cache:
      try:
        raw = z.read(f"{prefix}data/{key}")
      except KeyError:
        raise TorchFileError(f"{path}: storage {key} is missing from the archive") from None
      if len(raw) % dtype.itemsize:
        raise TorchFileError(
          f"{path}: storage {key} has {len(raw)} bytes, not a multiple of its {dtype} element size"
        )
      stored = dtype.newbyteorder("<" if order == "little" else ">")
      cache[key] = np.frombuffer(raw, stored).astype(dtype)
    return cache[key]

  return _Unpickler(io.BytesIO(z.read(pkls[0])), str(path), load_storage).load()


def _read_legacy(path: Path, f) -> Any:
  def header(what):
    try:
      return pickle.load(f)
    except Exception as e:
      raise TorchFileError(f"{path}: not a PyTorch file (no {what}: {type(e).__name__})") from None

  if header("magic number") != _LEGACY_MAGIC:
    raise TorchFileError(f"{path}: not a PyTorch file (wrong magic number)")
  if header("protocol version") != _LEGACY_PROTOCOL:
    raise TorchFileError(f"{path}: unsupported legacy PyTorch protocol version")
  sys_info = header("system info")
  little = not isinstance(sys_info, dict) or sys_info.get("little_endian", True)
  storages: dict[str, np.ndarray] = {}

  def load_storage(storage_type, root_key, location, numel, view_metadata=None):
    dtype = _storage_type(storage_type)
    root = storages.setdefault(str(root_key), np.zeros(int(numel), dtype))
    if view_metadata is None:
      return root
    _, offset, size = view_metadata
    return root[int(offset) : int(offset) + int(size)]

  # Tensors are rebuilt while unpickling, but the storages' bytes follow the pickle: unpickle
  # once with zero-filled storages of the right sizes (to learn them and reach the bytes),
  # read the bytes, then unpickle again with the same function, now finding the real data.
  start = f.tell()
  try:
    _Unpickler(f, str(path), load_storage).load()
    keys = pickle.load(f)
  except TorchFileError:
    raise
  except Exception as e:
    raise TorchFileError(
      f"{path}: corrupt legacy PyTorch file ({type(e).__name__}: {str(e)[:200]})"
    ) from None
  for key in keys:
    placeholder = storages.get(str(key))
    if placeholder is None:
      raise TorchFileError(f"{path}: storage {key} is listed but never used")
    (n,) = struct.unpack("<q" if little else ">q", _read_exact(f, 8, path))
    if n != placeholder.size:
      raise TorchFileError(
        f"{path}: storage {key} has {n} elements, its tensors expect {placeholder.size}"
      )
    raw = _read_exact(f, n * placeholder.itemsize, path)
    dtype = placeholder.dtype
    stored = dtype.newbyteorder("<" if little else ">")
    storages[str(key)] = np.frombuffer(raw, stored).astype(dtype)
  f.seek(start)
  return _Unpickler(f, str(path), load_storage).load()


def _read_exact(f, n: int, path: Path) -> bytes:
  b = f.read(n)
  if len(b) != n:
    raise TorchFileError(f"{path}: truncated PyTorch file")
  return b


def load(path) -> Any:
  """`torch.load(path, weights_only=True)` without torch: tensors as numpy arrays.

  Raises:
    FileNotFoundError: no such file.
    TorchFileError: not a PyTorch file, truncated or corrupt, or it names a global outside
      the allow-list (see the module docstring).
  """
  path = Path(path)
  if not path.is_file():
    raise FileNotFoundError(f"{path}: no such file")
  try:
    if zipfile.is_zipfile(path):
      with zipfile.ZipFile(path) as z:
        return _read_zip(path, z)
    with open(path, "rb") as f:
      return _read_legacy(path, f)
  except TorchFileError as e:
    if str(e).startswith(f"{path}:"):
      raise
    raise TorchFileError(f"{path}: {e}") from None  # e.g. a tensor's own checks
  except Exception as e:  # bad zip members, truncated pickles, malformed rebuild arguments
    raise TorchFileError(
      f"{path}: corrupt PyTorch file ({type(e).__name__}: {str(e)[:200]})"
    ) from None
