"""Episode replay of consecutive skills: exact per-env compaction, the cap, the ring,
windows inside one episode with masks past the end and after terminals, jit + vmap."""
import jax
import jax.numpy as jnp
import numpy as np

from dcsl_jax.agents import seq_replay as sr
from dcsl_jax.agents.skill_env import SkillTransition, StepOut

D, Z = 3, 2


def rollout(valid, tag=0, terminal_at=None):
    """[T, E] transitions whose fields encode (tag, env, step): obs[..., 0] = id."""
    valid = np.asarray(valid, bool)
    t, e = np.meshgrid(np.arange(valid.shape[0]), np.arange(valid.shape[1]), indexing="ij")
    ids = (1000 * tag + 100 * e + t + 1).astype(np.float32)
    term = np.zeros_like(ids)
    for (ti, ei) in (terminal_at or []):
        term[ti, ei] = 1.0
    tr = SkillTransition(obs=jnp.stack([ids] * D, -1), z=jnp.stack([-ids] * Z, -1),
                         reward=jnp.asarray(ids + 0.5), next_obs=jnp.stack([ids + 0.25] * D, -1),
                         terminal=jnp.asarray(term), duration=jnp.asarray(t + 1.0, jnp.float32))
    return StepOut(tr, jnp.asarray(valid))


VALID = [[1, 0, 1], [0, 0, 1], [1, 1, 0], [1, 0, 1], [0, 1, 1]]     # T=5, E=3


def test_add_keeps_each_envs_consecutive_skills_and_counts_overflow():
    buf = sr.init_buffer(4, 2, D, Z)                   # cap S = 2 skills per episode
    buf = jax.jit(sr.add)(buf, rollout(VALID))
    v = np.asarray(VALID, bool)
    for e in range(3):
        want = [100 * e + t + 1 for t in range(5) if v[t, e]][:2]
        got = np.asarray(buf.data.obs[e, : int(buf.count[e]), 0]).astype(int).tolist()
        assert got == want, e
    assert np.asarray(buf.count).tolist() == [2, 2, 2, 0]
    assert int(buf.dropped) == (3 - 2) + 0 + (4 - 2)          # env 0: 3 skills, env 2: 4
    assert int(buf.size) == 3 and int(buf.ptr) == 3 and int(buf.episodes) == 3
    # env steps = summed durations of the stored skills (duration = t + 1 here)
    stored = sum(t + 1 for e in range(3) for t in [t for t in range(5) if v[t, e]][:2])
    assert int(buf.env_steps) == stored


def test_ring_wraps_and_replaces_whole_rows():
    buf = sr.init_buffer(4, 5, D, Z)
    buf = sr.add(buf, rollout(VALID, tag=1))               # slots 0, 1, 2
    short = [[1, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]]
    buf = sr.add(buf, rollout(short, tag=2))               # slots 3, 0, 1
    assert int(buf.size) == 4 and int(buf.ptr) == 2 and int(buf.episodes) == 6
    assert np.asarray(buf.count).tolist() == [0, 0, 4, 1]
    # the overwritten rows hold nothing of the old episodes
    np.testing.assert_array_equal(np.asarray(buf.data.obs[0]), 0.0)
    assert int(buf.data.obs[3, 0, 0]) == 2001 and int(buf.data.obs[2, 3, 0]) == 1205
    # more episodes than slots at once: only the last `capacity` are written
    small = sr.add(sr.init_buffer(2, 5, D, Z), rollout(VALID, tag=3))
    assert [int(small.data.obs[s, 0, 0]) for s in (0, 1)] == [3201, 3103]
    assert int(small.size) == 2 and int(small.ptr) == 1


def _window_checks(batch, buf, k):
    """Every unmasked step k of a row is skill start+k of ONE stored episode."""
    obs0 = np.asarray(batch["obs"][:, 0, 0])
    nxt = np.asarray(batch["obs"][:, 1:, 0])
    m = np.asarray(batch["mask"])
    data = np.asarray(buf.data.obs[..., 0])
    count = np.asarray(buf.count)
    for row in range(m.shape[0]):
        slot, start = map(int, np.argwhere(data == obs0[row])[0])
        n_valid = int(m[row].sum())
        assert np.all(m[row, :n_valid] == 1) and np.all(m[row, n_valid:] == 0)
        ids = data[slot, start: start + n_valid]
        np.testing.assert_array_equal(nxt[row, :n_valid], ids + 0.25)    # obs_{j+1} = end of j
        np.testing.assert_array_equal(np.asarray(batch["z"][row, :n_valid, 0]), -ids)
        np.testing.assert_array_equal(nxt[row, n_valid:], 0.0)
        term = np.asarray(buf.data.terminal[slot, start: start + n_valid])
        assert not term[:-1].any()                    # nothing follows a terminal
        ends_early = start + n_valid < count[slot]
        assert not ends_early or term[-1] == 1 or n_valid == k
    return m


def test_sample_windows_stay_in_one_episode_and_mask_ends_and_terminals():
    buf = sr.init_buffer(6, 8, D, Z)
    valid = np.ones((8, 3), bool)
    valid[5:, 1] = False                                  # env 1: 5 skills
    buf = sr.add(buf, rollout(valid, tag=1, terminal_at=[(2, 2)]))   # env 2 terminates at skill 2
    buf = sr.add(buf, rollout(VALID, tag=2))
    k = 4
    batch = jax.jit(sr.sample, static_argnums=(2, 3))(buf, jax.random.PRNGKey(0), 512, k)
    assert batch["obs"].shape == (512, k + 1, D) and batch["z"].shape == (512, k, Z)
    assert all(batch[n].shape == (512, k) for n in ("reward", "terminal", "duration", "mask"))
    m = _window_checks(batch, buf, k)
    assert (m.sum(1) < k).any() and (m.sum(1) == k).any()
    # the terminal skill of env 2 (tag 1) is the last unmasked step of its windows
    term_rows = np.asarray(batch["terminal"]).sum(1) > 0
    assert term_rows.any()
    last = np.asarray(m.sum(1) - 1, int)[term_rows]
    assert np.all(np.asarray(batch["terminal"])[term_rows, last] == 1)
    # starts cover every skill of the episodes (uniform over valid starts)
    starts = set(np.asarray(batch["obs"][:, 0, 0]).astype(int).tolist())
    stored = {int(x) for s in range(6) for x in np.asarray(buf.data.obs[s, : int(buf.count[s]), 0])}
    assert starts == stored


def test_sample_vmaps_over_seeds():
    buf = sr.add(sr.init_buffer(4, 5, D, Z), rollout(VALID))
    bufs = jax.tree.map(lambda x: jnp.stack([x, x]), buf)
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    both = jax.vmap(lambda b, key: sr.sample(b, key, 16, 3))(bufs, keys)
    one = sr.sample(buf, keys[1], 16, 3)
    for name in one:
        np.testing.assert_array_equal(np.asarray(both[name][1]), np.asarray(one[name]))
    assert bool(sr.has_data(buf)) and not bool(sr.has_data(sr.init_buffer(4, 5, D, Z)))
