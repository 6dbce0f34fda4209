"""MJX (mujoco-mjx 3.3.x) as our backends run it, scoped: :func:`fixed_mjx` puts the fixes
in place for the MJX calls inside its block (eager or while jit traces them) and puts
MJX back as it was on leaving it, so no other MJX code in the process sees them. Other
mujoco versions are left alone with a warning.

The fixes: MJX's plane-capsule contact frame becomes MuJoCo C's (without it MJX and C
AntMaze rollouts diverge from the first ground contact); MJX's RK4 stages run as a rolled
scan (two copies of ``mjx.forward`` per compiled step instead of four; same arithmetic);
callers may add collision-table entries (Meta-World: C's box-box). Evidence:
docs/envs_antmaze.md.
"""
from __future__ import annotations

import contextlib
import functools
import warnings

import jax
import jax.numpy as jnp


def c_frame(normal, tangent_hint):
    """mju_makeFrame: project the hint onto the plane; (1,0,0) if it vanishes."""
    b = tangent_hint - normal * jnp.dot(normal, tangent_hint)
    norm = jnp.linalg.norm(b)
    b = jnp.where(norm < 1e-15, jnp.array([1.0, 0.0, 0.0], b.dtype), b / jnp.maximum(norm, 1e-15))
    return jnp.array([[normal, b, jnp.cross(normal, b)]])


def _make_plane_capsule(collider, plane_sphere):
    @collider(ncon=2)
    def plane_capsule(plane, cap):
        """Two contacts between a capsule and a plane, with C's contact frame."""
        n, axis = plane.mat[:, 2], cap.mat[:, 2]
        frame = c_frame(n, axis)
        segment = axis * cap.size[1]
        collisions = []
        for offset in (segment, -segment):
            dist, pos = plane_sphere(n, plane.pos, cap.pos + offset, cap.size[0])
            collisions.append((dist[None], pos[None], frame))
        return jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *collisions)

    return plane_capsule


@functools.cache
def c_plane_capsule():
    """The plane-capsule collider with C's contact frame (MJX collision-table entry)."""
    from mujoco.mjx._src import collision_primitive
    return _make_plane_capsule(collision_primitive.collider, collision_primitive._plane_sphere)


def pinned_mjx(what: str) -> bool:
    import mujoco
    if mujoco.__version__.startswith("3.3."):
        return True
    warnings.warn(f"dcsl_jax: MJX {what} is written for mujoco-mjx 3.3.x, found "
                  f"{mujoco.__version__}; not applied")
    return False


class _RolledScanLax:
    """``jax.lax`` with ``scan``'s ``unroll`` forced to 1 (everything else delegated)."""

    def __getattr__(self, name):
        return getattr(jax.lax, name)

    @staticmethod
    def scan(f, init, xs=None, length=None, reverse=False, unroll=1, **kwargs):
        return jax.lax.scan(f, init, xs, length, reverse=reverse, unroll=1, **kwargs)


class _JaxWithRolledScan:
    """The ``jax`` namespace as MJX's forward module sees it after the patch."""

    lax = _RolledScanLax()

    def __getattr__(self, name):
        return getattr(jax, name)


@contextlib.contextmanager
def fixed_mjx(*, rolled_rk4: bool = True, colliders=None):
    """Within the block, MJX runs with C's plane-capsule contact frame, the rolled RK4
    stages (unless ``rolled_rk4=False``) and ``colliders`` ({(GeomType, GeomType): fn})
    in its collision table; on leaving, every entry and ``forward.jax`` are restored.
    MJX looks both up when a step is traced and jits nothing of its own, so what is
    traced inside the block has the fixes and nothing traced outside does (jax caches a
    trace by function: a ``jax.jit(mjx.step)`` traced inside stays fixed; the backends
    trace their own closures). Nesting is fine."""
    if not pinned_mjx("fixes (C contact frames, rolled RK4)"):
        yield
        return
    from mujoco.mjx._src import collision_driver, forward
    from mujoco.mjx._src.types import GeomType
    table = collision_driver._COLLISION_FUNC
    entries = {(GeomType.PLANE, GeomType.CAPSULE): c_plane_capsule(), **(colliders or {})}
    saved = {k: table.get(k) for k in entries}, forward.jax
    table.update(entries)
    if rolled_rk4:
        forward.jax = _JaxWithRolledScan()
    try:
        yield
    finally:
        for k, fn in saved[0].items():
            if fn is None:
                table.pop(k, None)
            else:
                table[k] = fn
        forward.jax = saved[1]
