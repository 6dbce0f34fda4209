"""A batch of task envs behind one interface, for skill execution and evaluation.

`reset(keys) -> State` and `step(state, action) -> State` over E envs (leaves [E, ...]).
MJX envs are vmapped and traceable; plain MuJoCo envs (kitchen, which MJX cannot load, or
any task with backend "mujoco") step on the host, in this process or in worker processes,
with the same results either way. The batch also says how a program around its steps
runs, so the training loop has one body for both: `scan` (a `lax.scan`, or a Python loop
on the host), `piece` (how a traceable part between host steps is compiled), `program`
(how the whole is), `members` (a population's vmap, or its members one after another).
"""
from __future__ import annotations

import multiprocessing as mp
import os
import weakref
from functools import partial
from typing import Callable, Optional, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from dcsl_jax import sharding
from dcsl_jax.envs import make_env
from dcsl_jax.envs.core import Env
from dcsl_jax.envs.wrappers import (EpisodeWrapper, LoopWrapper, SuccessTermination,
                                    VmapWrapper, index_state, stack_states)
from dcsl_jax.tasks import ENVS, get_task


class EnvBatch(Protocol):
    host: bool          # the envs step on the host (not traceable)
    streams: bool       # streaming collection (agents/stream.py) can run on it
    label: str          # what a progress bar adds to the stage's name
    summary: dict       # what a run's summary records of the batch

    def reset(self, keys): ...

    def step(self, state, action): ...

    def scan(self, body, carry, xs, active=None): ...

    def piece(self, fn, **jit_kwargs): ...

    def program(self, fn): ...

    def members(self, fn, in_axes=0, mesh=None): ...

    def close(self) -> None: ...


def _masked(body):
    """`body(carry, x) -> (carry, y)` that leaves the carry as it was where `active` is
    false: the body of a masked `lax.scan` over (xs, active)."""
    def masked(c, xa):
        x, a = xa
        new, y = body(c, x)
        return jax.tree_util.tree_map(lambda n, o: jnp.where(a, n, o), new, c), y
    return masked


def _stack(trees):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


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
    """E MJX envs: `jax.vmap` of the unbatched env; reset/step are traceable, so a loop
    around them is one `lax.scan` and the whole is one jitted program."""
    host, streams, label, summary = False, True, "", {}

    def __init__(self, env: Env):
        self.env, self._batched = env, VmapWrapper(env)

    def reset(self, keys):
        return self._batched.reset(keys)

    def step(self, state, action):
        return self._batched.step(state, action)

    def scan(self, body, carry, xs, active=None):
        """`lax.scan(body, carry, xs)` -> (carry, ys, weights [len(xs)]). `active` [len(xs)]
        bool: an inactive iteration leaves the carry as it was and weighs 0 (its y is
        computed and ignored, so a partial loop compiles nothing new)."""
        xs = jax.tree_util.tree_map(jnp.asarray, xs)
        if active is None:
            carry, ys = jax.lax.scan(body, carry, xs)
            return carry, ys, jnp.ones(jax.tree_util.tree_leaves(xs)[0].shape[0], jnp.float32)
        carry, ys = jax.lax.scan(_masked(body), carry, (xs, jnp.asarray(active)))
        return carry, ys, jnp.asarray(active).astype(jnp.float32)

    def piece(self, fn, **jit_kwargs):
        """A traceable part of the program: traced into the enclosing one as it is."""
        return fn

    def program(self, fn):
        """The whole program around the envs: one `jax.jit`."""
        return jax.jit(fn)

    def members(self, fn, in_axes=0, mesh=None):
        """A population's members: `jit(vmap(fn, in_axes))`, on a mesh of several devices
        each device's members (`sharding.seed_vmap`)."""
        return sharding.seed_vmap(fn, mesh, in_axes)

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
    in either process, so W changes no result (tested) and is not part of the config.

    A loop around host steps is a Python loop whose traceable parts (`piece`) are each
    jitted; the whole (`program`) is plain Python over them.

    Decision: no streaming collection (`streams` False; the batch collects synchronous
    episodes). Streaming restarts some envs mid-batch by a per-env `jnp.where` between
    fresh and running states (agents/stream.py); a host state's envs are MuJoCo
    snapshots (in this process, or held by the workers), not arrays, so that select
    would be a second, host-side implementation of the collection loop."""
    host, streams, label = True, False, " (host)"

    def __init__(self, env: Env, workers: int = 0, env_fn: Optional[Callable[[], Env]] = None):
        self.env, self.workers, self._conns = env, int(workers), []
        self.summary = {"env_workers": self.workers}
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

    def scan(self, body, carry, xs, active=None):
        """MjxBatch.scan as a Python loop over the leading axis of xs (host values); with
        `active`, only the active iterations run (they must come first), each weighing 1."""
        xs = jax.tree_util.tree_map(np.asarray, xs)
        n = jax.tree_util.tree_leaves(xs)[0].shape[0]
        if active is not None:
            n = int(np.sum(np.asarray(active)))
        ys = []
        for i in range(n):
            carry, y = body(carry, jax.tree_util.tree_map(lambda x: x[i], xs))
            ys.append(y)
        return carry, _stack(ys), jnp.ones(n, jnp.float32)

    def piece(self, fn, **jit_kwargs):
        """A traceable part between host steps: jitted on its own."""
        return jax.jit(fn, **jit_kwargs)

    def program(self, fn):
        """The whole: Python around the jitted pieces."""
        return fn

    def members(self, fn, in_axes=0, mesh=None):
        """A population's members one after another (the host's envs cannot be vmapped):
        fn of member k's slice of each argument mapped over (axis 0; None: shared),
        the outputs stacked as `jax.vmap`'s. On this process's default device."""
        if mesh is not None and mesh.size > 1:
            raise ValueError("host envs run their members one after another on one device; "
                             "several devices need MJX envs")

        def run(*args):
            axes = in_axes if isinstance(in_axes, (tuple, list)) else (in_axes,) * len(args)
            mapped = [a for a, ax in zip(args, axes) if ax is not None]
            count = jax.tree_util.tree_leaves(mapped[0])[0].shape[0]
            pick = lambda a, ax, k: a if ax is None else jax.tree_util.tree_map(
                lambda x: x[k], a)
            return _stack([fn(*(pick(a, ax, k) for a, ax in zip(args, axes)))
                           for k in range(count)])
        return run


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
