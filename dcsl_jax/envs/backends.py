"""Physics backends behind ``MjEnv``: MJX (``mjx.Data``, jit/vmap-able) and plain MuJoCo
(``MjSnapshot``, numpy on the CPU, the reference), with one ``init`` / ``step`` API, and the
MJX numerics helpers the env modules share.

A plain-MuJoCo state is a snapshot, not the live ``MjData``, so that ``step`` is a pure
function of its input as in MJX (docs/envs_core.md).
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from dcsl_jax.tasks import BACKENDS  # one spelling everywhere: ("mujoco", "mjx")

__all__ = ["MjSnapshot", "MjxBackend", "MujocoBackend", "make_backend", "with_mjx_numerics",
           "solver_iterations_for"]


@flax.struct.dataclass
class MjSnapshot:
    """Plain-MuJoCo physics state as numpy arrays, named like the ``mjx.Data`` fields.

    The first group is the *full* state needed to continue a simulation exactly
    (``mj_step`` reads nothing else for models without plugins/userdata); the second
    group holds derived quantities after the last substep, copied because tasks read
    them for observations, rewards and success checks. ``qacc_warmstart`` is part of the
    state on purpose: without it a restored step would start the constraint solver cold
    and differ (slightly) from an uninterrupted simulation.
    """

    time: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray
    act: np.ndarray
    ctrl: np.ndarray
    mocap_pos: np.ndarray
    mocap_quat: np.ndarray
    qacc_warmstart: np.ndarray
    # derived (read-only for tasks)
    xpos: np.ndarray
    xquat: np.ndarray
    site_xpos: np.ndarray
    sensordata: np.ndarray
    ncon: int = flax.struct.field(pytree_node=False, default=0)


_STATE_FIELDS = ("qpos", "qvel", "act", "ctrl", "mocap_pos", "mocap_quat", "qacc_warmstart")
_DERIVED_FIELDS = ("xpos", "xquat", "site_xpos", "sensordata")

class MjxBackend:
    """MJX physics: ``init`` builds an ``mjx.Data``, ``step`` runs ``frame_skip`` substeps.

    ``mjx.put_model`` is done once here (the model is a constant of the env, closed over
    by jitted code). Substeps run in a ``lax.fori_loop`` so that the compiled graph holds
    one physics step, not ``frame_skip`` copies (compile time). Every MJX call runs inside
    ``envs/mjx_fixes.fixed_mjx`` (scoped, nothing process-wide): MuJoCo C's plane-capsule
    contact frame, so that MJX and the plain-MuJoCo backend solve the same contact
    problem, and MJX's RK4 stages as a rolled scan (two copies of ``mjx.forward`` per
    compiled step instead of four; same arithmetic; ``rolled_rk4 = False`` keeps MJX's).
    Subclasses add collision-table entries through ``colliders``.
    """

    name = "mjx"
    xp = jnp

    rolled_rk4 = True
    colliders: dict = {}      # extra MJX collision-table entries {(GeomType, GeomType): fn}

    def __init__(self, mj_model, frame_skip: int):
        from mujoco import mjx  # local import: importing the envs package stays cheap
        self._mjx = mjx
        self.mj_model = mj_model
        with self.fixed():        # the contact slots put_model/make_data lay out
            self.model = mjx.put_model(mj_model)
        self.frame_skip = int(frame_skip)

    def fixed(self):
        """The scope every MJX call of this backend runs in (``mjx_fixes.fixed_mjx``)."""
        from dcsl_jax.envs.mjx_fixes import fixed_mjx
        return fixed_mjx(rolled_rk4=self.rolled_rk4, colliders=self.colliders)

    def init(self, qpos, qvel, *, ctrl=None, mocap_pos=None, mocap_quat=None):
        mjx = self._mjx
        with self.fixed():
            data = mjx.make_data(self.model)
            fields = {"qpos": jnp.asarray(qpos, data.qpos.dtype),
                      "qvel": jnp.asarray(qvel, data.qvel.dtype)}
            if ctrl is not None:
                fields["ctrl"] = jnp.asarray(ctrl, data.ctrl.dtype)
            if mocap_pos is not None:
                fields["mocap_pos"] = jnp.asarray(mocap_pos, data.mocap_pos.dtype)
            if mocap_quat is not None:
                fields["mocap_quat"] = jnp.asarray(mocap_quat, data.mocap_quat.dtype)
            return mjx.forward(self.model, data.replace(**fields))

    def step(self, data, ctrl, *, mocap_pos=None, mocap_quat=None):
        mjx = self._mjx
        fields = {"ctrl": jnp.asarray(ctrl, data.ctrl.dtype)}
        if mocap_pos is not None:
            fields["mocap_pos"] = jnp.asarray(mocap_pos, data.mocap_pos.dtype)
        if mocap_quat is not None:
            fields["mocap_quat"] = jnp.asarray(mocap_quat, data.mocap_quat.dtype)
        data = data.replace(**fields)
        with self.fixed():
            return jax.lax.fori_loop(0, self.frame_skip, lambda _, d: mjx.step(self.model, d),
                                     data)


class MujocoBackend:
    """Plain-MuJoCo physics on one scratch ``MjData``; states are :class:`MjSnapshot`.

    Not thread-safe (one scratch ``MjData`` per backend); use one env per process or
    thread, as Gymnasium vector envs do.
    """

    name = "mujoco"
    xp = np

    def __init__(self, mj_model, frame_skip: int):
        import mujoco

        self._mujoco = mujoco
        self.mj_model = mj_model
        self.model = mj_model
        self.frame_skip = int(frame_skip)
        self._data = mujoco.MjData(mj_model)
        self._last: MjSnapshot | None = None

    def _snapshot(self) -> MjSnapshot:
        d = self._data
        snap = MjSnapshot(
            time=np.float64(d.time),
            **{k: np.array(getattr(d, k)) for k in _STATE_FIELDS},
            **{k: np.array(getattr(d, k)) for k in _DERIVED_FIELDS},
            ncon=int(d.ncon),
        )
        self._last = snap
        return snap

    def _restore(self, snap: MjSnapshot) -> None:
        if snap is self._last:
            return  # the scratch MjData already holds exactly this state
        d = self._data
        d.time = float(snap.time)
        for k in _STATE_FIELDS:
            getattr(d, k)[...] = np.asarray(snap.__getattribute__(k))

    def init(self, qpos, qvel, *, ctrl=None, mocap_pos=None, mocap_quat=None):
        mujoco, m, d = self._mujoco, self.mj_model, self._data
        mujoco.mj_resetData(m, d)
        d.qpos[:] = np.asarray(qpos)
        d.qvel[:] = np.asarray(qvel)
        if ctrl is not None:
            d.ctrl[:] = np.asarray(ctrl)
        if mocap_pos is not None:
            d.mocap_pos[...] = np.asarray(mocap_pos)
        if mocap_quat is not None:
            d.mocap_quat[...] = np.asarray(mocap_quat)
        mujoco.mj_forward(m, d)
        return self._snapshot()

    def step(self, data: MjSnapshot, ctrl, *, mocap_pos=None, mocap_quat=None):
        mujoco, m, d = self._mujoco, self.mj_model, self._data
        self._restore(data)
        d.ctrl[:] = np.asarray(ctrl)
        if mocap_pos is not None:
            d.mocap_pos[...] = np.asarray(mocap_pos)
        if mocap_quat is not None:
            d.mocap_quat[...] = np.asarray(mocap_quat)
        mujoco.mj_step(m, d, nstep=self.frame_skip)
        return self._snapshot()


def with_mjx_numerics(xml: str, **numerics: int) -> str:
    """``xml`` with MJX's collision numerics added (``max_contact_points``,
    ``max_geom_pairs``; ``None`` values are skipped). Plain MuJoCo ignores custom numerics,
    MJX reads them by name -- but indexes ``numeric_data`` by the numeric's *id* (3.3.0),
    which is right only if every numeric has one value, so a model that already has
    numerics is refused rather than silently misread."""
    items = {k: int(v) for k, v in numerics.items() if v is not None}
    unknown = set(items) - {"max_contact_points", "max_geom_pairs"}
    if unknown:
        raise ValueError(f"unknown MJX numerics {sorted(unknown)}")
    if not items:
        return xml
    if "<numeric" in xml:
        raise ValueError("model already has numerics: MJX would read them by id, not name")
    custom = "".join(f'<numeric name="{k}" data="{v}"/>' for k, v in items.items())
    head, sep, tail = xml.rpartition("</mujoco>")
    if not sep:
        raise ValueError("not an MJCF document (no closing </mujoco>)")
    return f"{head}  <custom>{custom}</custom>\n{sep}{tail}"


def solver_iterations_for(backend: str, mjx_cap: tuple[int, int],
                          solver_iterations: int | None = None,
                          ls_iterations: int | None = None) -> tuple[int | None, int | None]:
    """(Newton, line-search) iteration limits for an env's model. Explicit values win on
    both backends; ``None`` means the env's exact MJX cap under MJX (``mjx_cap``: float32
    MJX never meets the models' tolerances, so a vmapped batch would run every allowed
    iteration; each env module documents why its cap is exact) and the model's own
    setting in plain MuJoCo (``None`` returned)."""
    if backend != "mjx":
        return solver_iterations, ls_iterations
    return (mjx_cap[0] if solver_iterations is None else solver_iterations,
            mjx_cap[1] if ls_iterations is None else ls_iterations)


def make_backend(name: str, mj_model, frame_skip: int):
    """Return the physics backend called ``name`` (one of :data:`BACKENDS`)."""
    if name == "mjx":
        return MjxBackend(mj_model, frame_skip)
    if name == "mujoco":
        return MujocoBackend(mj_model, frame_skip)
    raise ValueError(f"unknown backend {name!r}; expected one of {BACKENDS}")

