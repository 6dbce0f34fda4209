"""``GymnasiumEnv``: a ``gymnasium.Env`` over a functional env (plain MuJoCo, for
``gymnasium.vector.AsyncVectorEnv`` workers)."""

from __future__ import annotations

from typing import Callable

import jax
import numpy as np

from dcsl_jax.envs.core import Env, State

__all__ = ["GymnasiumEnv"]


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
