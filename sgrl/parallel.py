"""Seeds over devices and hosts: a `jax.sharding.Mesh` with one axis, `seed`.

The learner's pure functions never see the mesh. `SeedMesh.shard_map` wraps a
seed-vmapped function in `jax.shard_map`, so each device runs the vmap over its
own block of seeds, with no communication (the seeds are independent runs).
Arrays with a leading `[S]` axis are sharded `P("seed")`; the rest (the expert
frames, step counters, ε) are replicated.

Hosts: when `JAX_COORDINATOR_ADDRESS` is set, `initialize()` calls
`jax.distributed.initialize` (with `JAX_NUM_PROCESSES` and `JAX_PROCESS_ID`, or
JAX's cluster auto-detection when those are unset). Every process then owns a
contiguous block of the seeds — the seeds of its local devices — and runs their
environments, replay and host bookkeeping; `local` and `shard` convert between
the host's `[S_local]` NumPy arrays and the global `[S]` jax.Arrays, and
`gather`/`gather_json` give every process the same view where a decision (stop,
NaN) or a file (metrics, checkpoint host state) needs all seeds. With one
process, all of these are cheap identities, so there is one code path.
"""

from __future__ import annotations

import json
import os
from typing import Any

import jax
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from sgrl.config import ConfigError

AXIS = "seed"
_initialized = False


class MeshError(ConfigError):
    """The seeds cannot be laid out over the devices; the message says how to fix it."""


def initialize() -> None:
    """Starts JAX's distributed runtime when the environment asks for it (idempotent).

    Reads `JAX_COORDINATOR_ADDRESS` (host:port of process 0), `JAX_NUM_PROCESSES` and
    `JAX_PROCESS_ID`. Must run before the first JAX computation of the process.
    """
    global _initialized
    if _initialized or not os.environ.get("JAX_COORDINATOR_ADDRESS"):
        return
    num = os.environ.get("JAX_NUM_PROCESSES")
    pid = os.environ.get("JAX_PROCESS_ID")
    # CPU devices of different processes talk through gloo (GPUs and TPUs ignore it).
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(num_processes=None if num is None else int(num),
                               process_id=None if pid is None else int(pid))
    _initialized = True


def backend() -> str:
    """JAX's default backend ("cpu", "gpu", "tpu"), after `initialize`."""
    initialize()
    return jax.default_backend()


def choose_devices(num_seeds: int, requested: int = 0) -> int:
    """How many devices carry the seeds.

    Args:
      num_seeds: S, the seeds of the run.
      requested: 0 for automatic (the largest count up to the number of devices that
        divides S; with several processes, all devices), else exactly that many.

    Raises:
      MeshError: the request cannot be met; the message names the fix.
    """
    available, processes = jax.device_count(), jax.process_count()
    if processes > 1:
        if requested not in (0, available) or num_seeds % available:
            raise MeshError(
                f"--seeds {num_seeds} over {processes} processes needs the seeds to fill all "
                f"{available} devices evenly (--devices 0 or {available}); pass --seeds as a "
                f"multiple of {available}")
        return available
    if requested == 0:
        return max(d for d in range(1, min(available, num_seeds) + 1) if num_seeds % d == 0)
    if requested > available:
        raise MeshError(f"--devices {requested} exceeds the {available} device(s) JAX sees "
                        f"({jax.default_backend()}); pass --devices 0 (automatic) or fewer")
    if num_seeds % requested:
        raise MeshError(f"--seeds {num_seeds} is not a multiple of --devices {requested}; "
                        f"pass --devices {choose_devices(num_seeds)} or --seeds "
                        f"{-(-num_seeds // requested) * requested}")
    return requested


class SeedMesh:
    """The seed axis of one run laid out over devices (and processes)."""

    def __init__(self, num_seeds: int, devices: int = 0):
        self.num_seeds = num_seeds
        self.num_devices = choose_devices(num_seeds, devices)
        self.mesh = jax.make_mesh((self.num_devices,), (AXIS,),
                                  axis_types=(jax.sharding.AxisType.Auto,),
                                  devices=jax.devices()[: self.num_devices])
        self.seeded = NamedSharding(self.mesh, P(AXIS))
        self.replicated = NamedSharding(self.mesh, P())
        self.process = jax.process_index()
        self.processes = jax.process_count()
        per = num_seeds // self.processes
        self.local_seeds = range(self.process * per, (self.process + 1) * per)

    @property
    def primary(self) -> bool:
        """True in the process that writes the run's shared files."""
        return self.process == 0

    # -------------------------------------------------------------- functions
    def shard_map(self, f, in_specs, out_specs):
        """`jit(shard_map(f))`: `f` (seed-vmapped) runs on each device's block of seeds.

        Specs are pytree prefixes whose leaves are 0 (a leading seed axis) or None
        (replicated), the same convention as `jax.vmap`'s in_axes.
        """
        to_spec = lambda axes: jax.tree.map(  # noqa: E731
            lambda a: P(AXIS) if a == 0 else P(), axes, is_leaf=lambda a: a is None)
        return jax.shard_map(f, mesh=self.mesh, in_specs=to_spec(in_specs),
                             out_specs=to_spec(out_specs))

    # ------------------------------------------------------------------ data
    def shard(self, local_tree: Any) -> Any:
        """This process's `[S_local, ...]` host arrays -> global `[S, ...]` jax.Arrays."""
        return jax.tree.map(
            lambda x: jax.make_array_from_process_local_data(self.seeded, np.asarray(x)),
            local_tree)

    def put(self, tree: Any, axes: Any = 0) -> Any:
        """Values every process holds in full -> global arrays on the mesh.

        Args:
          tree: host or device arrays (typed PRNG keys included), the same in every process.
          axes: a prefix of `tree` with leaves 0 (shard the leading seed axis) or None
            (replicate), like `jax.vmap`'s in_axes.
        """
        def place(axis, sub):
            sharding = self.seeded if axis == 0 else self.replicated
            return jax.jit(lambda t: t, out_shardings=sharding)(sub)

        return jax.tree.map(place, axes, tree, is_leaf=lambda a: a is None)

    def local(self, tree: Any) -> Any:
        """Global `[S, ...]` arrays -> this process's `[S_local, ...]` NumPy arrays."""
        def one(x):
            if not isinstance(x, jax.Array) or x.is_fully_addressable:
                x = np.asarray(x)
                return x[self.local_seeds.start:self.local_seeds.stop] \
                    if self.processes > 1 else x
            shards = sorted(x.addressable_shards, key=lambda s: s.index[0].start or 0)
            blocks, seen = [], set()
            for s in shards:  # (replicas of a block over several local devices: once)
                if (s.index[0].start or 0) not in seen:
                    seen.add(s.index[0].start or 0)
                    blocks.append(np.asarray(s.data))
            return np.concatenate(blocks)

        return jax.tree.map(one, tree)

    def gather(self, tree: Any) -> Any:
        """Global `[S, ...]` arrays -> the full NumPy arrays, in every process."""
        if self.processes == 1:
            return jax.tree.map(np.asarray, tree)
        from jax.experimental import multihost_utils

        return jax.tree.map(lambda x: np.asarray(
            multihost_utils.process_allgather(x, tiled=True)), tree)

    def gather_json(self, obj: Any) -> list[Any]:
        """Each process's JSON-able `obj`, as a list indexed by process (in every process)."""
        if self.processes == 1:
            return [obj]
        from jax.experimental import multihost_utils

        data = np.frombuffer(json.dumps(obj).encode(), np.uint8)
        sizes = multihost_utils.process_allgather(np.array([data.size]))
        padded = np.zeros(int(np.max(sizes)), np.uint8)
        padded[: data.size] = data
        rows = multihost_utils.process_allgather(padded[None], tiled=True)
        return [json.loads(bytes(row[: int(n)]).decode())
                for row, n in zip(rows, np.ravel(sizes), strict=True)]

    def any(self, flag: bool) -> bool:
        """True when `flag` is true in any process (a collective with several processes)."""
        if self.processes == 1:
            return bool(flag)
        from jax.experimental import multihost_utils

        return bool(np.any(multihost_utils.process_allgather(np.array([bool(flag)]))))

    def barrier(self, name: str) -> None:
        if self.processes > 1:
            from jax.experimental import multihost_utils

            multihost_utils.sync_global_devices(name)

    def describe(self) -> str:
        where = f"{self.num_devices} {jax.default_backend()} device(s)"
        if self.processes > 1:
            where += f" in {self.processes} processes (this is process {self.process}, " \
                     f"seeds {self.local_seeds.start}..{self.local_seeds.stop - 1})"
        return where
