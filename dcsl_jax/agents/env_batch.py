"""A batch of task envs behind one interface, for skill execution and evaluation.

`reset(keys) -> State` and `step(state, action) -> State` over E envs (leaves [E, ...]);
`host` says where the envs step. MJX envs are vmapped and traceable (`host` False); plain
MuJoCo envs (kitchen, which MJX cannot load, or any task with backend "mujoco") step on
the host, in this process or in worker processes, with the same results either way.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import weakref
from functools import partial
from typing import Callable, Optional, Protocol

import jax
import numpy as np

from dcsl_jax.envs import make_env
from dcsl_jax.envs.core import Env
from dcsl_jax.envs.wrappers import (EpisodeWrapper, LoopWrapper, SuccessTermination,
                                    VmapWrapper, index_state, stack_states)
from dcsl_jax.tasks import ENVS, get_task


class EnvBatch(Protocol):
    host: bool

    def reset(self, keys): ...

    def step(self, state, action): ...

    def close(self) -> None: ...


def make_task_env(task_name: str, backend: str = "mjx", episode_length: int | None = None,
                  **env_kwargs) -> Env:
    """The task's env for downstream RL and evaluation (unbatched): the task's
    downstream kwargs (e.g. PointMaze's fixed cells; `env_kwargs` override them), success
    ends the episode where the task table says so (`Task.terminate_on_success`), and the
    time limit (`episode_length`, default the task's)."""
    task = get_task(task_name)
    env = make_env(task.env, backend=backend, **{**task.downstream_env_kwargs, **env_kwargs})
    if task.terminate_on_success:
        env = SuccessTermination(env)
    return EpisodeWrapper(env, episode_length or task.max_steps)


def task_backend(task_name: str, backend: str) -> str:
    """The backend a task's envs run on: `backend`, or plain MuJoCo where the task
    table says the env has no MJX model."""
    return backend if ENVS[get_task(task_name).env].mjx else "mujoco"


class MjxBatch:
    """E MJX envs: `jax.vmap` of the unbatched env; reset/step are traceable."""
    host = False

    def __init__(self, env: Env):
        self.env, self._batched = env, VmapWrapper(env)

    def reset(self, keys):
        return self._batched.reset(keys)

    def step(self, state, action):
        return self._batched.step(state, action)

    def close(self) -> None:
        pass


def _worker(conn, env_fn):
    os.environ["JAX_PLATFORMS"] = "cpu"   # a worker never needs an accelerator
    env, states = env_fn(), []
    while True:
        cmd, data = conn.recv()
        if cmd == "close":
            return
        try:
            if cmd == "set":
                states = list(data)
                conn.send(None)
            else:   # "step"
                states = [env.step(s, np.asarray(a)) for s, a in zip(states, data)]
                conn.send(stack_states(states).replace(data=None))
        except Exception as err:   # hand it to the parent instead of hanging it
            conn.send(err)


class HostBatch:
    """E plain-MuJoCo envs stepped on the host; obs / reward / done / info are stacked
    numpy leaves. `workers` = 0: one env object steps the batch in this process (the
    state's `data` holds the E snapshots). `workers` = W > 0: W spawned processes each
    step a contiguous slice with their own env (built by the picklable `env_fn`); resets
    stay here (they may use jax keys) and the reset states are sent to the workers, which
    keep the snapshots (the returned state's `data` is None, and `step` must be given the
    state its previous call returned).

    Decision: an own worker pool rather than `gymnasium.vector.AsyncVectorEnv`: the
    training batch (num_envs) and the evaluation batch (eval_episodes) differ and one pool
    serves both; each env's trajectory is the same C computation from the same snapshot
    in either process, so W changes no result (tested) and is not part of the config."""
    host = True

    def __init__(self, env: Env, workers: int = 0, env_fn: Optional[Callable[[], Env]] = None):
        self.env, self.workers, self._conns = env, int(workers), []
        self._loop = LoopWrapper(env)
        if self.workers:
            if env_fn is None:
                raise ValueError("env workers need a picklable env_fn (the task's env)")
            ctx = mp.get_context("spawn")
            for _ in range(self.workers):
                parent, child = ctx.Pipe()
                ctx.Process(target=_worker, args=(child, env_fn), daemon=True).start()
                child.close()
                self._conns.append(parent)
            weakref.finalize(self, HostBatch._shutdown, list(self._conns))

    @staticmethod
    def _shutdown(conns):
        for c in conns:
            try:
                c.send(("close", None))
                c.close()
            except (OSError, BrokenPipeError):
                pass

    def close(self) -> None:
        HostBatch._shutdown(self._conns)
        self._conns = []

    def _slices(self, n):
        bounds = np.linspace(0, n, min(self.workers, n) + 1).astype(int)
        return list(zip(self._conns, bounds[:-1], bounds[1:]))

    def _ask(self, msgs):
        for conn, data in msgs:
            conn.send(data)
        replies = [conn.recv() for conn, _ in msgs]
        for r in replies:
            if isinstance(r, Exception):
                raise r
        return replies

    def reset(self, keys):
        state = self._loop.reset(keys)
        if self.workers:
            self._n = len(state.data)
            self._ask([(c, ("set", [index_state(state, i) for i in range(a, b)]))
                       for c, a, b in self._slices(self._n)])
        return state

    def step(self, state, action):
        action = np.asarray(action)
        if not self.workers:
            return self._loop.step(state, action)
        parts = self._ask([(c, ("step", action[a:b])) for c, a, b in self._slices(self._n)])
        return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *parts)


def task_envs(task_name: str, backend: str, episode_length: int, env: Optional[Env] = None,
              workers: int = 0) -> EnvBatch:
    """The batch of a task's envs on `task_backend(task_name, backend)`; `env` (an
    unbatched task env, e.g. with another goal) replaces `make_task_env`'s, and
    `workers` > 0 steps plain-MuJoCo envs in that many processes (which build the task's
    own env: a given `env` cannot be sent to them)."""
    backend = task_backend(task_name, backend)
    env_fn = None if env is not None else partial(make_task_env, task_name, backend,
                                                  episode_length)
    env = env if env is not None else env_fn()
    if env.backend == "mjx":
        return MjxBatch(env)
    return HostBatch(env, workers, env_fn)


__all__ = ["EnvBatch", "MjxBatch", "HostBatch", "make_task_env", "task_backend", "task_envs"]
