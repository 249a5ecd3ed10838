import os
from pathlib import Path

import numpy as np
import pytest

from ddl_jax.configs import TINY_MODEL

# One persistent XLA compilation cache for the whole run (pytest-xdist workers and the
# subprocesses tests start share it), so identical programs compile once.
os.environ.setdefault(
  "JAX_COMPILATION_CACHE_DIR",
  str(Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax_cache"),
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
# XLA's CPU backend without LLVM's optimisation passes, in the workers and in the subprocesses the
# tests start: the tests' programs are small, so compiling them is most of the suite's time.
# DDL_TEST_XLA_OPT=1 runs the suite at XLA's default.
if os.environ.get(
  "DDL_TEST_XLA_OPT"
) != "1" and "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
  os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"
  ).strip()

# Reference vectors of the original PyTorch implementation (see
# tests/data/original_parity/README.md). DDL_PARITY_DIR overrides the location.
PARITY = Path(
  os.environ.get("DDL_PARITY_DIR", Path(__file__).resolve().parent / "data" / "original_parity")
)


@pytest.fixture(scope="session")
def parity_dir():
  if not PARITY.is_dir():
    pytest.fail(f"parity test data not found at {PARITY}; set DDL_PARITY_DIR")
  return PARITY


def nchw_to_nhwc(a):
  return np.ascontiguousarray(np.moveaxis(a, -3, -1))


def to_2d(l, width):
  l = np.asarray(l)
  if l.ndim >= 1 and l.shape[-1] == 1 and l.ndim == 3:
    l = l[..., 0]
  return np.stack([l % width, l // width], -1).astype(np.float32)


TINY = dict(TINY_MODEL)  # the tiny network (ddl_jax.configs.TINY_MODEL)


@pytest.fixture(scope="session")
def tiny_model():
  """A tiny FCDenseNet (stride 4, 16-d descriptors) and its variables, shared by tests."""
  import ddl_jax

  model = ddl_jax.FCDenseNet(**TINY)
  return model, ddl_jax.init_variables(model, seed=1)


@pytest.fixture(scope="session")
def toy_seq(tmp_path_factory):
  """8 frames, 96x128, textured box interior with known poses/depth/K (`sfm_toy`)."""
  from sfm_toy import write_toy_sequence

  return write_toy_sequence(tmp_path_factory.mktemp("toy") / "seq", seed=0, frames=8)


@pytest.fixture(scope="session")
def oracle_run(toy_seq, tmp_path_factory):
  """(output folder, stats) of the dense pipeline with ground-truth position-code descriptors
  and the numpy matcher (`sfm_oracle`). Tests that change the folder work on a copy."""
  import time

  from sfm_oracle import ORACLE_CONF, oracle_kw

  from ddl_jax import sfm

  out = tmp_path_factory.mktemp("oracle") / "out"
  t0 = time.perf_counter()
  stats = sfm.run_sfm(toy_seq, out, conf=ORACLE_CONF, **oracle_kw(toy_seq))
  stats["_wall"] = time.perf_counter() - t0
  return out, stats


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory):
  """A folder for the quick training config's synthetic sequences (rendered once, on use)."""
  return tmp_path_factory.mktemp("synthetic_data")


@pytest.fixture(scope="session")
def quick_run(synth_root, tmp_path_factory):
  """One uninterrupted quick run (8 steps): the end-to-end test and the resume reference."""
  from train_helpers import quick_config

  from ddl_jax import train

  wd = tmp_path_factory.mktemp("quick_run")
  return wd, train.train_and_evaluate(quick_config(synth_root), wd)
