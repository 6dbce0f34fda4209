"""Patches of mujoco-mjx 3.3.0 that MjxBackend installs before its first model (3.3.x only,
idempotent; other versions are left alone with a warning).

:func:`install_c_contact_frames`: MJX's plane-capsule contact frame becomes MuJoCo C's (C
projects the capsule axis onto the plane as the tangent; MJX 3.3.0 falls back to a fixed
tangent when a capsule is within 30 degrees of the normal, which rotates a pyramidal friction
cone): without it MJX and C AntMaze rollouts diverge from the first ground contact.
:func:`install_rolled_rk4`: MJX's RK4 stages run as a rolled scan (two copies of
``mjx.forward`` per compiled step instead of four; same arithmetic). Evidence:
docs/envs_antmaze.md.
"""
from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp

_INSTALLED = {"plane_capsule": False, "rolled_rk4": False}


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


def install_c_contact_frames() -> bool:
    """Install the fixed plane-capsule collider into MJX; True if it is in place."""
    if _INSTALLED["plane_capsule"]:
        return True
    if not pinned_mjx("contact-frame fix"):
        return False
    from mujoco.mjx._src import collision_driver, collision_primitive
    from mujoco.mjx._src.types import GeomType
    key = (GeomType.PLANE, GeomType.CAPSULE)
    collision_driver._COLLISION_FUNC[key] = _make_plane_capsule(
        collision_primitive.collider, collision_primitive._plane_sphere)
    _INSTALLED["plane_capsule"] = True
    return True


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


def install_rolled_rk4() -> bool:
    """Make MJX's RK4 stages a rolled scan (compile time; docs/envs_antmaze.md)."""
    if _INSTALLED["rolled_rk4"]:
        return True
    if not pinned_mjx("rolled-RK4 patch"):
        return False
    from mujoco.mjx._src import forward
    forward.jax = _JaxWithRolledScan()
    _INSTALLED["rolled_rk4"] = True
    return True
