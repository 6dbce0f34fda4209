"""Streaming collection: E envs run episodes back to back, and the agent's updates follow
the episodes as they complete (the paper: one training step after each episode).

The envs advance in chunks of `stream_steps` low-level steps (one `lax.scan`). An env
whose episode ends inside a chunk idles to its end; at each chunk boundary idle envs start
new episodes (never more, in all, than the budget), and the chunk's completed episodes are
followed by `completed x updates_per_episode` updates: with E = 1, the paper's loop. Env e
starts its first episode e / E of an episode late, so equal-length failing episodes do not
finish in waves of E. The envs' states live in the DownstreamState (exact resume).
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from dcsl_jax.agents import health
from dcsl_jax.agents.skill_env import (END_REASONS, SkillCarry, duration_histogram,
                                       episode_stats, initial_carry, scan_steps,
                                       skill_end_stats)


class Collection(struct.PyTreeNode):
    """The streaming envs between chunks (leaves [E, ...])."""
    env_state: Any         # the envs' states
    carry: SkillCarry      # their skill execution
    active: jax.Array      # [E] bool: an episode is under way (started, not yet counted)
    started: jax.Array     # [] i32 episodes started so far
    clock: jax.Array       # [] i32 low-level steps collected so far


def _select(mask, new, old):
    """Per-env choice between two [E, ...] pytrees."""
    def pick(a, b):
        m = mask.reshape(mask.shape + (1,) * (a.ndim - mask.ndim))
        return jnp.where(m, a, b)
    return jax.tree_util.tree_map(pick, new, old)


def init_collection(envs, skills, num_envs: int, policy_state, goal_dims, rng) -> Collection:
    """E idle envs (every one starts an episode at the first chunk boundary)."""
    state = envs.reset(jax.random.split(rng, num_envs))
    carry = initial_carry(skills, num_envs, policy_state, state.info, goal_dims)
    zero = jnp.zeros((), jnp.int32)
    return Collection(env_state=state, carry=carry.replace(alive=jnp.zeros(num_envs, bool)),
                      active=jnp.zeros(num_envs, bool), started=zero, clock=zero)


def start_offsets(num_envs: int, episode_length: int, stream_steps: int, stagger: bool):
    """[E] i32 clock at which each env may start its first episode: e / E of an episode,
    on a chunk boundary (all 0 without stagger, and for E = 1)."""
    offsets = jnp.arange(num_envs) * episode_length // num_envs
    return (offsets // stream_steps * stream_steps * stagger).astype(jnp.int32)


def collect(envs, skills, policy, policy_state, goal_dims, max_skill_steps,
            stream_steps: int, budget: int, episode_length: int, offsets, col: Collection,
            rng):
    """One collection chunk: restart the idle envs within the budget (from their start
    offsets on), run `stream_steps` low-level steps. Returns (collection, StepOut [N, E],
    finished [E] bool: the episodes that ended in this chunk, their episode_stats [E])."""
    rng_reset, rng_steps = jax.random.split(rng)
    num_envs = col.active.shape[0]
    idle = ~col.active & (col.clock >= offsets)
    rank = jnp.cumsum(idle.astype(jnp.int32)) - 1
    restart = idle & (col.started + rank < budget)
    fresh = envs.reset(jax.random.split(rng_reset, num_envs))
    fresh_carry = initial_carry(skills, num_envs, policy_state, fresh.info, goal_dims)
    env_state = _select(restart, fresh, col.env_state)
    carry = _select(restart, fresh_carry, col.carry)
    env_state, carry, out = scan_steps(envs, skills, policy, max_skill_steps, env_state, carry,
                                       jax.random.split(rng_steps, stream_steps))
    active = col.active | restart
    finished = active & ~carry.alive
    col = Collection(env_state=env_state, carry=carry, active=active & ~finished,
                     started=col.started + jnp.sum(restart).astype(jnp.int32),
                     clock=col.clock + stream_steps)
    return col, out, finished, episode_stats(carry, episode_length)


def make_stream_chunk(dcfg, skills, envs, agent, hist_steps: int):
    """chunk(state, n_active) -> (state, metrics): collection chunks until the episodes
    completed reach the schedule's next mark (`state.counted + n_active`; the last
    chunk of the budget ends on it exactly, the others at most E - 1 past it), each
    followed by its episodes' updates. `state.counted` advances by `n_active`."""
    upe, steps = dcfg.updates_per_episode, dcfg.stream_steps
    num_envs = dcfg.num_envs
    offsets = start_offsets(num_envs, dcfg.steps_per_episode, steps, dcfg.stream_stagger)
    probe = jax.eval_shape(lambda k: agent.update(agent.init(k), agent.init_buffer(), k)[1],
                           jax.random.PRNGKey(0))
    step = health.guarded_update(agent.update)

    def body(carry):
        state, sums = carry
        before = sums["updates"]
        rng, k_collect, k_upd = jax.random.split(state.rng, 3)
        col, out, finished, stats = collect(
            envs, skills, agent.policy(state.agent, True), agent.policy_state(num_envs),
            dcfg.goal_dims, dcfg.max_skill_steps, steps, dcfg.episodes,
            dcfg.steps_per_episode, offsets, state.collection, k_collect)
        buffer = agent.remember(state.buffer, out)
        done = jnp.sum(finished).astype(jnp.int32)
        todo = jnp.where(agent.ready(buffer) & (state.halted < 0), done * upe, 0)

        def one_update(i, c):
            agent_state, acc, kept, broken = c
            agent_state, m, ok, broke = step(agent_state, buffer, jax.random.fold_in(k_upd, i),
                                             ~broken)
            return agent_state, health.accumulate(acc, m, ok), kept + ok, broken | broke
        agent_state, upd, kept, broken = jax.lax.fori_loop(
            0, todo, one_update, (state.agent, sums["upd"], sums["updates"], jnp.bool_(False)))
        w = finished.astype(jnp.float32)
        ended = skill_end_stats(out)
        sums = {"updates": kept, "episodes": sums["episodes"] + done,
                "skills": sums["skills"] + jnp.sum(out.valid), "upd": upd,
                "train": {k: sums["train"][k] + jnp.sum(w * v) for k, v in stats.items()},
                "ended": {k: sums["ended"][k] + v * jnp.sum(out.valid)
                          for k, v in ended.items()}}
        episodes = state.episodes + done
        state = state.replace(agent=agent_state, buffer=buffer, rng=rng, collection=col,
                              episodes=episodes,
                              updates=state.updates + kept - before,
                              halted=health.halt(state.halted, broken, episodes),
                              skill_hist=state.skill_hist + duration_histogram(out, hist_steps))
        return state, sums

    def chunk(state, n_active):
        target = state.counted + n_active
        zero = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), probe)
        sums = {"updates": jnp.zeros((), jnp.int32), "episodes": jnp.zeros((), jnp.int32),
                "skills": jnp.zeros((), jnp.int32), "upd": zero,
                "train": {k: jnp.zeros(()) for k in train_keys(state.collection.carry)},
                "ended": {k: jnp.zeros(()) for k in ENDED_KEYS}}
        state, sums = jax.lax.while_loop(lambda c: c[0].episodes < target, body, (state, sums))
        per = lambda total, n: total / jnp.maximum(n.astype(jnp.float32), 1.0)
        metrics = health.finish_accumulated(sums["upd"], sums["updates"])
        metrics["skill_transitions"] = sums["skills"].astype(jnp.float32)
        metrics.update({f"train_{k}": per(v, sums["episodes"]) for k, v in sums["train"].items()})
        metrics.update({f"train_{k}": per(v, sums["skills"]) for k, v in sums["ended"].items()})
        return state.replace(counted=target), metrics
    return chunk


ENDED_KEYS = tuple(f"ended_{name}" for name in END_REASONS) + ("skill_duration",)


def train_keys(carry: SkillCarry) -> tuple:
    """The keys of episode_stats for envs with this carry."""
    return ("success", "timesteps", "return", "skills") + (
        ("subtasks",) if carry.subtasks is not None else ())


__all__ = ["Collection", "init_collection", "collect", "make_stream_chunk"]
