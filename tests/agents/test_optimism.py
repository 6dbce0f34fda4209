"""Optimistic exploration (OAC's shifted mean): the step's KL, its direction, and off by
default."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcsl_jax.agents import optimism, sac
from dcsl_jax.nets import kl_tanh_gaussians

D, Z, B = 3, 2, 8
SCFG = sac.SACConfig(batch_size=B, critic_hidden=16, critic_layers=3, policy_hidden=16,
                     policy_layers=3, explore_beta=2.0, explore_shift_kl=0.7)


def state(seed=0, scfg=SCFG):
    from dcsl_jax.nets import GaussianHead
    head = GaussianHead(scfg.policy_hidden, scfg.policy_layers, Z, scfg.log_std_min,
                        scfg.log_std_max)
    prior = head.init(jax.random.PRNGKey(seed + 100), jnp.zeros((1, D)))["params"]
    return sac.init_sac(jax.random.PRNGKey(seed), scfg, prior, D, Z, 0)


def test_the_shift_has_exactly_the_stated_kl_and_raises_the_upper_bound():
    st = state()
    obs = jax.random.normal(jax.random.PRNGKey(1), (B, D))
    mean, log_std = sac.policy_dist(SCFG, st.policy_params, obs)
    mu = optimism.shifted_mean(SCFG, st.q_params, obs, mean, log_std)
    kl = kl_tanh_gaussians(mu, log_std, mean, log_std)           # summed over z
    np.testing.assert_allclose(kl, SCFG.explore_shift_kl, rtol=1e-4)
    # first order: a small step toward mu_E raises Q_UB in every row
    ub = lambda u: optimism.upper_bound(SCFG, st.q_params, obs, jnp.tanh(u))
    step = 1e-3 * (mu - mean)
    assert bool(jnp.all(ub(mean + step) > ub(mean)))


def test_a_flat_upper_bound_leaves_the_mean_where_it_is():
    st = state()
    flat = jax.tree.map(jnp.zeros_like, st.q_params)            # Q = 0 everywhere
    obs = jax.random.normal(jax.random.PRNGKey(2), (B, D))
    mean, log_std = sac.policy_dist(SCFG, st.policy_params, obs)
    np.testing.assert_array_equal(optimism.shifted_mean(SCFG, flat, obs, mean, log_std),
                                  mean)


def test_samples_spread_around_the_shifted_mean():
    st = state()
    obs = jnp.broadcast_to(jax.random.normal(jax.random.PRNGKey(3), (1, D)), (4096, D))
    z = optimism.optimistic_skill(SCFG, st.policy_params, st.q_params, obs,
                                  jax.random.PRNGKey(4))
    mean, log_std = sac.policy_dist(SCFG, st.policy_params, obs[:1])
    mu = optimism.shifted_mean(SCFG, st.q_params, obs[:1], mean, log_std)
    u = jnp.arctanh(jnp.clip(z, -1 + 1e-6, 1 - 1e-6))
    np.testing.assert_allclose(u.mean(axis=0), mu[0], atol=0.1)
    np.testing.assert_allclose(u.std(axis=0), jnp.exp(log_std[0]), rtol=0.1)


def test_off_by_default_and_a_bad_step_refused():
    assert sac.SACConfig().explore_beta is None
    with pytest.raises(ValueError, match="explore_shift_kl"):
        dataclasses.replace(SCFG, explore_shift_kl=0.0)
