"""Functional environment core: ``State``, pure ``reset``/``step``, wrappers, two backends.

Contract (docs/ARCHITECTURE.md's file map; tested in tests/test_envs_core.py)
----------------------------------------------------------------------------
An environment is an object with two *pure, unbatched* functions::

    state = env.reset(rng)            # rng: a jax PRNG key
    state = env.step(state, action)   # action: [action_size] in the env's action bounds

and the static properties ``observation_size``, ``action_size``, ``action_bounds`` and
``backend``. Everything that changes lives in the returned :class:`State`; the env object
holds only constants (the model, the task's parameters). Batching is ``jax.vmap`` over
``reset``/``step`` (:class:`VmapWrapper`), episodes end through :class:`EpisodeWrapper`
(time limit) and :class:`AutoResetWrapper` (mujoco_playground / brax style).

Two physics backends behind one API
-----------------------------------
``backend="mjx"``
    MuJoCo XLA. ``State.data`` is an ``mjx.Data``; reset/step are jit-able, vmap-able,
    scan-able. This is the fast path on the GPU.
``backend="mujoco"``
    Plain MuJoCo (C) on the CPU: the reference the MJX env is tested against, the
    backend of the offline generators, and the basis of the Gymnasium adapter
    (:class:`GymnasiumEnv`, usable in ``gymnasium.vector.AsyncVectorEnv``).
    ``State.data`` is a :class:`MjSnapshot` -- a small pytree of *numpy* arrays that
    holds the full simulation state (qpos, qvel, act, ctrl, mocap, warm-start, time) and
    the derived quantities tasks read (xpos, xquat, site_xpos, sensordata). It is named
    field-for-field like ``mjx.Data`` so that task code reads ``data.qpos`` or
    ``data.site_xpos`` identically for both backends.

    Why a snapshot and not the live ``MjData``: a live ``MjData`` is mutable, so a
    ``step`` on it would not be a pure function of its input and two States could alias
    one simulator. With the snapshot, ``step(s, a)`` called twice on the same ``s`` gives
    the same result, as in MJX. The cost (restoring ~8 small arrays) is avoided on the
    common path: the backend remembers the snapshot it produced last, and if it is handed
    that same object again (identity), the scratch ``MjData`` already holds exactly that
    state and the restore is skipped. Treat snapshots as immutable (never write into
    their arrays in place); replace them instead.

Task code writes its maths once with ``xp = env.xp`` (``jax.numpy`` for MJX, ``numpy``
for plain MuJoCo): numpy on the CPU path avoids a jax dispatch per tiny op, which would
otherwise dominate a plain-MuJoCo step.

How to write an env on this core (see ``dcsl_jax/envs/antmaze.py`` for a full one)
----------------------------------------------------------------------------------
Subclass :class:`MjEnv`, build an ``mujoco.MjModel``, and implement ``reset``/``step``
with :meth:`MjEnv.pipeline_init` / :meth:`MjEnv.pipeline_step`::

    class MyEnv(MjEnv):
        def __init__(self, backend="mjx"):
            super().__init__(mujoco.MjModel.from_xml_string(XML), backend=backend,
                             frame_skip=5)

        def reset(self, rng):
            qpos = self.xp.asarray(self.init_qpos)          # randomise with rng here
            data = self.pipeline_init(qpos, self.xp.zeros(self.mj_model.nv))
            return State(data=data, obs=self._obs(data), reward=self.xp.float32(0),
                         done=self.xp.float32(0), info={"success": self.xp.float32(0)})

        def step(self, state, action):
            data = self.pipeline_step(state.data, action)
            ...

Conventions recorded here
-------------------------
* ``reward``, ``done`` and every ``info`` value are float32 scalars (per env), as in
  brax/mujoco_playground, so that wrappers can select with ``where`` uniformly and
  ``lax.scan`` carries keep fixed dtypes. ``info["success"]`` is 1.0 or 0.0.
* ``done`` means *terminated or truncated*; :class:`EpisodeWrapper` writes
  ``info["truncation"]`` (1.0 when the episode ended by the time limit alone) and
  ``info["steps"]``. D4RL-layout ``timeouts`` correspond to ``truncation``.
* The info dict's keys must be fixed after ``reset`` (a pytree structure that changes
  breaks ``lax.scan`` / ``vmap``); reset must create every key that step writes.
"""

from __future__ import annotations

import abc
from typing import Any, Callable

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from dcsl_jax.tasks import BACKENDS  # one spelling everywhere: ("mujoco", "mjx")

__all__ = [
    "State",
    "MjSnapshot",
    "Env",
    "Wrapper",
    "MjEnv",
    "MjxBackend",
    "MujocoBackend",
    "VmapWrapper",
    "LoopWrapper",
    "batched",
    "SuccessTermination",
    "EpisodeWrapper",
    "AutoResetWrapper",
    "GymnasiumEnv",
    "wrap_for_training",
    "with_mjx_numerics",
    "solver_iterations_for",
    "BACKENDS",
]


# --------------------------------------------------------------------------- state
@flax.struct.dataclass
class State:
    """One environment's state after reset or step (a pytree; batched under vmap).

    Attributes:
      data: the physics state: ``mjx.Data`` (mjx backend) or :class:`MjSnapshot`
        (mujoco backend).
      obs: the observation, ``[observation_size]`` float32.
      reward: float32 scalar, reward of the transition that produced this state.
      done: float32 scalar, 1.0 when the episode has ended (terminated or truncated).
      info: dict of float32 scalars / small arrays; always contains ``"success"``.
        Tasks keep extra per-episode constants here (e.g. the AntMaze goal).
    """

    data: Any
    obs: Any
    reward: Any
    done: Any
    info: dict = flax.struct.field(default_factory=dict)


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


# --------------------------------------------------------------------------- backends
class MjxBackend:
    """MJX physics: ``init`` builds an ``mjx.Data``, ``step`` runs ``frame_skip`` substeps.

    ``mjx.put_model`` is done once here (the model is a constant of the env, closed over
    by jitted code). Substeps run in a ``lax.fori_loop`` so that the compiled graph holds
    one physics step, not ``frame_skip`` copies (compile time). Before the first model is
    put, MJX's plane-capsule contact frame is replaced by MuJoCo C's
    (``envs/mjx_fixes.py``), so that MJX and the plain-MuJoCo backend solve the same
    contact problem, and MJX's RK4 stages become a rolled scan (two copies of
    ``mjx.forward`` per compiled step instead of four; same arithmetic).
    """

    name = "mjx"
    xp = jnp

    def __init__(self, mj_model, frame_skip: int):
        from mujoco import mjx  # local import: importing the envs package stays cheap

        from dcsl_jax.envs.mjx_fixes import install_c_contact_frames, install_rolled_rk4
        install_c_contact_frames()
        install_rolled_rk4()
        self._mjx = mjx
        self.mj_model = mj_model
        self.model = mjx.put_model(mj_model)
        self.frame_skip = int(frame_skip)

    def init(self, qpos, qvel, *, ctrl=None, mocap_pos=None, mocap_quat=None):
        mjx = self._mjx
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
        return jax.lax.fori_loop(0, self.frame_skip, lambda _, d: mjx.step(self.model, d), data)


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


# --------------------------------------------------------------------------- env API
class Env(abc.ABC):
    """Abstract functional env: pure unbatched ``reset``/``step`` and static sizes."""

    @abc.abstractmethod
    def reset(self, rng: jax.Array) -> State:
        """Start an episode; all randomness comes from ``rng``."""

    @abc.abstractmethod
    def step(self, state: State, action) -> State:
        """Advance one env step (``frame_skip`` physics substeps)."""

    @property
    @abc.abstractmethod
    def observation_size(self) -> int: ...

    @property
    @abc.abstractmethod
    def action_size(self) -> int: ...

    @property
    def action_bounds(self) -> tuple[float, float]:
        """Action box (the same for every dimension). Default: D4RL-style [-1, 1]."""
        return (-1.0, 1.0)

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def xp(self):
        """Array module for task maths: ``jax.numpy`` (mjx) or ``numpy`` (mujoco)."""
        return jnp if self.backend == "mjx" else np

    @property
    def unwrapped(self) -> "Env":
        return self


class Wrapper(Env):
    """Delegates everything to ``self.env``; subclasses override reset/step."""

    def __init__(self, env: Env):
        self.env = env

    def reset(self, rng):
        return self.env.reset(rng)

    def step(self, state, action):
        return self.env.step(state, action)

    @property
    def observation_size(self):
        return self.env.observation_size

    @property
    def action_size(self):
        return self.env.action_size

    @property
    def action_bounds(self):
        return self.env.action_bounds

    @property
    def backend(self):
        return self.env.backend

    @property
    def unwrapped(self):
        return self.env.unwrapped

    def __getattr__(self, name):
        # Task attributes (mj_model, maze layout, goal cell ...) stay reachable.
        if name == "env":
            raise AttributeError(name)
        return getattr(self.env, name)


class MjEnv(Env):
    """Base for MuJoCo tasks: holds the model and one physics backend.

    Subclasses build ``mj_model`` and implement ``reset``/``step`` with
    :meth:`pipeline_init` / :meth:`pipeline_step`, writing task maths with ``self.xp``.
    """

    def __init__(self, mj_model, *, backend: str = "mjx", frame_skip: int = 1):
        self.mj_model = mj_model
        self._backend = make_backend(backend, mj_model, frame_skip)
        self.frame_skip = int(frame_skip)

    @property
    def backend(self) -> str:
        return self._backend.name

    @property
    def physics(self):
        """The backend object (``MjxBackend`` / ``MujocoBackend``)."""
        return self._backend

    @property
    def dt(self) -> float:
        """Seconds of simulated time per env step."""
        return float(self.mj_model.opt.timestep) * self.frame_skip

    def pipeline_init(self, qpos, qvel, **fields):
        return self._backend.init(qpos, qvel, **fields)

    def pipeline_step(self, data, ctrl, **fields):
        return self._backend.step(data, ctrl, **fields)


# --------------------------------------------------------------------------- wrappers
def _where(cond, x, y, xp):
    """Select ``x`` where ``cond`` else ``y``, broadcasting a per-env cond over leaves."""
    cond = xp.asarray(cond)
    x = xp.asarray(x)
    if x.ndim > cond.ndim:
        cond = xp.reshape(cond, cond.shape + (1,) * (x.ndim - cond.ndim))
    return xp.where(cond, x, y)


class VmapWrapper(Wrapper):
    """Batched env: ``reset(rng)`` splits ``rng`` into ``batch_size`` keys (or takes a
    ``[B]`` key array when ``batch_size`` is None); ``step`` vmaps over states/actions.

    MJX backend only -- a plain-MuJoCo env is batched with processes instead
    (:class:`GymnasiumEnv` in a ``gymnasium.vector.AsyncVectorEnv``).
    """

    def __init__(self, env: Env, batch_size: int | None = None):
        super().__init__(env)
        if env.backend != "mjx":
            raise ValueError("VmapWrapper needs backend='mjx'; batch plain MuJoCo with "
                             "GymnasiumEnv + gymnasium.vector.AsyncVectorEnv")
        self.batch_size = batch_size

    def reset(self, rng):
        if self.batch_size is not None:
            rng = jax.random.split(rng, self.batch_size)
        return jax.vmap(self.env.reset)(rng)

    def step(self, state, action):
        return jax.vmap(self.env.step)(state, action)


class LoopWrapper(Wrapper):
    """Batched plain-MuJoCo env for tests and references: ``reset`` takes ``[B]`` keys and
    ``step`` a batch of states, run one after another on this one env object (its
    snapshots make that exact). ``obs``, ``reward``, ``done`` and ``info`` are stacked
    into numpy leaves ``[B, ...]``; ``data`` stays a tuple of the B snapshots (their
    ``ncon`` differ). The fast batched path is MJX + :class:`VmapWrapper`; this one exists
    so MJX can be checked against C on batches."""

    def reset(self, rng):
        return _stack([self.env.reset(k) for k in rng])

    def step(self, state, action):
        return _stack([self.env.step(_index(state, i), np.asarray(action[i]))
                       for i in range(len(state.data))])


def _index(state, i):
    rest = jax.tree_util.tree_map(lambda x: x[i], state.replace(data=None))
    return rest.replace(data=state.data[i])


def _stack(states):
    rest = [s.replace(data=None) for s in states]
    stacked = jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *rest)
    return stacked.replace(data=tuple(s.data for s in states))


def batched(env: Env) -> Env:
    """The batched form of an unbatched env: vmap for MJX, a loop for plain MuJoCo."""
    return VmapWrapper(env) if env.backend == "mjx" else LoopWrapper(env)


class SuccessTermination(Wrapper):
    """Ends the episode at the first success (``done`` = 1 there), as D4RL's AntMaze eval
    envs do; for tasks whose env keeps going after success (PointMaze's continuing task,
    Meta-World), so that "timesteps to complete" is where the episode stopped."""

    def step(self, state, action):
        nxt = self.env.step(state, action)
        xp = self.env.xp
        done = xp.maximum(nxt.done, nxt.info["success"]).astype(xp.float32)
        return nxt.replace(done=done)


class EpisodeWrapper(Wrapper):
    """Time limit: ends the episode after ``episode_length`` env steps.

    Writes ``info["steps"]`` (steps taken so far) and ``info["truncation"]`` (1.0 when
    the limit, not the task, ended the episode -- D4RL's ``timeouts``). Put it *inside*
    :class:`VmapWrapper` (it is unbatched) and inside :class:`AutoResetWrapper`.
    """

    def __init__(self, env: Env, episode_length: int):
        super().__init__(env)
        self.episode_length = int(episode_length)

    def reset(self, rng):
        state = self.env.reset(rng)
        xp = self.env.xp
        info = dict(state.info, steps=xp.float32(0), truncation=xp.float32(0))
        return state.replace(info=info)

    def step(self, state, action):
        xp = self.env.xp
        steps = state.info["steps"]
        nxt = self.env.step(state, action)
        steps = steps + 1
        out_of_time = (steps >= self.episode_length)
        truncation = xp.where(out_of_time & (nxt.done == 0), 1.0, 0.0).astype(xp.float32)
        done = xp.where(out_of_time, 1.0, nxt.done).astype(xp.float32)
        info = dict(nxt.info, steps=xp.asarray(steps, xp.float32), truncation=truncation)
        return nxt.replace(done=done, info=info)


class AutoResetWrapper(Wrapper):
    """Starts a new episode inside ``step`` when the previous one is done.

    The state returned by the step that ends an episode keeps that episode's ``obs``,
    ``reward`` and ``done`` = 1 (so learners see the final transition); the *next* call
    of ``step`` resets first and then steps from the fresh state.

    mode="reset" (default): a fresh ``reset`` with a key kept in ``info["reset_rng"]`` --
      every episode gets new randomness (start/goal), which the D4RL-like data and
      evaluation need. Under vmap the reset runs for every env each step (select, not
      branch); for MuJoCo tasks that is one ``forward`` per env step, ~1/frame_skip of the
      step's physics. Decision: correctness of episode randomness over that cost.
    mode="first": mujoco_playground style -- restart from the episode's first state
      (stored in ``info["first_state"]``); no reset cost, but every episode of one env
      repeats the same start and goal.
    """

    def __init__(self, env: Env, mode: str = "reset"):
        super().__init__(env)
        if mode not in ("reset", "first"):
            raise ValueError(f"mode must be 'reset' or 'first', got {mode!r}")
        self.mode = mode

    def reset(self, rng):
        rng, reset_rng = jax.random.split(rng)
        state = self.env.reset(rng)
        info = dict(state.info)
        if self.mode == "reset":
            info["reset_rng"] = reset_rng
        else:
            info["first_state"] = (state.data, state.obs, dict(state.info))
        return state.replace(info=info)

    def _fresh(self, state):
        if self.mode == "reset":
            key, next_key = jax.random.split(state.info["reset_rng"])
            fresh = self.env.reset(key)
            info = dict(fresh.info, reset_rng=next_key)
            return fresh.replace(info=info)
        data, obs, info = state.info["first_state"]
        return state.replace(data=data, obs=obs, reward=state.reward * 0,
                             done=state.done * 0, info=dict(info, first_state=(data, obs, info)))

    def step(self, state, action):
        xp = self.env.xp
        if self.env.backend == "mujoco":
            # Not traced: branch for real (no wasted reset on the CPU path).
            if float(state.done) > 0:
                state = self._fresh(state)
            return self._inner_step(state, action)
        fresh = self._fresh(state)
        done = state.done
        state = jax.tree_util.tree_map(lambda f, s: _where(done > 0, f, s, xp), fresh, state)
        return self._inner_step(state, action)

    def _inner_step(self, state, action):
        extra = {k: state.info[k] for k in ("reset_rng", "first_state") if k in state.info}
        inner = state.replace(info={k: v for k, v in state.info.items() if k not in extra})
        nxt = self.env.step(inner, action)
        return nxt.replace(info=dict(nxt.info, **extra))


def wrap_for_training(env: Env, episode_length: int, batch_size: int | None = None,
                      auto_reset: str | None = "reset") -> Env:
    """EpisodeWrapper -> AutoResetWrapper (optional) -> VmapWrapper, the usual stack."""
    env = EpisodeWrapper(env, episode_length)
    if auto_reset is not None:
        env = AutoResetWrapper(env, mode=auto_reset)
    return VmapWrapper(env, batch_size)


# --------------------------------------------------------------------------- gymnasium
def _make_gymnasium_base():
    import gymnasium

    return gymnasium.Env


class GymnasiumEnv(_make_gymnasium_base()):  # type: ignore[misc]
    """A :class:`gymnasium.Env` over a functional env (intended: backend="mujoco").

    ``step`` returns ``terminated = done and not truncation``, ``truncated =
    info["truncation"]`` (wrap the functional env in :class:`EpisodeWrapper` first to get
    a time limit; Gymnasium's own ``TimeLimit`` also works). ``info`` holds the State's
    info as Python floats / numpy arrays, including ``"success"``.

    ``env_fn`` is a zero-argument callable building the functional env, so that the
    adapter pickles cheaply into ``gymnasium.vector.AsyncVectorEnv`` workers (each worker
    builds its own MuJoCo model). With an MJX env, reset/step are jitted once.
    """

    metadata = {"render_modes": []}

    def __init__(self, env_fn: Callable[[], Env], seed: int = 0):
        import gymnasium

        self.fenv = env_fn()
        lo, hi = self.fenv.action_bounds
        self.action_space = gymnasium.spaces.Box(lo, hi, (self.fenv.action_size,), np.float32)
        self.observation_space = gymnasium.spaces.Box(
            -np.inf, np.inf, (self.fenv.observation_size,), np.float32)
        if self.fenv.backend == "mjx":
            self._reset, self._step = jax.jit(self.fenv.reset), jax.jit(self.fenv.step)
        else:
            self._reset, self._step = self.fenv.reset, self.fenv.step
        self._rng = jax.random.PRNGKey(seed)
        self.state: State | None = None

    @staticmethod
    def _info(state: State) -> dict:
        return {k: (np.asarray(v) if np.ndim(v) else float(v))
                for k, v in state.info.items() if k not in ("reset_rng", "first_state")}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._rng = jax.random.PRNGKey(seed)
        self._rng, key = jax.random.split(self._rng)
        self.state = self._reset(key)
        return np.asarray(self.state.obs, np.float32), self._info(self.state)

    def step(self, action):
        self.state = self._step(self.state, np.asarray(action, np.float32))
        s = self.state
        trunc = bool(float(s.info.get("truncation", 0.0)) > 0)
        term = bool(float(s.done) > 0) and not trunc
        return (np.asarray(s.obs, np.float32), float(s.reward), term, trunc, self._info(s))
