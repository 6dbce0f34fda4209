"""Dataset contract, valid starts and key-state sampling."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcsl_jax.data.dataset import (episode_end_from_timeouts, even_key_offsets, from_arrays,
                                   initial_lengths, random_key_offsets, sample_batch,
                                   start_table, steps_left, valid_starts)


def test_episode_end_from_timeouts():
    t = np.array([0, 0, 1, 0, 1, 0, 0], bool)        # last step forced to end an episode
    assert episode_end_from_timeouts(t).tolist() == [2, 2, 2, 4, 4, 6, 6]


def test_initial_lengths_fit_their_episode(dataset, cfg):
    lengths = np.asarray(initial_lengths(dataset, cfg))
    left = np.asarray(steps_left(dataset))
    valid = np.asarray(valid_starts(dataset, jnp.asarray(lengths)))
    assert np.all(lengths[left >= cfg.relabel.init_length] == cfg.relabel.init_length)
    assert np.all(valid == (left >= cfg.relabel.delta_min))
    assert np.all((lengths >= cfg.relabel.delta_min) & (lengths <= cfg.relabel.init_length))


@pytest.mark.parametrize("k", [4, 10])
def test_random_key_offsets(k):
    for seed, length in enumerate([k, k + 1, 13, 30]):
        off = np.asarray(random_key_offsets(jax.random.PRNGKey(seed), jnp.int32(length), k, 30))
        assert off[0] == 0 and off[-1] == length - 1 and len(off) == k
        assert np.all(np.diff(off) > 0), off                     # 0 < a < b < H-1, distinct


def test_random_key_offsets_cover_all_pairs():
    """With H=6 the intermediate pair (a, b) takes all C(4, 2) = 6 values, uniformly."""
    keys = jax.random.split(jax.random.PRNGKey(0), 3000)
    off = np.asarray(jax.vmap(lambda r: random_key_offsets(r, jnp.int32(6), 4, 12))(keys))
    pairs, counts = np.unique(off[:, 1:3], axis=0, return_counts=True)
    assert len(pairs) == 6 and counts.min() > 400


def test_even_key_offsets_known_values():
    assert even_key_offsets(jnp.int32(10), 4).tolist() == [0, 3, 6, 9]
    assert even_key_offsets(jnp.int32(4), 4).tolist() == [0, 1, 2, 3]


def test_sample_batch_windows(dataset, arrays, cfg):
    lengths = initial_lengths(dataset, cfg)
    starts, count = start_table(valid_starts(dataset, lengths))
    b = sample_batch(jax.random.PRNGKey(0), dataset, lengths, starts, count, cfg)
    idx, h = np.asarray(b.index), np.asarray(b.length)
    end = np.asarray(dataset.episode_end)
    obs = arrays["observations"]
    assert np.all(idx + h <= end[idx])
    np.testing.assert_array_equal(np.asarray(b.window_mask).sum(1), h)
    np.testing.assert_allclose(np.asarray(b.target_state), obs[idx + h])
    np.testing.assert_allclose(np.asarray(b.key_states)[:, 0], obs[idx])
    np.testing.assert_allclose(np.asarray(b.key_states)[:, -1], obs[idx + h - 1])
    np.testing.assert_allclose(np.asarray(b.positive_state), obs[idx + np.asarray(b.key_offsets)[:, -2]])
    np.testing.assert_allclose(np.asarray(b.window_actions)[:, 0], arrays["actions"][idx])


def test_from_arrays_optional_fields(arrays):
    ds = from_arrays({k: v for k, v in arrays.items() if k != "rewards"})
    assert ds.rewards is None and ds.observations.dtype == jnp.float32
    assert ds.episode_end.dtype == jnp.int32


def _batch(dataset, cfg, seed=0):
    lengths = initial_lengths(dataset, cfg)
    starts, count = start_table(valid_starts(dataset, lengths))
    return sample_batch(jax.random.PRNGKey(seed), dataset, lengths, starts, count, cfg)


def test_episode_negatives_lie_in_the_episode_past_the_window(dataset, arrays):
    from tests.helpers import tiny_config
    cfg = tiny_config(loss=dict(episode_negatives=8, episode_negative_gap=40), train=dict(batch_size=64))
    b = _batch(dataset, cfg)
    idx, h = np.asarray(b.index)[:, None], np.asarray(b.length)[:, None]
    neg, mask = np.asarray(b.negative_index), np.asarray(b.negative_mask)
    end = np.asarray(dataset.episode_end)[idx]
    assert neg.shape == mask.shape == (64, 8)
    inside = mask == 1
    assert inside.any() and (~inside).any()            # the gap of 40 overruns some episodes
    first_out = np.broadcast_to(idx + h, neg.shape)                # s_{t+H}: first past the window
    assert np.all(neg[inside] >= first_out[inside])
    assert np.all(neg <= end) and np.all(neg > idx)                 # same episode, after t
    assert np.all(neg[~inside] == np.broadcast_to(end, neg.shape)[~inside])       # clipped, masked
    np.testing.assert_allclose(np.asarray(b.negative_states), arrays["observations"][neg])


def test_episode_negatives_are_masked_without_room(dataset):
    """A window ending one step before its episode's end has room for k = 1 only."""
    from dcsl_jax.data.dataset import episode_negative_index
    from tests.helpers import tiny_config
    cfg = tiny_config(loss=dict(episode_negatives=64, episode_negative_gap=5))
    end = int(np.asarray(dataset.episode_end)[0])
    index, length = jnp.array([end - 6, 0]), jnp.array([6, 6])
    neg, mask = map(np.asarray, episode_negative_index(jax.random.PRNGKey(0), dataset,
                                                       index, length, cfg))
    assert np.all(neg[0] == end) and 0 < mask[0].sum() < 64     # only k = 1 (s_end) is kept
    assert np.all(mask[1] == 1) and np.all((neg[1] >= 6) & (neg[1] <= 10))


def test_episode_negatives_off_adds_nothing_and_keep_the_windows(dataset, cfg):
    from tests.helpers import tiny_config
    off, on = _batch(dataset, cfg), _batch(dataset, tiny_config(loss=dict(episode_negatives=4)))
    assert off.negative_index is None and off.negative_states is None
    for name in ("index", "length", "key_offsets", "positive_state", "target_state"):
        np.testing.assert_array_equal(np.asarray(getattr(off, name)), np.asarray(getattr(on, name)))
