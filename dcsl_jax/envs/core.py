"""The env API: ``State``, the functional ``Env`` and ``Wrapper``, and ``MjEnv``.

An env is two pure, unbatched functions, ``reset(rng) -> State`` and ``step(State,
action) -> State``, plus static sizes; everything that changes lives in the returned
State, the env object holds only constants. Batching is ``jax.vmap`` (``wrappers``);
the physics behind ``MjEnv`` is one of two backends with one API (``backends``: MJX,
plain MuJoCo). The contract and how to write an env: docs/envs_core.md.
"""

from __future__ import annotations

import abc
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from dcsl_jax.envs.backends import make_backend

__all__ = ["State", "Env", "Wrapper", "MjEnv"]


@flax.struct.dataclass
class State:
    """One environment's state after reset or step (a pytree; batched under vmap).

    Attributes:
      data: the physics state: ``mjx.Data`` (mjx backend) or
        :class:`~dcsl_jax.envs.backends.MjSnapshot` (mujoco backend).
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

