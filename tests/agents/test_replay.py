"""Skill replay buffer: exact rows, order, wrap-around, masking, uniform sampling, jit+vmap."""
import jax
import jax.numpy as jnp
import numpy as np

from dcsl_jax.agents.replay import add as add_rollout, init_buffer, sample
from dcsl_jax.agents.skill_env import SkillTransition, StepOut


def add(buffer, transitions, valid):
    return add_rollout(buffer, StepOut(transitions, valid))

D, Z = 3, 2


def rows(ids):
    """Transitions whose every field encodes the row id, so a slot tells which row it holds."""
    ids = jnp.asarray(ids, jnp.float32)
    return SkillTransition(obs=jnp.stack([ids] * D, -1), z=jnp.stack([-ids] * Z, -1),
                           reward=ids + 0.5, next_obs=jnp.stack([ids + 100] * D, -1),
                           terminal=(ids % 2), duration=ids + 1)


def ids_in(buffer):
    return np.asarray(buffer.data.obs[:, 0]).astype(int).tolist()


def test_add_writes_exactly_the_valid_rows_in_order():
    buf = init_buffer(8, D, Z)
    valid = jnp.array([True, False, True, True, False])
    buf = jax.jit(add)(buf, rows([1, 2, 3, 4, 5]), valid)
    assert int(buf.ptr) == 3 and int(buf.size) == 3
    assert ids_in(buf) == [1, 3, 4, 0, 0, 0, 0, 0]
    want = rows([1, 3, 4])
    for got, exp in zip(jax.tree.leaves(jax.tree.map(lambda x: x[:3], buf.data)),
                        jax.tree.leaves(want)):
        np.testing.assert_array_equal(got, exp)
    # the masked rows 2 and 5 are nowhere, and the unwritten slots are still zero
    assert 2 not in ids_in(buf) and 5 not in ids_in(buf)
    assert float(jnp.abs(buf.data.next_obs[3:]).sum()) == 0.0


def test_wraps_at_capacity_and_size_saturates():
    buf = init_buffer(5, D, Z)
    buf = add(buf, rows([1, 2, 3, 4]), jnp.ones(4, bool))
    buf = add(buf, rows([5, 6, 7]), jnp.array([True, True, True]))
    assert ids_in(buf) == [6, 7, 3, 4, 5]
    assert int(buf.ptr) == 2 and int(buf.size) == 5
    buf = add(buf, rows([8, 9]), jnp.array([False, True]))
    assert ids_in(buf) == [6, 7, 9, 4, 5] and int(buf.ptr) == 3 and int(buf.size) == 5


def test_more_valid_rows_than_capacity_keeps_the_last_ones():
    buf = add(init_buffer(4, D, Z), rows([1]), jnp.ones(1, bool))       # ptr 1
    ids = list(range(10, 17))
    valid = jnp.array([True, True, False, True, True, True, True])      # 6 valid: 10,11,13..16
    buf = add(buf, rows(ids), valid)
    # written one by one from slot 1: 10@1 11@2 13@3 14@0 15@1 16@2 -> last 4 win
    assert ids_in(buf) == [14, 15, 16, 13]
    assert int(buf.ptr) == (1 + 6) % 4 and int(buf.size) == 4


def test_all_masked_is_a_no_op():
    buf = add(init_buffer(4, D, Z), rows([1, 2]), jnp.ones(2, bool))
    after = add(buf, rows([7, 8, 9]), jnp.zeros(3, bool))
    assert ids_in(after) == ids_in(buf) and int(after.ptr) == 2 and int(after.size) == 2


def test_sample_draws_only_filled_rows_uniformly():
    buf = add(init_buffer(16, D, Z), rows([1, 2, 3, 4, 5]), jnp.ones(5, bool))
    batch = jax.jit(sample, static_argnums=2)(buf, jax.random.PRNGKey(0), 5000)
    got = np.asarray(batch.obs[:, 0]).astype(int)
    assert set(got.tolist()) == {1, 2, 3, 4, 5}
    counts = np.bincount(got, minlength=6)[1:]
    assert np.all(np.abs(counts / 5000 - 0.2) < 0.03)        # ~5 sigma of a binomial
    # rows stay whole: every field of a sampled row comes from the same transition
    np.testing.assert_array_equal(batch.reward, batch.obs[:, 0] + 0.5)
    np.testing.assert_array_equal(batch.next_obs[:, 0], batch.obs[:, 0] + 100)


def test_jit_vmap_over_buffers():
    bufs = jax.vmap(lambda _: init_buffer(4, D, Z))(jnp.arange(3))
    trans = jax.vmap(rows)(jnp.array([[1, 2, 3], [4, 5, 6], [7, 8, 9]]))
    valid = jnp.array([[True, False, True], [False, False, False], [True, True, True]])
    bufs = jax.jit(jax.vmap(add))(bufs, trans, valid)
    for k in range(3):
        single = add(init_buffer(4, D, Z), jax.tree.map(lambda x: x[k], trans), valid[k])
        for a, b in zip(jax.tree.leaves(jax.tree.map(lambda x: x[k], bufs)),
                        jax.tree.leaves(single)):
            np.testing.assert_array_equal(a, b)
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    batch = jax.vmap(sample, in_axes=(0, 0, None))(bufs, keys, 7)
    assert batch.obs.shape == (3, 7, D)
    assert set(np.asarray(batch.obs[0, :, 0]).astype(int).tolist()) <= {1, 3}
    assert set(np.asarray(batch.obs[1, :, 0]).astype(int).tolist()) == {0}   # empty: slot 0


def test_a_rollouts_step_outputs_are_written_time_major():
    """`add` takes a rollout's StepOut [T, E] directly: the same as its rows flattened in
    time-major order."""
    trans = jax.vmap(rows)(jnp.array([[1, 2, 3], [4, 5, 6]]))              # T=2, E=3
    valid = jnp.array([[True, False, True], [True, True, False]])
    buf = add_rollout(init_buffer(8, D, Z), StepOut(trans, valid))
    flat = add(init_buffer(8, D, Z), jax.tree.map(lambda x: x.reshape((6,) + x.shape[2:]), trans),
               valid.reshape(-1))
    assert ids_in(buf) == ids_in(flat) and ids_in(buf)[:4] == [1, 3, 4, 5]
