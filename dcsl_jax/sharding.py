"""Seed sweeps over several devices: the same `jit(vmap(fn))` program with the seed axis
on a 1-D device mesh.

A seed sweep stacks one state per seed on a leading axis. `seed_mesh` builds a mesh of
devices named "seeds"; `shard_seeds` (or `seed_shardings` for jit's `out_shardings`)
puts every leaf's leading axis on it, `replicate` copies what has no seed axis (a
dataset); `seed_vmap(fn, mesh)` is the sweep itself, with no collectives. Uneven splits
are refused (`check_even`); several hosts: `initialize_distributed()`.
"""
from __future__ import annotations

import os
from typing import Optional, Sequence, Union

import jax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

AXIS = "seeds"
Devices = Union[None, str, int, Sequence[jax.Device]]

# what jax.distributed.initialize() detects on its own (jax/_src/clusters/): SLURM
# (srun sets these five), Open MPI (mpirun sets the ORTE URI)
SLURM_VARS = ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_NTASKS", "SLURM_PROCID",
              "SLURM_LOCALID")
OMPI_VAR = "OMPI_MCA_orte_hnp_uri"


def check_devices(devices: Devices) -> None:
    """Raise ValueError unless `devices` is None, "all" or an int >= 1 (config check)."""
    if devices is None or devices == "all":
        return
    if isinstance(devices, bool) or not isinstance(devices, int) or devices < 1:
        raise ValueError(f"devices must be None (one device), 'all' or an int >= 1, "
                         f"got {devices!r}")


def seed_mesh(devices: Devices = "all") -> Mesh:
    """A 1-D mesh with axis "seeds": "all" local devices, the first `devices` of them
    (an int), one device (None), or an explicit list of jax Devices (e.g. the global
    `jax.devices()` of a multi-process run)."""
    if devices is None or isinstance(devices, (str, int)):
        check_devices(devices)
        local = jax.local_devices()
        n = len(local) if devices == "all" else (devices or 1)
        if n > len(local):
            raise ValueError(f"asked for {n} devices, this process sees {len(local)} "
                             f"({local[0].platform}); use devices <= {len(local)} or 'all'")
        devices = local[:n]
    return Mesh(list(devices), (AXIS,))


def mesh_size(devices: Devices) -> int:
    """How many devices `devices` resolves to here (1 for None)."""
    return 1 if devices is None else seed_mesh(devices).size


def _leading(tree) -> Optional[int]:
    sizes = {leaf.shape[0] for leaf in jax.tree_util.tree_leaves(tree) if leaf.ndim}
    if len(sizes) > 1:
        raise ValueError(f"not a seed-stacked tree: leaves have leading sizes "
                         f"{sorted(sizes)}; replicate the parts without a seed axis")
    return sizes.pop() if sizes else None


def check_even(seeds: int, mesh: Mesh) -> None:
    """Raise a ValueError naming both numbers and the device counts that would work unless
    `seeds` splits evenly over the mesh (3 seeds on 4 devices is refused). Padding with
    dummy seeds would spend devices on work nobody asked for and put fake seeds into
    every metric."""
    n = mesh.size
    if seeds % n:
        fits = [d for d in range(1, n + 1) if seeds % d == 0]
        raise ValueError(
            f"{seeds} seeds cannot be split evenly over {n} devices (each device runs the "
            f"same number of seeds); use a seed count that is a multiple of {n} "
            f"(e.g. {-(-seeds // n) * n}) or devices in {fits}")


def seed_shardings(tree, mesh: Mesh):
    """The sharding pytree of a seed-stacked tree (arrays or ShapeDtypeStructs): leading
    axis on "seeds", scalars replicated. Raises on an uneven split."""
    seeds = _leading(tree)
    if seeds is not None:
        check_even(seeds, mesh)
    on_seeds, replicated = NamedSharding(mesh, P(AXIS)), NamedSharding(mesh, P())
    return jax.tree_util.tree_map(lambda x: on_seeds if x.ndim else replicated, tree)


def shard_seeds(tree, mesh: Mesh):
    """`tree` with every leaf's leading (seed) axis split over the mesh."""
    return jax.device_put(tree, seed_shardings(tree, mesh))


def replicate(tree, mesh: Mesh):
    """`tree` (e.g. a dataset) copied whole onto every device of the mesh."""
    return jax.device_put(tree, NamedSharding(mesh, P()))


def seed_vmap(fn, mesh: Optional[Mesh] = None, in_axes=0):
    """`jax.jit(jax.vmap(fn, in_axes))`, and with a mesh of several devices the same vmap
    run per device on its own slice of seeds (`shard_map`): arguments with in_axes 0
    come split over "seeds", those with None whole on every device; every output has the
    seed axis first, split the same way. Decision: shard_map rather than a plain
    NamedSharding on jit's inputs: with the latter XLA's partitioner keeps the batched
    program's global semantics, so a vmapped `while_loop` (MJX's solver) all-reduces its
    stop condition over all devices every iteration and `top_k` (MJX collisions)
    all-gathers its operand; per device, seeds never communicate (tested: no
    collectives in the compiled program). Per-seed results are the same either way."""
    batched = jax.vmap(fn, in_axes=in_axes)
    if mesh is None or mesh.size == 1:
        return jax.jit(batched)
    axes = in_axes if isinstance(in_axes, (tuple, list)) else None
    in_specs = (tuple(P() if a is None else P(AXIS) for a in axes) if axes is not None
                else P(AXIS))
    return jax.jit(jax.shard_map(batched, mesh=mesh, in_specs=in_specs,
                                 out_specs=P(AXIS), check_vma=False))


def seed_init(init, keys, mesh: Optional[Mesh] = None, *shared, vmap=None):
    """The initial state of a seed sweep and its checkpoint restore target:
    `(make, target)` with `make()` = `init(key_k, *shared)` stacked over `keys` [S, 2]
    (or any pytree with a leading seed axis, e.g. (keys, per-seed skills)) and `target()`
    its ShapeDtypeStructs carrying the shardings a checkpoint restores into
    (`runner.Stage.target`). `shared` (e.g. a dataset) has no seed axis. `vmap(fn, mesh=,
    in_axes=)` maps init over the seeds (default `seed_vmap`; an env batch's `members`).

    With a mesh of several devices the state is born sharded over "seeds" (no copy on
    one device first), `shared` replicated, and the target is on this mesh (so a sweep
    saved on 4 devices resumes on 2 or on one). Else everything lives on the first
    device, committed to it like a state restored from a checkpoint, so a resumed run
    hits the same compiled programs (jit keys on committedness: else one more compile).
    Raises on an uneven split."""
    init_all = (vmap or seed_vmap)(init, mesh=mesh, in_axes=(0,) + (None,) * len(shared))
    if mesh is not None and mesh.size > 1:
        check_even(_leading(keys), mesh)
        keys, shared = shard_seeds(keys, mesh), replicate(shared, mesh)
        return (lambda: init_all(keys, *shared),
                lambda: on_mesh(jax.eval_shape(init_all, keys, *shared), mesh))
    one = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return (lambda: jax.device_put(init_all(keys, *shared), jax.devices()[0]),
            lambda: jax.tree_util.tree_map(
                lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=one),
                jax.eval_shape(init_all, keys, *shared)))


def on_mesh(abstract, mesh: Mesh):
    """ShapeDtypeStructs of a seed-stacked tree carrying its seed shardings on `mesh`: the
    target a checkpoint restores into (Orbax then reads each device's slice), whatever
    mesh wrote it."""
    return jax.tree_util.tree_map(
        lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s),
        abstract, seed_shardings(abstract, mesh))


def distributed_env() -> Optional[str]:
    """Which multi-process launch this process is part of: "slurm", "ompi",
    "coordinator" (JAX_COORDINATOR_ADDRESS set), or None (a plain single process)."""
    if all(v in os.environ for v in SLURM_VARS) and int(os.environ["SLURM_NTASKS"]) > 1:
        return "slurm"
    if OMPI_VAR in os.environ:
        return "ompi"
    if os.environ.get("JAX_COORDINATOR_ADDRESS"):
        return "coordinator"
    return None


def initialize_distributed(num_processes: Optional[int] = None,
                           process_id: Optional[int] = None,
                           coordinator_address: Optional[str] = None) -> Mesh:
    """Start jax.distributed when this process is one of several, then return the seed
    mesh over all processes' devices (`jax.devices()`, global).

    Under SLURM (`srun`, one task per host) or Open MPI (`mpirun`) jax reads everything
    from the environment. Elsewhere set JAX_COORDINATOR_ADDRESS=host:port (process 0's
    host) and pass `num_processes` and `process_id` (jax reads no environment variable
    for those two). With none of that (or arguments), nothing is started and the mesh is
    over this process's devices. Call it before anything touches a device; how to launch
    it: docs/ARCHITECTURE.md ("Several hosts")."""
    kind = distributed_env()
    explicit = coordinator_address or num_processes is not None or process_id is not None
    if (kind or explicit) and not jax.distributed.is_initialized():
        if kind == "coordinator" and (num_processes is None or process_id is None):
            raise ValueError("JAX_COORDINATOR_ADDRESS is set but jax reads no process "
                             "count / id from the environment: pass num_processes and "
                             "process_id (or launch with srun / mpirun)")
        jax.distributed.initialize(coordinator_address=coordinator_address,
                                   num_processes=num_processes, process_id=process_id)
    return seed_mesh(jax.devices())


__all__ = ["AXIS", "seed_mesh", "mesh_size", "check_devices", "check_even",
           "seed_shardings", "shard_seeds", "replicate", "seed_vmap", "seed_init", "on_mesh",
           "distributed_env", "initialize_distributed"]
