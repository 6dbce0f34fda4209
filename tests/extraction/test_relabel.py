"""relabel against the NumPy loop of the paper's equation, and its invariants."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from dcsl_jax.data.dataset import from_arrays, initial_lengths, steps_left
from dcsl_jax.extraction.dcsl.model import init_params
from dcsl_jax.extraction.dcsl.reference import relabel_reference
from dcsl_jax.extraction.dcsl.relabel import relabel
from tests.helpers import random_arrays, tiny_config


def _random_lengths(seed, dataset, cfg):
    rng = np.random.default_rng(seed)
    left = np.asarray(steps_left(dataset))
    h = rng.integers(cfg.relabel.delta_min, cfg.relabel.delta_max + 1, size=dataset.size)
    return jnp.asarray(np.where(left >= cfg.relabel.delta_min, np.minimum(h, left), cfg.relabel.delta_min), jnp.int32)


@pytest.mark.parametrize("seed,eps_quantile,switches", [
    (0, 0.3, {}), (1, 0.5, {}), (2, 0.8, {}),
    (3, 0.5, {"loss.similarity": "cosine", "loss.nce_temperature": 0.25})])
def test_relabel_equals_numpy_reference(seed, eps_quantile, switches):
    arrays = random_arrays(seed, n=240, episode_lengths=[37, 103, 100])
    ds = from_arrays(arrays)
    base = tiny_config(**switches)
    params = init_params(jax.random.PRNGKey(seed), base)
    # choose eps inside the logit range so that runs have varied lengths
    from dcsl_jax.extraction.dcsl.losses import phi_logit_rep, psi_logit_rep
    z = jnp.zeros((ds.size, base.model.skill_dim))
    sims = np.sum(np.asarray(phi_logit_rep(params, ds.observations, z, base))
                  * np.asarray(psi_logit_rep(params, ds.observations, base)), -1)
    cfg = tiny_config(**switches, relabel=dict(eps=float(np.quantile(sims, eps_quantile))))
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
    small, large = tiny_config(relabel=dict(relabel_chunk=7)), tiny_config(relabel=dict(relabel_chunk=4096))
    lengths = initial_lengths(dataset, small)
    np.testing.assert_array_equal(relabel(params, dataset, lengths, small),
                                  relabel(params, dataset, lengths, large))


def _fits(dataset, cfg):
    return np.asarray(steps_left(dataset)) >= cfg.relabel.delta_min


def test_eps_plus_inf_gives_delta_min(dataset, params):
    cfg = tiny_config(relabel=dict(eps=float("inf")))
    h = np.asarray(relabel(params, dataset, initial_lengths(dataset, cfg), cfg))
    assert np.all(h[_fits(dataset, cfg)] == cfg.relabel.delta_min)


def test_eps_minus_inf_gives_the_longest_that_fits(dataset, params):
    cfg = tiny_config(relabel=dict(eps=float("-inf")))
    h = np.asarray(relabel(params, dataset, initial_lengths(dataset, cfg), cfg))
    left = np.asarray(steps_left(dataset))
    fits = _fits(dataset, cfg)
    np.testing.assert_array_equal(h[fits], np.minimum(cfg.relabel.delta_max, left[fits]))


PROPERTY_CFG = tiny_config(relabel=dict(eps=0.0))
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
    assert np.all((h >= PROPERTY_CFG.relabel.delta_min) & (h <= PROPERTY_CFG.relabel.delta_max))
    assert np.all(t[fits] + h[fits] <= np.asarray(ds.episode_end)[fits])


# ---------------------------------------------------------------- relabel statistics (issue #14)
STATS_CFG = tiny_config(loss=dict(episode_negative_gap=9), relabel=dict(relabel_probe=96, relabel_probe_horizon=40))


@pytest.fixture(scope="module")
def stats_case(dataset, params):
    from dcsl_jax.extraction.dcsl.relabel import make_probe, relabel_stats
    from dcsl_jax.extraction.dcsl.relabel import probe_logits
    cfg = STATS_CFG
    lengths = _random_lengths(3, dataset, cfg)
    probe = make_probe(dataset, cfg)
    # eps at the median logit so that some alphas fail and some pass
    f, _, _ = probe_logits(params, dataset, lengths, probe, cfg)
    cfg = cfg.replace(relabel=dict(eps=float(np.median(np.asarray(f)))))
    new = relabel(params, dataset, lengths, cfg)
    return cfg, lengths, new, probe, relabel_stats(params, dataset, lengths, new, probe, cfg)


def test_relabel_stats_histogram_counts_the_valid_starts(dataset, stats_case):
    cfg, _, new, _, stats = stats_case
    h = np.asarray(new)
    valid = h <= np.asarray(steps_left(dataset))
    counts = np.asarray(stats["hist"])
    assert counts.sum() == valid.sum() == float(stats["valid_starts"])
    want, _ = np.histogram(h[valid], bins=np.arange(cfg.relabel.delta_min, cfg.relabel.delta_max + 2))
    np.testing.assert_array_equal(counts, want)
    assert float(stats["frac_at_max"]) == pytest.approx(np.mean(h[valid] == cfg.relabel.delta_max))
    assert float(stats["frac_at_min"]) == pytest.approx(np.mean(h[valid] == cfg.relabel.delta_min))
    assert float(stats["H_p50"]) == np.quantile(h[valid], 0.5, method="lower")


def test_relabel_stats_f_quantiles_match_numpy(dataset, params, stats_case):
    """f on the probe recomputed in NumPy from phi, psi and z of the model."""
    from dcsl_jax.data.dataset import even_key_offsets
    from dcsl_jax.extraction.dcsl.model import apply
    from dcsl_jax.extraction.dcsl.relabel import PROBE_RANDOM, QUANTILES
    cfg, lengths, _, probe, stats = stats_case
    obs, n = np.asarray(dataset.observations), dataset.size
    left = np.asarray(steps_left(dataset))
    t, r = np.asarray(probe.starts), np.asarray(probe.randoms)
    assert r.shape == (cfg.relabel.relabel_probe, PROBE_RANDOM) and np.all(left[t] >= cfg.relabel.delta_min)
    h = np.asarray(lengths)[t]
    offsets = np.stack([np.asarray(even_key_offsets(jnp.int32(x), cfg.model.num_key_states)) for x in h])
    mean, _ = apply(cfg, params, "skill_encoder", jnp.asarray(obs[t[:, None] + offsets]))
    z = np.tanh(np.asarray(mean))
    phi = np.asarray(apply(cfg, params, "skill_state_rep", jnp.asarray(obs[t]), jnp.asarray(z)), np.float64)
    psi = np.asarray(apply(cfg, params, "state_rep", dataset.observations), np.float64)
    A = cfg.relabel.relabel_probe_horizon
    alpha = np.arange(1, A + 1)
    f = np.einsum("pr,par->pa", phi, psi[np.minimum(t[:, None] + alpha, n - 1)])
    in_ep = alpha[None] <= left[t][:, None]
    H = h[:, None]
    lower = lambda x: np.quantile(x, QUANTILES, method="lower")
    b = offsets[:, -2]
    want = {"f_pos_b": lower(f[np.arange(len(t)), b - 1]),
            "f_pos_window": lower(f[in_ep & (alpha < H)]),
            "f_neg_episode": lower(f[in_ep & (alpha >= H) & (alpha <= H - 1 + cfg.loss.episode_negative_gap)]),
            "f_neg_random": lower(np.einsum("pr,pkr->pk", phi, psi[r]))}
    for key, value in want.items():
        np.testing.assert_allclose(np.asarray(stats[key]), value, rtol=1e-4, atol=1e-5, err_msg=key)
    fails = (f <= cfg.relabel.eps) & in_ep
    has = fails.any(1)
    assert 0 < has.sum() < len(t) or has.all()
    np.testing.assert_array_equal(np.asarray(stats["first_fail"]), lower((np.argmax(fails, 1) + 1)[has]))
    assert float(stats["frac_fail"]) == pytest.approx(has.mean())
    col = 5
    np.testing.assert_allclose(np.asarray(stats["f_profile"])[:, col],
                               np.quantile(f[in_ep[:, col], col], (0.25, 0.5, 0.75), method="lower"),
                               rtol=1e-4, atol=1e-5)


def test_relabel_cuts_where_the_probe_first_fails(dataset, params, stats_case):
    """On the probe, relabel's H' is the first alpha whose f fails (or that leaves the
    episode), clipped to [delta_min, delta_max] and to the steps left."""
    from dcsl_jax.extraction.dcsl.relabel import probe_logits
    cfg, lengths, new, probe, _ = stats_case
    f, in_ep, _ = map(np.asarray, probe_logits(params, dataset, lengths, probe, cfg))
    t = np.asarray(probe.starts)
    stop = ~((f > cfg.relabel.eps) & in_ep)[:, : cfg.relabel.delta_max - 1]
    first = np.where(stop.any(1), np.argmax(stop, 1) + 1, cfg.relabel.delta_max)
    want = np.minimum(np.clip(first, cfg.relabel.delta_min, cfg.relabel.delta_max), np.asarray(steps_left(dataset))[t])
    np.testing.assert_array_equal(np.asarray(new)[t], want)
    assert len(np.unique(want)) > 2
