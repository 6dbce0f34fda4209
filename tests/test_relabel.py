"""relabel against the NumPy loop of the paper's equation, and its invariants."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from dcsl_jax.data.dataset import from_arrays, initial_lengths, steps_left
from dcsl_jax.model import init_params
from dcsl_jax.reference import relabel_reference
from dcsl_jax.relabel import relabel
from tests.conftest import random_arrays, tiny_config


def _random_lengths(seed, dataset, cfg):
    rng = np.random.default_rng(seed)
    left = np.asarray(steps_left(dataset))
    h = rng.integers(cfg.delta_min, cfg.delta_max + 1, size=dataset.size)
    return jnp.asarray(np.where(left >= cfg.delta_min, np.minimum(h, left), cfg.delta_min), jnp.int32)


@pytest.mark.parametrize("seed,eps_quantile", [(0, 0.3), (1, 0.5), (2, 0.8)])
def test_relabel_equals_numpy_reference(seed, eps_quantile):
    arrays = random_arrays(seed, n=240, episode_lengths=[37, 103, 100])
    ds = from_arrays(arrays)
    base = tiny_config()
    params = init_params(jax.random.PRNGKey(seed), base)
    # choose eps inside the similarity range so that runs have varied lengths
    from dcsl_jax.model import apply
    z = jnp.zeros((ds.size, base.skill_dim))
    sims = np.asarray(apply(base, params, "similarity", ds.observations, z, ds.observations))
    cfg = tiny_config(eps=float(np.quantile(sims, eps_quantile)))
    lengths = _random_lengths(seed, ds, cfg)
    got = np.asarray(relabel(params, ds, lengths, cfg))
    want = relabel_reference(params, arrays["observations"], arrays["timeouts"], np.asarray(lengths), cfg)
    np.testing.assert_array_equal(got, want)
    assert len(np.unique(got)) > 2          # the comparison is not trivially all-equal


def test_relabel_vmaps_over_params(dataset, cfg):
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    stacked = jax.vmap(lambda k: init_params(k, cfg))(keys)
    lengths = initial_lengths(dataset, cfg)
    batched = jax.vmap(lambda p: relabel(p, dataset, lengths, cfg))(stacked)
    for i in range(3):
        one = jax.tree_util.tree_map(lambda x: x[i], stacked)
        np.testing.assert_array_equal(batched[i], relabel(one, dataset, lengths, cfg))


def test_relabel_chunking_does_not_change_the_result(dataset, params):
    small, large = tiny_config(relabel_chunk=7), tiny_config(relabel_chunk=4096)
    lengths = initial_lengths(dataset, small)
    np.testing.assert_array_equal(relabel(params, dataset, lengths, small),
                                  relabel(params, dataset, lengths, large))


def _fits(dataset, cfg):
    return np.asarray(steps_left(dataset)) >= cfg.delta_min


def test_eps_plus_inf_gives_delta_min(dataset, params):
    cfg = tiny_config(eps=float("inf"))
    h = np.asarray(relabel(params, dataset, initial_lengths(dataset, cfg), cfg))
    assert np.all(h[_fits(dataset, cfg)] == cfg.delta_min)


def test_eps_minus_inf_gives_the_longest_that_fits(dataset, params):
    cfg = tiny_config(eps=float("-inf"))
    h = np.asarray(relabel(params, dataset, initial_lengths(dataset, cfg), cfg))
    left = np.asarray(steps_left(dataset))
    fits = _fits(dataset, cfg)
    np.testing.assert_array_equal(h[fits], np.minimum(cfg.delta_max, left[fits]))


PROPERTY_CFG = tiny_config(eps=0.0)
PROPERTY_PARAMS = init_params(jax.random.PRNGKey(7), PROPERTY_CFG)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2 ** 16),
       cuts=st.lists(st.integers(1, 119), min_size=0, max_size=12),
       scale=st.floats(0.01, 3.0))
def test_relabel_invariants(seed, cuts, scale):
    """delta_min <= H <= delta_max and t + H <= episode_end for every start that fits."""
    n = 120
    rng = np.random.default_rng(seed)
    timeouts = np.zeros(n, bool)
    timeouts[np.array(cuts, int)] = True
    timeouts[-1] = True
    arrays = dict(observations=(scale * rng.normal(size=(n, 4))).astype(np.float32),
                  actions=rng.uniform(-1, 1, (n, 2)).astype(np.float32), timeouts=timeouts)
    ds = from_arrays(arrays)
    lengths = _random_lengths(seed, ds, PROPERTY_CFG)
    h = np.asarray(relabel(PROPERTY_PARAMS, ds, lengths, PROPERTY_CFG))
    fits = _fits(ds, PROPERTY_CFG)
    t = np.arange(n)
    assert np.all((h >= PROPERTY_CFG.delta_min) & (h <= PROPERTY_CFG.delta_max))
    assert np.all(t[fits] + h[fits] <= np.asarray(ds.episode_end)[fits])
