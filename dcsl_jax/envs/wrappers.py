"""Wrappers over the env API: batching (``VmapWrapper`` for MJX, ``LoopWrapper`` for plain
MuJoCo), episode ends (``EpisodeWrapper`` time limit, ``SuccessTermination``) and
``AutoResetWrapper`` (mujoco_playground / brax style); ``wrap_for_training`` stacks them.
``index_state`` / ``stack_states`` move between a batch of plain-MuJoCo states and its
members (their snapshots stay a tuple: their ``ncon`` differ).
"""

from __future__ import annotations

import jax
import numpy as np

from dcsl_jax.envs.core import Env, Wrapper

__all__ = ["VmapWrapper", "LoopWrapper", "index_state", "stack_states", "batched",
           "SuccessTermination", "EpisodeWrapper", "AutoResetWrapper", "wrap_for_training"]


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
    (:class:`~dcsl_jax.envs.gym.GymnasiumEnv` in a ``gymnasium.vector.AsyncVectorEnv``).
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
        return stack_states([self.env.reset(k) for k in rng])

    def step(self, state, action):
        return stack_states([self.env.step(index_state(state, i), np.asarray(action[i]))
                             for i in range(len(state.data))])


def index_state(state, i):
    """Member ``i`` of a batch of plain-MuJoCo states (``data`` a tuple of snapshots)."""
    rest = jax.tree_util.tree_map(lambda x: x[i], state.replace(data=None))
    return rest.replace(data=state.data[i])


def stack_states(states):
    """One batch of plain-MuJoCo states: numpy leaves ``[B, ...]``, ``data`` a tuple."""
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

