"""Device replay buffer of high-level (skill) transitions, static shapes throughout.

One row is one executed skill: where it started, which z, the low-level reward summed over
its steps, where it ended, whether the MDP terminated there, and how many low-level steps it
ran (skills have variable length in DCSL, so `duration` varies per row). The ring is
SPiRL's (`ReplayBuffer`); `add` writes a rollout's valid rows without data-dependent shapes.
"""
from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from dcsl_jax.agents.skill_env import SkillTransition, StepOut


class ReplayBuffer(flax.struct.PyTreeNode):
    """A ring of `capacity` rows that fills from slot 0, so the filled rows are always
    slots [0, size): SPiRL's UniformReplayBuffer (clvrai/spirl,
    spirl/rl/components/replay_buffer.py: fill from 0, uniform over [0, size)). Its
    capacity is 1e6 by default there and 1e5 in spirl/configs/hrl/maze/spirl_cl/conf.py;
    those configs also collect 5e3 warm-up steps (`n_warmup_steps`) before updating."""
    data: SkillTransition   # leaves [capacity, ...]
    ptr: jax.Array          # i32 next write slot
    size: jax.Array         # i32 filled rows (<= capacity)

    @property
    def capacity(self) -> int:
        return self.data.reward.shape[-1]


def init_buffer(capacity: int, obs_dim: int, skill_dim: int) -> ReplayBuffer:
    """An empty ring. Leaves are stored as f32 (terminal and duration too), so a batch can
    go straight into the loss arithmetic."""
    f32 = jnp.float32
    data = SkillTransition(
        obs=jnp.zeros((capacity, obs_dim), f32), z=jnp.zeros((capacity, skill_dim), f32),
        reward=jnp.zeros((capacity,), f32), next_obs=jnp.zeros((capacity, obs_dim), f32),
        terminal=jnp.zeros((capacity,), f32), duration=jnp.zeros((capacity,), f32))
    return ReplayBuffer(data=data, ptr=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def add(buffer: ReplayBuffer, out: StepOut) -> ReplayBuffer:
    """Write the rows of `out.transition` where `out.valid` is true (skill_env.StepOut,
    leaves [T, E, ...] or [M, ...]; flattened time-major) at `ptr`, wrapping around.

    Positions come from a cumsum of the mask and the scatter uses `mode="drop"` with an
    out-of-range index for the rows that are not written, so shapes never depend on the
    data (jit / vmap / scan friendly). If more than `capacity` valid rows arrive in one
    call, only the LAST `capacity` of them are written (the earlier ones would be
    overwritten by the ring anyway); ptr and size advance as if all were written one by
    one. Written slots are then distinct, so the scatter has no duplicate indices and its
    result is well defined."""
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
    """`batch_size` rows drawn uniformly, with replacement, from the filled rows [0, size).
    On an empty buffer it returns copies of slot 0 (all zeros): updates count only once
    the buffer is `ready` (agents/train.py make_learn keeps the others' state unchanged)."""
    idx = jax.random.randint(rng, (batch_size,), 0, jnp.maximum(buffer.size, 1))
    return jax.tree.map(lambda column: column[idx], buffer.data)
