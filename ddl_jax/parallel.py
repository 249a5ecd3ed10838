"""Data parallelism: a 1-D device mesh, `jax.shard_map` of a step, batch sharding, `jax.distributed`.

A step `fn(state, batch) -> (state, outputs)` runs with the state replicated on every
device and the batch split along its first axis over the mesh axis `data`
(`data_parallel`). Inside it, collectives name that axis (`axis_name(mesh)`: BatchNorm
statistics, loss sums); on a single device the same function runs under plain `jit`, with
no axis and no collectives.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from ddl_jax.errors import ConfigError

AXIS = "data"


def make_mesh(devices=None) -> Mesh:
  """1-D mesh over all devices (all hosts) with axis name `data`."""
  devices = np.asarray(devices if devices is not None else jax.devices())
  return Mesh(devices.reshape(-1), (AXIS,))


def axis_name(mesh: Mesh) -> str | None:
  """The axis a step's collectives reduce over: `"data"`, or None on a single device."""
  return None if mesh.devices.size == 1 else AXIS


def data_parallel(fn, mesh: Mesh, *, donate_state: bool = False):
  """`jax.jit` of `fn(state, batch) -> (state, outputs)`: state replicated, batch sharded.

  On several devices `fn` runs under `jax.shard_map` (batch `P('data')`, everything else
  replicated; its outputs must be the same on every device, e.g. `psum`-ed); on one device
  it is jitted as it is. `donate_state`: the state's buffers are reused for the new state.
  """
  if mesh.devices.size > 1:
    fn = jax.shard_map(fn, mesh=mesh, in_specs=(P(), P(AXIS)), out_specs=(P(), P()))
  return jax.jit(fn, donate_argnums=(0,) if donate_state else ())


def replicate(tree, mesh: Mesh):
  """Place a pytree (e.g. the train state) replicated on every device of `mesh`.

  Always pass the state through this before the first step: the step's outputs are
  replicated `NamedSharding`s, and an input placed differently would make the second
  call compile the step again.
  """
  return jax.device_put(jax.tree_util.tree_map(jnp.asarray, tree), NamedSharding(mesh, P()))


def shard_batch(batch: dict, mesh: Mesh) -> dict:
  """Host-local numpy batch -> global arrays sharded along axis 0 over `mesh`."""
  sharding = NamedSharding(mesh, P(AXIS))
  if jax.process_count() == 1:
    return {k: jax.device_put(np.asarray(v), sharding) for k, v in batch.items()}
  return {
    k: jax.make_array_from_process_local_data(sharding, np.asarray(v)) for k, v in batch.items()
  }


def pad_batch(batch: dict, multiple: int) -> dict:
  """`batch` with zero rows appended up to a multiple of `multiple` rows (`valid` False there)."""
  n = len(next(iter(batch.values())))
  extra = -n % int(multiple)
  if not extra:
    return batch
  return {
    k: np.concatenate([np.asarray(v), np.zeros((extra, *np.shape(v)[1:]), np.asarray(v).dtype)])
    for k, v in batch.items()
  }


_CLUSTER_ENV = (
  "JAX_COORDINATOR_ADDRESS",
  "COORDINATOR_ADDRESS",
  "SLURM_JOB_NUM_NODES",
  "OMPI_COMM_WORLD_SIZE",
  "TPU_WORKER_HOSTNAMES",
)


def maybe_initialize_distributed(config) -> bool:
  """`jax.distributed.initialize()` when configured or when a cluster environment says so.

  `config.distributed`: "auto" (initialise when `config.coordinator_address` is set or the
  environment names a cluster: SLURM with more than one node, Open MPI, TPU pods,
  `JAX_COORDINATOR_ADDRESS`), true, or false. `config.coordinator_address` ("host:port"),
  `config.num_processes` (0: from the environment) and `config.process_id` (-1: from the
  environment) are passed on to JAX, for clusters it cannot detect. Must run before anything
  else touches JAX's devices. Returns whether JAX runs distributed after the call.
  """
  want = str(config.get("distributed", "auto")).strip().lower()
  if want not in ("auto", "true", "false"):
    raise ConfigError(f"config.distributed: {config.get('distributed')!r}; use auto, true or false")
  addr = str(config.get("coordinator_address", "") or "") or None
  nproc = int(config.get("num_processes", 0) or 0) or None
  pid = int(config.get("process_id", -1))
  pid = pid if pid >= 0 else None
  if jax.distributed.is_initialized():
    return True
  if want == "false":
    return False
  if want == "auto":
    env = [k for k in _CLUSTER_ENV if k in os.environ]
    if os.environ.get("SLURM_JOB_NUM_NODES") == "1":  # one SLURM node: an ordinary process
      env.remove("SLURM_JOB_NUM_NODES")
    if not (env or addr):
      return False
  try:
    jax.distributed.initialize(coordinator_address=addr, num_processes=nproc, process_id=pid)
  except (ValueError, TypeError) as e:
    raise ConfigError(
      f"config.distributed={want}: jax.distributed.initialize() could not work out the cluster "
      f"({e}); where JAX does not detect it (SLURM, Open MPI, TPU pods), set "
      "config.coordinator_address=HOST:PORT, config.num_processes and config.process_id"
    ) from e
  return True
