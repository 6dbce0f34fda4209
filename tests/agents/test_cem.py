"""CEM planner: convergence, one refit against NumPy, momentum, clipping, batching, masks."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcsl_jax.agents.cem import (CEMConfig, cem_iteration, min_std_schedule, plan,
                                 plan_where, planning_horizon, sequence_score, shift_mean)

K, Z, H = 3, 2, 4
Z_STAR = jnp.array([[0.3, -0.5], [0.6, 0.1], [-0.2, 0.4]])


def quadratic_score(h, zs, horizon):
    """-sum_{k<horizon} ||z_k - z*_k - h[:Z]||^2 (h shifts the optimum, so envs differ)."""
    target = Z_STAR + h[:Z]
    live = (jnp.arange(zs.shape[1]) < horizon)[None, :]
    return -jnp.sum(live * jnp.sum((zs - target) ** 2, -1), -1)


def policy_zero(h, rng):
    return jnp.zeros((K, Z))


def policy_noise(h, rng):
    return 0.5 * jax.random.uniform(rng, (K, Z), minval=-1, maxval=1)


def test_plan_finds_quadratic_optimum():
    ccfg = CEMConfig(horizon=K)
    z, mean = jax.jit(functools.partial(plan, ccfg, quadratic_score, policy_zero))(
        jnp.zeros(H), jax.random.PRNGKey(0), jnp.zeros((K, Z)), K, 0.05, False)
    np.testing.assert_allclose(mean, Z_STAR, atol=0.06)
    # the executed skill is one elite's first step: within the last std of the optimum
    np.testing.assert_allclose(z, Z_STAR[0], atol=0.2)


def test_one_iteration_matches_numpy():
    ccfg = CEMConfig(horizon=K)
    key = jax.random.PRNGKey(3)
    mean = jnp.array([[0.2, 0.0], [-0.1, 0.3], [0.0, 0.0]])
    std = jnp.full((K, Z), 0.7)
    pol = jax.vmap(policy_noise, (None, 0))(jnp.zeros(H), jax.random.split(key, 25))
    m2, s2, w, elites = cem_iteration(ccfg, quadratic_score, jnp.zeros(H), pol, mean, std,
                                      key, K, 0.05)
    eps = np.asarray(jax.random.normal(key, (512, K, Z)), np.float64)
    samples = np.clip(np.asarray(mean) + np.asarray(std) * eps, -0.999, 0.999)
    zs = np.concatenate([samples, np.asarray(pol, np.float64)])
    scores = -np.sum((zs - np.asarray(Z_STAR)) ** 2, (1, 2))
    top = np.argsort(-scores)[:64]
    np.testing.assert_allclose(np.sort(np.asarray(elites).reshape(64, -1), 0),
                               np.sort(zs[top].reshape(64, -1), 0), atol=1e-6)
    e = zs[top]
    wn = np.exp(0.5 * (scores[top] - scores[top].max()))
    wn /= wn.sum()
    new_mean = np.einsum("e,ekz->kz", wn, e)
    new_std = np.sqrt(np.einsum("e,ekz->kz", wn, (e - new_mean) ** 2))
    np.testing.assert_allclose(np.sort(w), np.sort(wn), rtol=1e-5)
    np.testing.assert_allclose(m2, 0.1 * np.asarray(mean) + 0.9 * new_mean, atol=1e-5)
    np.testing.assert_allclose(s2, np.clip(new_std, 0.05, 2.0), atol=1e-5)


@pytest.mark.parametrize("momentum", [0.0, 0.1, 1.0])
def test_momentum_blends_old_mean(momentum):
    ccfg = CEMConfig(horizon=K, momentum=momentum)
    key = jax.random.PRNGKey(1)
    mean = jnp.full((K, Z), 0.4)
    pol = jnp.zeros((25, K, Z))
    args = (quadratic_score, jnp.zeros(H), pol, mean, jnp.ones((K, Z)), key, K, 0.05)
    fresh = cem_iteration(CEMConfig(horizon=K, momentum=0.0), *args)[0]   # = new_mean
    got = cem_iteration(ccfg, *args)[0]
    np.testing.assert_allclose(got, momentum * mean + (1 - momentum) * fresh, atol=1e-6)


def test_samples_and_plan_are_clipped():
    ccfg = CEMConfig(horizon=K)
    far = jnp.full((K, Z), 5.0)            # every sample lands on the +0.999 face
    _, _, _, elites = cem_iteration(ccfg, lambda h, zs, n: jnp.zeros(zs.shape[0]),
                                    jnp.zeros(H), jnp.zeros((25, K, Z)) + 0.999, far,
                                    jnp.full((K, Z), 0.1), jax.random.PRNGKey(0), K, 0.05)
    assert float(jnp.max(jnp.abs(elites))) <= 0.999 + 1e-7
    np.testing.assert_allclose(elites, 0.999, atol=1e-6)
    # a score that always wants larger z: the executed skill, noise included, stays inside
    up = lambda h, zs, n: jnp.sum(zs, (1, 2)) * 100.0
    z, mean = plan(ccfg, up, policy_zero, jnp.zeros(H), jax.random.PRNGKey(2),
                   jnp.zeros((K, Z)), K, 0.5, True)
    assert float(jnp.max(jnp.abs(z))) <= 0.999 + 1e-7
    assert float(jnp.max(jnp.abs(mean))) <= 0.999 + 1e-7


E = 6
BATCH_CCFG = CEMConfig(horizon=K, num_samples=128, num_elites=16)
PLAN_ONE = functools.partial(plan, BATCH_CCFG, quadratic_score, policy_noise)
PLAN_ONE_JIT = jax.jit(PLAN_ONE)            # one env at a time: the loop is the reference
PLAN_ALL = jax.jit(jax.vmap(PLAN_ONE, (0, 0, 0, None, None, None)))   # shared compiles


def _batch(seed=0):
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(seed), 3)
    hs = 0.3 * jax.random.uniform(k1, (E, H), minval=-1, maxval=1)
    prev = 0.2 * jax.random.normal(k2, (E, K, Z))
    return hs, jax.random.split(k3, E), prev


def test_jit_vmap_equals_python_loop():
    hs, keys, prev = _batch()
    zb, mb = PLAN_ALL(hs, keys, prev, 2, 0.05, True)
    for e in range(E):
        z, m = PLAN_ONE_JIT(hs[e], keys[e], prev[e], 2, 0.05, True)
        np.testing.assert_allclose(zb[e], z, atol=1e-5)
        np.testing.assert_allclose(mb[e], m, atol=1e-5)


def test_plan_where_equals_plan_all_then_select():
    hs, keys, prev = _batch(seed=1)
    z_old = jnp.full((E, Z), 0.5)
    need = jnp.array([True, False, True, True, False, True])   # 4 requests, room for 3
    size = 3
    f = jax.jit(functools.partial(plan_where, BATCH_CCFG, quadratic_score, policy_noise),
                static_argnames="size")
    z, mean, planned = f(hs, keys, prev, z_old, need, size=size, horizon=2, min_std=0.05)
    z_all, mean_all = PLAN_ALL(hs, keys, prev, 2, 0.05, True)
    expect_planned = np.asarray(need) & (np.cumsum(np.asarray(need)) <= size)
    np.testing.assert_array_equal(planned, [True, False, True, True, False, False])
    np.testing.assert_array_equal(planned, expect_planned)
    sel = expect_planned[:, None]
    np.testing.assert_allclose(z, np.where(sel, z_all, z_old), atol=1e-5)
    np.testing.assert_allclose(mean, np.where(sel[..., None], mean_all, prev), atol=1e-5)


# --- sequence scores on a linear toy model, against a NumPy loop ---------------------------
W = np.arange(H * Z, dtype=np.float32).reshape(Z, H) / 10.0
toy = dict(
    dynamics_fn=lambda h, z: 0.9 * h + z @ jnp.asarray(W),
    reward_fn=lambda h, z: jnp.sum(h, -1) + jnp.sum(z ** 2, -1),
    q_fn=lambda h, z: 2.0 * jnp.sum(h, -1) - jnp.sum(z, -1),
    policy_fn=lambda h: jnp.tanh(h[..., :Z]),
)


def _numpy_score(h, zs, horizon, mode, gamma=0.9):
    out = []
    for seq in np.asarray(zs, np.float64):
        hk, total = np.asarray(h, np.float64), 0.0
        for k in range(horizon):
            z = seq[k]
            total += (2 * hk.sum() - z.sum()) if mode == "paper" else gamma ** k * (
                hk.sum() + (z ** 2).sum())
            hk = 0.9 * hk + z @ W
        if mode == "tdmpc":
            total += gamma ** horizon * (2 * hk.sum() - np.tanh(hk[:Z]).sum())
        out.append(total)
    return np.array(out)


@pytest.mark.parametrize("mode", ["paper", "tdmpc"])
@pytest.mark.parametrize("horizon", [1, 2, 3])
def test_sequence_score_hand_and_horizon_mask(mode, horizon):
    h = jnp.array([0.1, -0.2, 0.3, 0.0])
    zs = jax.random.uniform(jax.random.PRNGKey(0), (5, K, Z), minval=-1, maxval=1)
    score = jax.jit(lambda zs, n: sequence_score(h, zs, n, gamma=0.9, score=mode, **toy))
    got = score(zs, horizon)
    np.testing.assert_allclose(got, _numpy_score(h, zs, horizon, mode), rtol=1e-5, atol=1e-5)
    junk = zs.at[:, horizon:].set(7.0)       # steps >= horizon are irrelevant
    np.testing.assert_allclose(score(junk, horizon), got, rtol=1e-6, atol=1e-6)


def test_plan_mean_zero_beyond_horizon_and_warm_start():
    ccfg = CEMConfig(horizon=K)
    z, mean = plan(ccfg, quadratic_score, policy_zero, jnp.zeros(H), jax.random.PRNGKey(0),
                   jnp.zeros((K, Z)), 2, 0.05, False)
    np.testing.assert_array_equal(mean[2:], 0.0)
    np.testing.assert_allclose(mean[:2], Z_STAR[:2], atol=0.06)
    prev = jnp.arange(K * Z, dtype=jnp.float32).reshape(K, Z)
    np.testing.assert_array_equal(shift_mean(prev), jnp.concatenate([prev[1:], jnp.zeros((1, Z))]))


def test_schedules():
    ccfg = CEMConfig()
    assert [int(planning_horizon(ccfg, s)) for s in (0, 12_500, 25_000, 10**7)] == [1, 5, 10, 10]
    np.testing.assert_allclose([min_std_schedule(ccfg, s) for s in (0, 12_500, 25_000, 10**7)],
                               [0.5, 0.275, 0.05, 0.05], rtol=1e-6)
