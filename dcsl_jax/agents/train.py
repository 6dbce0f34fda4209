"""Downstream RL with the extracted skills: one `make_train` for every skill-level agent
and every env batch, evaluation on fixed seeded episodes, the prior-drawn and
random-skill references.

Evaluation: every `eval_every` episodes (a runner chunk) the greedy policy runs
`eval_episodes` episodes whose resets come from a FIXED key (`eval_seed`), the same for
every seed, every evaluation and the references; reported: success rate, timesteps to
complete (failures count the episode's length, as the paper's tables), return. References on
those same episodes: skills drawn from the learned prior p(z|s), and uniform random
skills z ~ U(-1, 1)^Z.
"""
from __future__ import annotations

import functools
import hashlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dcsl_jax.agents import health, stream
from dcsl_jax.agents.agent import Agent
from dcsl_jax.agents.config import AGENTS, DownstreamConfig
from dcsl_jax.agents.env_batch import EnvBatch, task_backend, task_envs
from dcsl_jax.agents.skill_env import (END_REASONS, Policy, duration_histogram,
                                       episode_stats, make_rollout, skill_end_stats, stateless)
from dcsl_jax.extraction.skillset import SkillSet
from dcsl_jax.tasks import get_task


class DownstreamState(struct.PyTreeNode):
    """One seed's downstream state: what Orbax saves."""
    agent: Any
    buffer: Any
    rng: jax.Array
    episodes: jax.Array      # i32 episodes rolled out
    updates: jax.Array       # i32 gradient updates done
    # i32 [len(END_REASONS), max_skill_steps + 1]: the training skills by why they ended
    # and their duration (skill_env.duration_histogram), over the whole run
    skill_hist: jax.Array
    counted: jax.Array       # i32 episodes the runner's schedule has counted (<= episodes)
    # i32 the episode count at which an update first came out non-finite (-1: never);
    # from then on the member takes no update (agents/health.py)
    halted: jax.Array
    collection: Any = None   # streaming envs between chunks (agents/stream.py), else None


def prior_policy(skills: SkillSet) -> Policy:
    """Reference: z ~ p(z | s), the learned skill prior (on the skills' dims of the
    high-level view)."""
    def policy(obs, rng):
        mean, log_std = skills.prior(obs[..., :skills.obs_dim])
        return jnp.tanh(mean + jnp.exp(log_std) * jax.random.normal(rng, mean.shape))
    return stateless(policy)


def random_policy(skills: SkillSet) -> Policy:
    """Reference: z ~ U(-1, 1)^Z, uniform random skills."""
    return stateless(lambda obs, rng: jax.random.uniform(
        rng, (obs.shape[0], skills.skill_dim), minval=-1.0, maxval=1.0))


def executed_skills(dcfg: DownstreamConfig, skills: SkillSet) -> SkillSet:
    """The skills as `dcfg` executes them: with `dcfg.termination_threshold` set, every
    member's target threshold replaced by it (the override of the skills' own
    max_skill_steps, `dcfg.max_skill_steps`, is applied by skill_env.max_skill_steps_of);
    else `skills` unchanged. Applied where make_train and make_evaluate take the skills,
    so training, evaluation and both references run the same rule. Idempotent."""
    if dcfg.termination_threshold is None:
        return skills
    rule = skills.rule
    threshold = jnp.full_like(rule.threshold, dcfg.termination_threshold)
    return skills.replace(execution=rule.replace(threshold=threshold))


def dcfg_envs(dcfg: DownstreamConfig, env=None, workers: int = 0) -> EnvBatch:
    """The env batch of dcfg's task, backend and episode length (`env`: another
    unbatched task env; `workers`: processes stepping plain-MuJoCo envs)."""
    return task_envs(dcfg.task, dcfg.backend, dcfg.steps_per_episode, env, workers)


def make_evaluate(dcfg: DownstreamConfig, skills: SkillSet, envs: EnvBatch, make_policy,
                  readings=None):
    """evaluate(params, policy_state=()) -> {success, timesteps, return, skills[,
    subtasks]} means over the fixed evaluation episodes of the Policy
    `make_policy(params)` (resets and its sampling keys from dcfg.eval_seed); with an
    agent's `readings(params, out)`, also those, on tasks whose episodes end at success
    (`Task.terminate_on_success`: there a successful episode's return is exact; on tasks
    that only truncate, Q's value past the time limit has no measured counterpart)."""
    if not get_task(dcfg.task).terminate_on_success:
        readings = None
    skills = executed_skills(dcfg, skills)
    rollout = make_rollout(envs, skills, make_policy, dcfg.steps_per_episode,
                           dcfg.max_skill_steps, dcfg.goal_dims)
    keys_reset, key_run = jax.random.split(jax.random.PRNGKey(dcfg.eval_seed))
    keys = jax.random.split(keys_reset, dcfg.num_eval)

    def evaluate(params, policy_state=()):
        carry, out = rollout(params, keys, key_run, policy_state)
        stats = {k: jnp.mean(v) for k, v in episode_stats(carry, dcfg.steps_per_episode).items()}
        extra = readings(params, out) if readings is not None else {}
        return {**stats, **skill_end_stats(out), **extra}
    return evaluate


REFERENCES = {"prior": prior_policy, "random": random_policy}


def reference_stats(dcfg: DownstreamConfig, envs: EnvBatch):
    """stats(skills) -> {"prior": ..., "random": ...}: the references' evaluation of
    `skills`, a function of the skills (traceable on MJX envs: a population vmaps it
    over its members' skills)."""
    def stats(skills: SkillSet) -> dict:
        return {name: make_evaluate(dcfg, skills, envs, lambda _, p=make(skills): p)(())
                for name, make in REFERENCES.items()}
    return stats


def references(dcfg: DownstreamConfig, skills: SkillSet, envs: EnvBatch) -> dict:
    """Prior-drawn and random-skill results on the evaluation episodes (host floats)."""
    out = envs.program(reference_stats(dcfg, envs))(skills)
    return jax.tree_util.tree_map(float, jax.device_get(out))


def make_learn(dcfg: DownstreamConfig, agent: Agent, hist_steps: int, init_collection=None):
    """(init(rng) -> DownstreamState, learn(state, out, rng, rng_upd) -> (state, metrics)):
    what follows a rollout of num_envs episodes (`out`: its [T, E] StepOut): remember
    them, then num_envs * updates_per_episode updates (kept only once the buffer is
    `ready`, while the member has not halted, and where finite: health.guarded_update).
    `hist_steps` sizes the skill-duration histogram."""
    num_updates = dcfg.num_envs * dcfg.updates_per_episode
    step = health.guarded_update(agent.update)

    def init(rng):
        rng_agent, rng = jax.random.split(rng)
        zero = jnp.zeros((), jnp.int32)
        collection = None
        if init_collection is not None:
            rng, rng_envs = jax.random.split(rng)
            collection = init_collection(rng_envs)
        return DownstreamState(agent=agent.init(rng_agent), buffer=agent.init_buffer(),
                               rng=rng, episodes=zero, updates=zero,
                               skill_hist=jnp.zeros((len(END_REASONS), hist_steps + 1),
                                                    jnp.int32),
                               counted=zero, halted=jnp.full((), -1, jnp.int32),
                               collection=collection)

    def learn(state: DownstreamState, out, rng, rng_upd):
        buffer = agent.remember(state.buffer, out)
        ready = agent.ready(buffer)

        def one_update(carry, k):
            agent_state, broken = carry
            agent_state, metrics, ok, broke = step(agent_state, buffer, k,
                                                   ready & (state.halted < 0) & ~broken)
            return (agent_state, broken | broke), (metrics, ok)
        (agent_state, broken), (metrics, kept) = jax.lax.scan(
            one_update, (state.agent, jnp.bool_(False)), jax.random.split(rng_upd, num_updates))
        episodes = state.episodes + dcfg.num_envs
        new = state.replace(agent=agent_state, buffer=buffer, rng=rng, episodes=episodes,
                            counted=state.counted + dcfg.num_envs,
                            updates=state.updates + jnp.sum(kept).astype(jnp.int32),
                            halted=health.halt(state.halted, broken, episodes),
                            skill_hist=state.skill_hist + duration_histogram(out, hist_steps))
        info = health.reduce_metrics(metrics, kept)
        info["skill_transitions"] = jnp.sum(out.valid).astype(jnp.float32)
        info.update({f"train_{k}": v for k, v in skill_end_stats(out).items()})
        return new, info
    return init, learn


def check_collect(dcfg: DownstreamConfig, envs: EnvBatch, agent: Agent) -> None:
    """Refuse `collect="stream"` where the envs or the agent cannot stream (host envs:
    env_batch.HostBatch; agents whose `remember` takes only whole episodes: CEM), with one
    line naming them. Decision: an error, not a quiet fall-back to sync: the fall-back ran
    another schedule than the config records, and sync needs eval_every and episodes in
    multiples of num_envs, which a streaming config need not keep (256 envs with
    eval_every 400 rolled out 256 episodes per 400-episode chunk)."""
    if dcfg.collect != "stream":
        return
    lacking = []
    if not envs.streams:
        lacking.append(f"{dcfg.task}'s plain-MuJoCo host envs" if envs.host
                       else f"{dcfg.task}'s envs")
    if not agent.streams:
        lacking.append(f"agent {dcfg.agent!r}")
    _refuse_stream(lacking)


def check_stream_envs(dcfg: DownstreamConfig) -> None:
    """check_collect's envs half from the task table alone (the task's envs step on the
    host where `task_backend` is plain MuJoCo), so that a run refuses before it spends an
    extraction; the agent's half waits for make_train, which builds the agent."""
    if dcfg.collect == "stream" and task_backend(dcfg.task, dcfg.backend) == "mujoco":
        _refuse_stream([f"{dcfg.task}'s plain-MuJoCo host envs"])


def _refuse_stream(lacking: list[str]) -> None:
    if lacking:
        raise ValueError(f"collect=stream is not supported by {' or '.join(lacking)} "
                         "(streaming needs MJX envs and an agent that streams, e.g. sac); "
                         "use collect=sync")


def make_train(dcfg: DownstreamConfig, skills: SkillSet, envs: EnvBatch | None = None):
    """(init(rng) -> DownstreamState, chunk(state, n_active) -> (state, metrics),
    train(rng) -> (state, metrics [chunks])).

    A chunk = dcfg.eval_every episodes (eval_every / num_envs iterations of: roll out
    num_envs episodes, add their skill transitions, num_envs * updates_per_episode
    updates), then one evaluation of the greedy policy. Iterations past `n_active`
    episodes are masked out (a last partial chunk compiles nothing new). Per iteration
    the state's key splits into (rng, reset, rollout, updates); the envs reset with
    `split(reset, num_envs)`.

    `dcfg.collect == "stream"`: the chunk collects with agents/stream.py instead, episodes
    back to back and updates after each collection chunk's completed episodes. It needs a
    batch that streams (`envs.streams`: MJX) and an agent that streams (SAC); otherwise
    make_train raises ValueError (check_collect) rather than collecting some other way.

    One body for every env batch, through its `scan` and `piece`: with MJX envs (the
    default batch of the task) all three are pure and jittable, and `train` is what a
    seed sweep vmaps: `jax.jit(jax.vmap(train))(keys)`. With host envs (plain MuJoCo) the
    same body runs as Python loops over the batch's jitted pieces (the two half-steps of
    skill execution, `init`, `learn`), with the same results.
    """
    envs = envs if envs is not None else dcfg_envs(dcfg)
    skills = executed_skills(dcfg, skills)
    agent = AGENTS[dcfg.agent](dcfg, skills)
    check_collect(dcfg, envs, agent)
    hist_steps = dcfg.max_skill_steps or skills.max_skill_steps
    steps = dcfg.steps_per_episode
    iters = dcfg.eval_every // dcfg.num_envs
    explore = make_rollout(envs, skills, lambda a: agent.policy(a, True), steps,
                           dcfg.max_skill_steps, dcfg.goal_dims)
    evaluate = make_evaluate(dcfg, skills, envs, lambda a: agent.policy(a, False),
                             agent.readings)
    streaming = dcfg.collect == "stream"
    init_envs = (functools.partial(stream.init_collection, envs, skills, dcfg.num_envs,
                                   agent.policy_state(dcfg.num_envs), dcfg.goal_dims)
                 if streaming else None)
    init, learn = map(envs.piece, make_learn(dcfg, agent, hist_steps, init_envs))
    collect = (stream.make_stream_chunk(dcfg, skills, envs, agent, hist_steps) if streaming
               else None)

    def iteration(state: DownstreamState, _=None):
        rng, rng_reset, rng_roll, rng_upd = jax.random.split(state.rng, 4)
        keys = jax.random.split(rng_reset, dcfg.num_envs)
        carry, out = explore(state.agent, keys, rng_roll, agent.policy_state(dcfg.num_envs))
        new, info = learn(state, out, rng, rng_upd)
        info.update({f"train_{k}": jnp.mean(v) for k, v in episode_stats(carry, steps).items()})
        return new, info

    def chunk(state: DownstreamState, n_active):
        if streaming:
            state, metrics = collect(state, n_active)
        else:
            active = jnp.arange(iters) * dcfg.num_envs < n_active
            state, infos, w = envs.scan(iteration, state, jnp.arange(iters), active)
            metrics = {k: jnp.sum(v * w) / jnp.maximum(jnp.sum(w), 1.0)
                       for k, v in infos.items()}
        stats = evaluate(state.agent, agent.policy_state(dcfg.num_eval))
        metrics.update({f"eval_{k}": v for k, v in stats.items()})
        metrics["halted"] = state.halted.astype(jnp.float32)
        return state, metrics

    num_chunks = -(-dcfg.episodes // dcfg.eval_every)

    def train(rng):
        state = init(rng)
        ends = np.minimum((np.arange(num_chunks) + 1) * dcfg.eval_every, dcfg.episodes)
        n_active = ends - np.concatenate([np.zeros(1, ends.dtype), ends[:-1]])
        state, metrics, _ = envs.scan(chunk, state, n_active)
        return state, metrics

    return init, chunk, train


def _content_key(tree):
    """A key of a concrete pytree's structure and values; None for a traced one."""
    try:
        digest = hashlib.sha1(str(jax.tree_util.tree_structure(tree)).encode())
        for leaf in jax.tree_util.tree_leaves(tree):
            a = np.asarray(leaf)
            digest.update(f"{a.dtype}{a.shape}".encode())
            digest.update(a.tobytes())
        return digest.hexdigest()
    except jax.errors.TracerArrayConversionError:
        return None


def make_member(dcfg: DownstreamConfig, envs: EnvBatch):
    """make_train's init and chunk, and the references, with the skills an argument
    instead of a program constant: (init(rng, skills) -> DownstreamState,
    chunk(state, n_active, skills) -> (state, metrics), refs(skills) -> the references'
    stats). A population -- several methods' skills x seeds -- is `envs.members` of these
    over its members' (key, skills) (`extraction.skillset.stack`): one vmap on MJX envs,
    the members one after another on host envs; each member computes exactly what
    make_train with its skills would. Called with concrete skills (host envs, every chunk)
    make_train is built once per distinct skills, so its jitted pieces compile once."""
    built = {}

    def trained(skills):
        key = _content_key(skills)
        if key is None:
            return make_train(dcfg, skills, envs)
        if key not in built:
            built[key] = make_train(dcfg, skills, envs)
        return built[key]

    def init(rng, skills):
        return trained(skills)[0](rng)

    def chunk(state, n_active, skills):
        return trained(skills)[1](state, n_active)
    return init, chunk, reference_stats(dcfg, envs)


__all__ = ["DownstreamState", "make_learn", "make_train", "check_collect", "check_stream_envs",
           "make_member", "make_evaluate", "executed_skills",
           "references", "reference_stats", "REFERENCES", "prior_policy", "random_policy",
           "dcfg_envs"]
