"""Device replay of whole episodes of consecutive skills, for the model-based agent.

SkiMo's model learns from rows of K CONSECUTIVE skill transitions (skill_model/), so the
buffer keeps episodes, not loose transitions (SkiMo / rolf's ReplayBufferEpisode): a ring
of episode rows [C, S, ...] (`SeqBuffer`), filled by `add` from a rollout's StepOut and
sampled as windows of K skills (`sample`), with static shapes throughout (jit / vmap /
scan friendly).
"""
from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from dcsl_jax.agents.skill_env import SkillTransition, StepOut


class SeqBuffer(flax.struct.PyTreeNode):
    """A ring of `capacity` episode slots [C, S, ...] with per-slot skill counts `count`
    [C]; a new episode overwrites the whole row (no stale skills remain). `episodes` and
    `env_steps` count everything added (env steps = summed durations of the stored
    skills); the CEM agent's warm-up and schedules read them."""
    data: SkillTransition   # leaves [C, S, ...]: episode slot, skill index
    count: jax.Array        # [C] i32 skills stored in each slot
    ptr: jax.Array          # i32 next slot to write
    size: jax.Array         # i32 filled slots (<= C)
    episodes: jax.Array     # i32 episodes ever added
    env_steps: jax.Array    # i32 summed durations of the stored skills, ever added
    dropped: jax.Array      # i32 skills past the S stored per episode, not stored


def init_buffer(capacity: int, max_skills: int, obs_dim: int, skill_dim: int) -> SeqBuffer:
    f32, i32 = jnp.float32, jnp.int32
    c, s = capacity, max_skills
    data = SkillTransition(
        obs=jnp.zeros((c, s, obs_dim), f32), z=jnp.zeros((c, s, skill_dim), f32),
        reward=jnp.zeros((c, s), f32), next_obs=jnp.zeros((c, s, obs_dim), f32),
        terminal=jnp.zeros((c, s), f32), duration=jnp.zeros((c, s), f32))
    zero = jnp.zeros((), i32)
    return SeqBuffer(data=data, count=jnp.zeros(c, i32), ptr=zero, size=zero,
                     episodes=zero, env_steps=zero, dropped=zero)


def compact(transitions: SkillTransition, valid: jax.Array, max_skills: int):
    """[T, E] step outputs -> (episode rows [E, S, ...], counts [E], dropped skills).

    Each env's valid transitions, in time order, become one episode row of at most S
    skills (cumsum rank along time, scatter with `mode="drop"`): row e = env e's k-th
    valid skill at position k. S is static (`max_skills`, the most skills stored per
    episode); skills past it are DROPPED and counted (S = episode length // 2 never
    overflows unless skills end after 1 step: docs/agents.md)."""
    valid = valid.astype(bool)
    num_envs = valid.shape[1]
    rank = jnp.cumsum(valid.astype(jnp.int32), 0) - 1                # [T, E]
    keep = valid & (rank < max_skills)
    pos = jnp.where(keep, rank, max_skills)                           # S = dropped
    env = jnp.broadcast_to(jnp.arange(num_envs), valid.shape)

    def scatter(x):
        rows = jnp.zeros((num_envs, max_skills) + x.shape[2:], jnp.float32)
        return rows.at[env, pos].set(x.astype(jnp.float32), mode="drop")

    total = jnp.sum(valid, 0).astype(jnp.int32)
    count = jnp.minimum(total, max_skills)
    return jax.tree.map(scatter, transitions), count, jnp.sum(total - count)


def add(buffer: SeqBuffer, out: StepOut) -> SeqBuffer:
    """Add one rollout: its StepOut, leaves [T, E, ...], `valid` [T, E]; one episode per
    env. If more than C episodes arrive at once only the last C are written (as
    replay.add)."""
    capacity, max_skills = buffer.count.shape[0], buffer.data.reward.shape[1]
    rows, count, dropped = compact(out.transition, out.valid, max_skills)
    num_envs = count.shape[0]
    j = jnp.arange(num_envs)
    slot = jnp.where(j >= num_envs - capacity, (buffer.ptr + j) % capacity, capacity)
    write = lambda column, new: column.at[slot].set(new, mode="drop")
    return SeqBuffer(
        data=jax.tree.map(write, buffer.data, rows), count=write(buffer.count, count),
        ptr=((buffer.ptr + num_envs) % capacity).astype(jnp.int32),
        size=jnp.minimum(buffer.size + num_envs, capacity).astype(jnp.int32),
        episodes=buffer.episodes + num_envs,
        env_steps=buffer.env_steps + jnp.sum(rows.duration).astype(jnp.int32),
        dropped=buffer.dropped + dropped)


def has_data(buffer: SeqBuffer) -> jax.Array:
    """bool: some filled slot holds a skill (`sample` needs one)."""
    filled = jnp.arange(buffer.count.shape[0]) < buffer.size
    return jnp.any(filled & (buffer.count > 0))


def sample(buffer: SeqBuffer, rng: jax.Array, batch_size: int, num_skills: int) -> dict:
    """`batch_size` windows of `num_skills` = K consecutive skills, each from ONE episode.

    The episode is drawn uniformly among the filled slots holding >= 1 skill (rolf samples
    an episode, then a start in it), the start uniformly among that episode's skills.
    Window step k is masked (mask 0, all fields zeroed) where it runs past the episode's
    last skill or follows a terminal skill in the window. The result is
    skill_model.train.update's batch: obs [B, K+1, D] (obs_0 = the first skill's start,
    obs_{k+1} = skill k's end), z [B, K, Z], reward / terminal / duration / mask [B, K].
    """
    capacity, max_skills = buffer.count.shape[0], buffer.data.reward.shape[1]
    k_ep, k_start = jax.random.split(rng)
    usable = (jnp.arange(capacity) < buffer.size) & (buffer.count > 0)
    ep = jax.random.categorical(k_ep, jnp.where(usable, 0.0, -jnp.inf), shape=(batch_size,))
    n = buffer.count[ep]                                                  # [B]
    start = jax.random.randint(k_start, (batch_size,), 0, jnp.maximum(n, 1))
    idx = start[:, None] + jnp.arange(num_skills)                         # [B, K]
    take = lambda x: x[ep[:, None], jnp.minimum(idx, max_skills - 1)]
    window = jax.tree.map(take, buffer.data)
    inside = idx < n[:, None]
    term = window.terminal * inside
    mask = inside & (jnp.cumsum(term, 1) - term == 0)                     # nothing after a terminal
    m = mask.astype(jnp.float32)
    zero = lambda x: x * m.reshape(m.shape + (1,) * (x.ndim - 2))
    obs0 = buffer.data.obs[ep, start]
    return {"obs": jnp.concatenate([obs0[:, None] * (n > 0)[:, None, None],
                                    zero(window.next_obs)], 1),
            "z": zero(window.z), "reward": zero(window.reward),
            "terminal": zero(window.terminal), "duration": zero(window.duration), "mask": m}


__all__ = ["SeqBuffer", "init_buffer", "compact", "add", "has_data", "sample"]
