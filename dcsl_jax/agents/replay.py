"""Device replay buffer of high-level (skill) transitions, static shapes throughout.

One row is one executed skill: where it started, which z, the low-level reward summed over
its steps, where it ended, whether the MDP terminated there, and how many low-level steps it
ran (skills have variable length in DCSL, so `duration` varies per row).

Decisions:
  * `add` takes a rollout's output (skill_env.StepOut, leaves [T, E] or any [..]) and
    writes exactly its valid rows (the steps where a skill ended), in time-major row
    order, at `ptr`, wrapping around the ring. Positions come from a cumsum of the
    mask and the scatter uses `mode="drop"` with an out-of-range index for the rows that
    are not written, so shapes never depend on the data (jit/vmap/scan friendly).
  * If more than `capacity` valid rows arrive in one call, only the LAST `capacity` of them
    are written (the earlier ones would be overwritten by the ring anyway); ptr and size
    advance as if all were written one by one. Written slots are then distinct, so the
    scatter has no duplicate indices and its result is well defined.
  * The ring fills from slot 0, so the filled rows are always slots [0, size): `sample`
    draws indices uniformly (with replacement) from that range. On an empty buffer it
    returns copies of slot 0 (all zeros); callers should only sample after warm-up.
  * Same ring semantics as SPiRL's UniformReplayBuffer (clvrai/spirl,
    spirl/rl/components/replay_buffer.py: fill from 0, uniform over [0, size)). Its
    capacity is 1e6 by default there and 1e5 in spirl/configs/hrl/maze/spirl_cl/conf.py;
    those configs also collect 5e3 warm-up steps (`n_warmup_steps`) before updating.
  * Leaves are stored as f32 (terminal and duration too), so a batch can go straight into
    the loss arithmetic.
"""
from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from dcsl_jax.agents.skill_env import SkillTransition, StepOut


class ReplayBuffer(flax.struct.PyTreeNode):
    data: SkillTransition   # leaves [capacity, ...]
    ptr: jax.Array          # i32 next write slot
    size: jax.Array         # i32 filled rows (<= capacity)

    @property
    def capacity(self) -> int:
        return self.data.reward.shape[-1]


def init_buffer(capacity: int, obs_dim: int, skill_dim: int) -> ReplayBuffer:
    f32 = jnp.float32
    data = SkillTransition(
        obs=jnp.zeros((capacity, obs_dim), f32), z=jnp.zeros((capacity, skill_dim), f32),
        reward=jnp.zeros((capacity,), f32), next_obs=jnp.zeros((capacity, obs_dim), f32),
        terminal=jnp.zeros((capacity,), f32), duration=jnp.zeros((capacity,), f32))
    return ReplayBuffer(data=data, ptr=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def add(buffer: ReplayBuffer, out: StepOut) -> ReplayBuffer:
    """Write the rows of `out.transition` where `out.valid` is true (leaves [T, E, ...] or
    [M, ...]; flattened time-major)."""
    capacity = buffer.data.reward.shape[0]
    lead = out.valid.ndim
    transitions = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[lead:]), out.transition)
    valid = out.valid.reshape(-1).astype(bool)
    rank = jnp.cumsum(valid.astype(jnp.int32)) - 1           # position among the valid rows
    count = rank[-1] + 1 if valid.shape[0] else jnp.zeros((), jnp.int32)
    keep = valid & (rank >= count - capacity)                  # the last `capacity` valid rows
    slot = jnp.where(keep, (buffer.ptr + rank) % capacity, capacity)   # capacity = dropped

    def write(column, rows):
        return column.at[slot].set(rows.astype(column.dtype), mode="drop")

    data = jax.tree.map(write, buffer.data, transitions)
    return ReplayBuffer(data=data,
                        ptr=((buffer.ptr + count) % capacity).astype(jnp.int32),
                        size=jnp.minimum(buffer.size + count, capacity).astype(jnp.int32))


def sample(buffer: ReplayBuffer, rng: jax.Array, batch_size: int) -> SkillTransition:
    """`batch_size` rows drawn uniformly, with replacement, from the filled rows."""
    idx = jax.random.randint(rng, (batch_size,), 0, jnp.maximum(buffer.size, 1))
    return jax.tree.map(lambda column: column[idx], buffer.data)
