"""Downstream RL on plain-MuJoCo envs: the algorithm of `downstream.make_train` with the
env on the host (FrankaKitchen: MJX cannot load it, envs/kitchen.py; or any task with
`dcfg.backend == "mujoco"`).

Per iteration, exactly as make_train: split the state's key into (rng, reset, rollout,
updates); reset `num_envs` envs with `split(reset, num_envs)`; one synchronous episode of
`steps_per_episode` low-level steps with step keys `split(rollout, steps)`; then
`agent.remember`, `agent.ready` and the `num_envs * updates_per_episode` updates in one
jitted `lax.scan`. Evaluation: the greedy policy on the fixed episodes of
`make_evaluate` (keys from `dcfg.eval_seed`); the references likewise.

The low-level step is `skill_env.step`'s two halves around the env, `skill_env.choose`
(observe, policy, new skill where the last one ended, decoder action) and
`skill_env.advance` (skill end test, the skill transition, episode bookkeeping), jitted
once each; only `env.step` runs on the host. Env stepping (`HostEnvs`):
  * workers=0: in this process, one env object over the batch (`core.LoopWrapper`, what
    skill_env.rollout does for backend "mujoco");
  * workers=W > 0: W spawned processes, each stepping a contiguous slice of the batch
    with its own env object (built by a picklable `env_fn`); resets stay in this process
    (they may use jax keys), the reset states are sent to the workers.
Decision: own worker pool rather than `gymnasium.vector.AsyncVectorEnv` -- the training
batch (num_envs) and the evaluation batch (eval_episodes) differ, and W <= cores workers
serve both; each env's trajectory is the same C computation from the same snapshot in
either process, so workers=W gives results identical to workers=0 (tested), and W is
not part of the config (a resume may change it).

Extra metric: where the env's info has "completed" (kitchen: subtasks done) and
"task_*" flags, `subtasks` = completed / number of flags at the episode's last live step
(train_subtasks, eval_subtasks, the references, the summary).
"""
from __future__ import annotations

import dataclasses
import functools
import multiprocessing as mp
import os
import weakref

import jax
import jax.numpy as jnp
import numpy as np

from dcsl_jax.agents import skill_env
from dcsl_jax.agents.downstream import (AGENTS, DownstreamConfig, TrainState, make_learn,
                                        prior_policy, random_policy)
from dcsl_jax.envs.wrappers import batched, index_state as _index, stack_states as _stack
from dcsl_jax.skills import SkillSet
from dcsl_jax.tasks import ENVS, get_task


def needs_host(dcfg: DownstreamConfig) -> bool:
    """The task's env cannot run under MJX (its module says MJX_UNSUPPORTED) or the config
    asks for plain MuJoCo."""
    spec = ENVS[get_task(dcfg.task).env]
    return dcfg.backend == "mujoco" or not spec.mjx


def host_config(dcfg: DownstreamConfig) -> DownstreamConfig:
    return dataclasses.replace(dcfg, backend="mujoco")


# ------------------------------------------------------------------ env stepping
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
                conn.send(_stack(states).replace(data=None))
        except Exception as err:   # hand it to the parent instead of hanging it
            conn.send(err)


class HostEnvs:
    """Batched host env stepping: `reset(keys) -> stacked State` (in this process),
    `step(actions) -> State` (obs/reward/done/info stacked; data None with workers)."""

    def __init__(self, env, workers: int = 0, env_fn=None):
        self.env, self.workers, self._state, self._conns = env, int(workers), None, []
        if self.workers:
            if env_fn is None:
                raise ValueError("env workers need a picklable env_fn (the task's env)")
            ctx = mp.get_context("spawn")
            for _ in range(self.workers):
                parent, child = ctx.Pipe()
                ctx.Process(target=_worker, args=(child, env_fn), daemon=True).start()
                child.close()
                self._conns.append(parent)
            weakref.finalize(self, HostEnvs._shutdown, list(self._conns))

    @staticmethod
    def _shutdown(conns):
        for c in conns:
            try:
                c.send(("close", None))
                c.close()
            except (OSError, BrokenPipeError):
                pass

    def close(self):
        HostEnvs._shutdown(self._conns)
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
        state = batched(self.env).reset(keys)
        if self.workers:
            self._n = len(state.data)
            self._ask([(c, ("set", [_index(state, i) for i in range(a, b)]))
                       for c, a, b in self._slices(self._n)])
        else:
            self._state = state
        return state

    def step(self, action):
        action = np.asarray(action)
        if not self.workers:
            self._state = batched(self.env).step(self._state, action)
            return self._state
        parts = self._ask([(c, ("step", action[a:b])) for c, a, b in self._slices(self._n)])
        return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *parts)


# ------------------------------------------------------------------ the step around the env
@functools.partial(jax.jit, static_argnums=(1,))
def _advance(skills, max_skill_steps, carry, completed, nxt):
    """skill_env.advance, plus the subtasks completed by the last live step."""
    completed = jnp.where(carry.alive, nxt["completed"], completed)
    carry, out = skill_env.advance(skills, max_skill_steps, carry, nxt["obs"], nxt["reward"],
                                   nxt["done"], nxt["truncation"], nxt["success"])
    return carry, completed, out


def make_host_rollout(envs: HostEnvs, skills: SkillSet, make_policy, num_steps: int,
                      max_skill_steps: int):
    """rollout(params, keys, rng, policy_state=()) -> (final SkillCarry (env_state None),
    stats {success, timesteps, return, skills[, subtasks]} [E], StepOut [T, E]):
    skill_env.rollout's episode with the policy `make_policy(params)` (jitted steps)."""
    choose = jax.jit(lambda params, c, o, k: skill_env.choose(skills, make_policy(params),
                                                               c, o, k))
    advance = functools.partial(_advance, skills, max_skill_steps)   # one compile for all

    def rollout(params, keys, rng, policy_state=()):
        state = envs.reset(keys)
        carry = skill_env.initial_carry(skills, len(keys), policy_state)
        flags = sum(k.startswith("task_") for k in state.info)
        has_completed = "completed" in state.info and flags > 0
        obs = state.obs
        completed = jnp.zeros(len(keys), jnp.float32)
        outs = []
        for k in jax.random.split(rng, num_steps):
            carry, action = choose(params, carry, obs, k)
            nxt = envs.step(action)
            info = nxt.info
            fields = dict(obs=nxt.obs, reward=nxt.reward, done=nxt.done,
                          truncation=info["truncation"], success=info["success"],
                          completed=np.asarray(info["completed"] if has_completed
                                               else np.zeros(len(keys)), np.float32))
            carry, completed, out = advance(carry, completed, fields)
            obs = nxt.obs
            outs.append(out)
        stats = skill_env.episode_stats(carry, num_steps)
        if has_completed:
            stats["subtasks"] = completed / flags
        return carry, stats, jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *outs)
    return rollout


# ------------------------------------------------------------------ training
def make_host_train(dcfg: DownstreamConfig, skills: SkillSet, env=None, workers: int = 0):
    """(init(rng) -> TrainState, chunk(state, n_active) -> (state, metrics), envs): the
    make_train algorithm with host env steps (module docstring); `chunk` runs
    ceil(n_active / num_envs) iterations then one evaluation (make_train's masking:
    an iteration runs if it starts before n_active)."""
    dcfg = host_config(dcfg)
    env_fn = None if env is not None else functools.partial(
        skill_env.make_task_env, dcfg.task, "mujoco", dcfg.steps_per_episode)
    env = env or env_fn()
    envs = HostEnvs(env, workers, env_fn)
    agent = AGENTS[dcfg.agent](dcfg, skills)
    max_skill = dcfg.max_skill_steps or skills.max_skill_steps
    steps = dcfg.steps_per_episode
    explore = make_host_rollout(envs, skills, lambda a: agent.policy(a, True), steps, max_skill)
    evaluate = make_host_evaluate(dcfg, skills, envs, lambda a: agent.policy(a, False))

    init, learn = make_learn(dcfg, agent)
    learn = jax.jit(learn)

    def iteration(state: TrainState):
        rng, rng_reset, rng_roll, rng_upd = jax.random.split(state.rng, 4)
        _, stats, out = explore(state.agent, jax.random.split(rng_reset, dcfg.num_envs),
                                rng_roll, agent.policy_state(dcfg.num_envs))
        state, info = learn(state, out, rng, rng_upd)
        return state, {**{f"train_{k}": jnp.mean(v) for k, v in stats.items()}, **info}

    def chunk(state: TrainState, n_active: int):
        infos = []
        for _ in range(-(-int(n_active) // dcfg.num_envs)):
            state, info = iteration(state)
            infos.append(jax.device_get(info))
        metrics = {k: float(np.mean([i[k] for i in infos])) for k in infos[0]} if infos else {}
        stats = evaluate(state.agent, agent.policy_state(dcfg.num_eval))
        metrics.update({f"eval_{k}": v for k, v in stats.items()})
        return state, metrics

    return init, chunk, envs


def make_host_evaluate(dcfg: DownstreamConfig, skills: SkillSet, envs: HostEnvs, make_policy):
    """evaluate(params, policy_state=()) -> {success, timesteps, return, skills[,
    subtasks]} host-float means over make_evaluate's fixed episodes."""
    max_skill = dcfg.max_skill_steps or skills.max_skill_steps
    rollout = make_host_rollout(envs, skills, make_policy, dcfg.steps_per_episode, max_skill)
    keys_reset, key_run = jax.random.split(jax.random.PRNGKey(dcfg.eval_seed))
    keys = jax.random.split(keys_reset, dcfg.num_eval)

    def evaluate(params, policy_state=()):
        _, stats, _ = rollout(params, keys, key_run, policy_state)
        return {k: float(jnp.mean(v)) for k, v in stats.items()}
    return evaluate


def host_references(dcfg: DownstreamConfig, skills: SkillSet, envs: HostEnvs) -> dict:
    """Prior-drawn and random-skill results on the evaluation episodes."""
    return {name: make_host_evaluate(dcfg, skills, envs, lambda _, p=policy: p)(())
            for name, policy in (("prior", prior_policy(skills)),
                                 ("random", random_policy(skills)))}


# ------------------------------------------------------------------ runner stage
def make_host_stage(dcfg: DownstreamConfig, skills: SkillSet, env=None, workers: int = 0):
    """The runner Stage of agents/stage.make_stage for host envs: seeds one after another
    in each chunk (seed k: key PRNGKey(seed + k), the single-seed run), the state a
    [seeds]-stacked TrainState, the same metrics columns, summary and plot."""
    from dcsl_jax.agents.stage import RUN_FILES, _row, seed_keys, summarize
    from dcsl_jax.runner import Stage
    dcfg = host_config(dcfg)
    init, chunk, envs = make_host_train(dcfg, skills, env, workers)
    keys = seed_keys(dcfg)
    stack = lambda items: jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *items)

    def init_all():
        return stack([jax.jit(init)(k) for k in keys])

    def advance(state, n):
        states, rows = [], []
        for k in range(dcfg.seeds):
            s, m = chunk(jax.tree_util.tree_map(lambda x: x[k], state), n)
            states.append(s)
            rows.append(m)
        metrics = {key: np.array([r[key] for r in rows]) for key in rows[0]}
        return stack(states), _row(metrics)

    def finish(state, rows, run_dir, first_chunk_s):
        refs = host_references(dcfg, skills, envs)
        summary = summarize(dcfg, rows, refs, first_chunk_s, run_dir)
        last = rows[-1] if rows else {}
        if "eval_subtasks" in last:
            values = ([float(last[f"eval_subtasks/s{k}"]) for k in range(dcfg.seeds)]
                      if dcfg.seeds > 1 else [float(last["eval_subtasks"])])
            summary["final"]["subtasks"] = {"mean": float(np.mean(values)),
                                            "std": float(np.std(values)), "per_seed": values}
        summary["env_workers"] = workers
        if run_dir:
            from dcsl_jax.plots import plot_learning_curves
            plot_learning_curves(rows, refs, dcfg, run_dir / "learning_curves.png")
        envs.close()
        return summary

    return Stage(name=f"{dcfg.agent} {dcfg.task} (host)", config_json=dcfg.to_json(),
                 total=dcfg.episodes, chunk=dcfg.eval_every, init=init_all, advance=advance,
                 count=lambda s: int(np.asarray(s.episodes).reshape(-1)[0]), finish=finish,
                 checkpoint_every=dcfg.checkpoint_every or dcfg.eval_every, unit="episode",
                 may_change=("episodes",), run_files=RUN_FILES,
                 postfix=lambda row: {"eval_success": f"{row['eval_success']:.2f}"})


__all__ = ["needs_host", "host_config", "HostEnvs", "make_host_rollout", "make_host_train",
           "make_host_evaluate", "host_references", "make_host_stage"]
