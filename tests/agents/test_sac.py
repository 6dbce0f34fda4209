"""Skill-prior SAC: each piece against a hand computation or an independent estimate."""
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcsl_jax.agents import sac
from dcsl_jax.agents.skill_env import SkillTransition
from dcsl_jax.extraction.dcsl.model import apply
from dcsl_jax.nets import GaussianHead, kl_tanh_gaussians

D, Z, B = 3, 2, 16
SCFG = sac.SACConfig(batch_size=B, critic_hidden=16, critic_layers=3, policy_hidden=16,
                     policy_layers=3, target_kl=0.5, alpha_lr=1e-2)


def prior_head(scfg=SCFG, seed=0, z_dim=Z):
    net = GaussianHead(scfg.policy_hidden, scfg.policy_layers, z_dim, scfg.log_std_min,
                       scfg.log_std_max)
    return net.init(jax.random.PRNGKey(seed), jnp.zeros((1, D)))["params"]


PRIOR = prior_head()
PRIOR_FN = sac.make_prior_fn(SCFG, PRIOR)
update = jax.jit(sac.update, static_argnums=(0, 3))     # one compile per (scfg, prior_fn)


def random_batch(seed=0, n=B):
    k = jax.random.split(jax.random.PRNGKey(seed), 4)
    return SkillTransition(
        obs=jax.random.normal(k[0], (n, D)),
        z=jax.random.uniform(k[1], (n, Z), minval=-1, maxval=1),
        reward=jax.random.normal(k[2], (n,)), next_obs=jax.random.normal(k[3], (n, D)),
        terminal=(jnp.arange(n) % 3 == 0).astype(jnp.float32),
        duration=(jnp.arange(n) % 7 + 1).astype(jnp.float32))


def set_last_layer(params, layers, bias):
    """Zero the output kernel and set its bias: the net then outputs `bias` for any input."""
    last = f"dense_{layers - 1}"
    params = jax.tree.map(lambda x: x, params)            # a fresh (mutable) dict tree
    holder = params["mlp"] if "mlp" in params else params
    holder[last] = {"kernel": jnp.zeros_like(holder[last]["kernel"]),
                    "bias": jnp.broadcast_to(jnp.asarray(bias, jnp.float32),
                                             holder[last]["bias"].shape)}
    return params


# --- KL ----------------------------------------------------------------------------------

def test_closed_form_kl_matches_monte_carlo_of_the_tanh_distributions():
    mp, lp = np.array([0.3, -0.5, 0.8]), np.array([-0.3, 0.2, -0.6])
    mq, lq = np.array([-0.2, 0.1, 0.5]), np.array([0.1, -0.2, 0.3])
    rng = np.random.default_rng(0)
    n = 400_000
    x = np.tanh(mp + np.exp(lp) * rng.standard_normal((n, 3)))     # samples of tanh N_p

    def log_density(x, m, ls):   # density of x = tanh(u), u ~ N(m, e^ls): change of variables
        u = np.arctanh(x)
        log_n = -0.5 * ((u - m) / np.exp(ls)) ** 2 - ls - 0.5 * np.log(2 * np.pi)
        return np.sum(log_n - np.log1p(-x ** 2), axis=-1)

    diff = log_density(x, mp, lp) - log_density(x, mq, lq)
    mc, se = diff.mean(), diff.std() / math.sqrt(n)
    args = [jnp.asarray(a, jnp.float32)[None] for a in (mp, lp, mq, lq)]
    closed = float(kl_tanh_gaussians(*args)[0])
    assert abs(closed - mc) < 5 * se + 1e-5, (closed, mc, se)
    summed = dataclasses.replace(SCFG, kl_reduction="sum")
    assert float(sac.prior_divergence(summed, *args)[0]) == pytest.approx(closed, rel=1e-6)
    assert float(sac.prior_divergence(SCFG, *args)[0]) == pytest.approx(closed / 3, rel=1e-6)


# --- init --------------------------------------------------------------------------------

def test_policy_equals_prior_at_init(cfg, params):
    scfg = dataclasses.replace(SCFG, policy_hidden=cfg.model.hidden, policy_layers=cfg.model.mlp_layers,
                               log_std_min=cfg.model.log_std_min, log_std_max=cfg.model.log_std_max)
    head = params["params"]["skill_prior_head"]
    state = sac.init_sac(jax.random.PRNGKey(0), scfg, head, cfg.data.obs_dim, cfg.model.skill_dim)
    obs = jax.random.normal(jax.random.PRNGKey(1), (32, cfg.data.obs_dim))
    got = sac.policy_dist(scfg, state.policy_params, obs)
    want = apply(cfg, params, "skill_prior", obs)
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)
    np.testing.assert_array_equal(sac.deterministic_skill(scfg, state.policy_params, obs),
                                  jnp.tanh(want[0]))
    prior_fn = sac.make_prior_fn(scfg, head)
    kl = sac.prior_divergence(scfg, *got, *prior_fn(obs))
    np.testing.assert_array_equal(kl, 0.0)
    with pytest.raises(ValueError):
        sac.init_sac(jax.random.PRNGKey(0), dataclasses.replace(scfg, policy_layers=3), head,
                     cfg.data.obs_dim, cfg.model.skill_dim)


# --- critic target -----------------------------------------------------------------------

@pytest.mark.parametrize("discount", ["per_skill", "duration"])
@pytest.mark.parametrize("reduction", ["mean", "sum"])
def test_critic_target_by_hand(discount, reduction):
    scfg = dataclasses.replace(SCFG, discount=discount, kl_reduction=reduction, gamma=0.9)
    state = sac.init_sac(jax.random.PRNGKey(0), scfg, prior_head(), D, Z)
    m0, l0, m1, l1 = 0.4, -0.7, -0.1, 0.2            # policy and prior, same in every dim
    policy = set_last_layer(state.policy_params, scfg.policy_layers, [m0] * Z + [l0] * Z)
    target = jax.vmap(lambda p, c: set_last_layer(p, scfg.critic_layers, c))(
        state.q_params, jnp.array([3.0, 5.0]))           # twin target Qs are 3 and 5
    online = jax.vmap(lambda p, c: set_last_layer(p, scfg.critic_layers, c))(
        state.q_params, jnp.array([100.0, 100.0]))       # must not be used by the target
    state = state.replace(policy_params=policy, target_q_params=target, q_params=online,
                          log_alpha=jnp.log(jnp.float32(0.5)))
    prior_fn = lambda obs: (jnp.full(obs.shape[:-1] + (Z,), m1),
                            jnp.full(obs.shape[:-1] + (Z,), l1))
    batch = SkillTransition(
        obs=jnp.zeros((4, D)), z=jnp.zeros((4, Z)), reward=jnp.array([1.0, -2.0, 0.5, 0.0]),
        next_obs=jnp.ones((4, D)), terminal=jnp.array([0.0, 0.0, 1.0, 0.0]),
        duration=jnp.array([1.0, 7.0, 3.0, 12.0]))
    y = jax.jit(sac.critic_target, static_argnums=(0, 3))(scfg, state, batch, prior_fn,
                                                          jax.random.PRNGKey(5))
    kl_dim = l1 - l0 + (math.exp(2 * l0) + (m0 - m1) ** 2) / (2 * math.exp(2 * l1)) - 0.5
    kl = kl_dim * (Z if reduction == "sum" else 1)
    value = 3.0 - 0.5 * kl
    want = []
    for r, t, d in zip([1.0, -2.0, 0.5, 0.0], [0, 0, 1, 0], [1, 7, 3, 12]):
        g = 0.9 if discount == "per_skill" else 0.9 ** d
        want.append(r + g * (1 - t) * value)
    np.testing.assert_allclose(y, want, rtol=1e-5)


# --- alpha, Polyak -------------------------------------------------------------------------

@pytest.mark.parametrize("form", ["spirl", "log_alpha"])
def test_alpha_first_adam_step(form):
    scfg = dataclasses.replace(SCFG, alpha_loss=form)     # target_kl 0.5, alpha_lr 1e-2
    batch = random_batch()
    # pi == p at init, KL = 0 < target: alpha must shrink; one Adam step moves by exactly lr
    state = sac.init_sac(jax.random.PRNGKey(0), scfg, PRIOR, D, Z)
    new, info = update(scfg, state, batch, PRIOR_FN, jax.random.PRNGKey(1))
    assert float(info["prior_divergence"]) == pytest.approx(0.0, abs=1e-6)
    assert float(new.log_alpha) == pytest.approx(-1e-2, rel=1e-5)
    assert float(info["alpha"]) == pytest.approx(math.exp(-1e-2), rel=1e-6)
    # policy far from p, KL > target: alpha must grow by lr
    far = jax.tree.map(lambda x: x, state.policy_params)
    last = far["mlp"][f"dense_{scfg.policy_layers - 1}"]
    last["bias"] = last["bias"].at[:Z].add(2.0)
    state = state.replace(policy_params=far, log_alpha=jnp.log(jnp.float32(2.0)))
    new, info = update(scfg, state, batch, PRIOR_FN, jax.random.PRNGKey(1))
    assert float(info["prior_divergence"]) > 1.0
    assert float(new.log_alpha) == pytest.approx(math.log(2.0) + 1e-2, rel=1e-5)


def _far_policy(state, scfg):
    """pi's mean moved 2 away from the prior's in every skill dim: KL(pi || p) > 1."""
    far = jax.tree.map(lambda x: x, state.policy_params)
    last = far["mlp"][f"dense_{scfg.policy_layers - 1}"]
    last["bias"] = last["bias"].at[:Z].add(2.0)
    return state.replace(policy_params=far)


def test_alpha_max_bounds_alpha_without_wind_up():
    scfg = dataclasses.replace(SCFG, alpha_max=2.0)        # alpha_lr 1e-2, target_kl 0.5
    batch = random_batch()
    state = sac.init_sac(jax.random.PRNGKey(0), scfg, PRIOR, D, Z)
    # KL above the target at the bound: the controller pushes up, the bound holds exactly
    at_bound = _far_policy(state, scfg).replace(log_alpha=jnp.log(jnp.float32(2.0)))
    new, info = update(scfg, at_bound, batch, PRIOR_FN, jax.random.PRNGKey(1))
    assert float(info["prior_divergence"]) > 1.0
    assert float(new.log_alpha) == pytest.approx(math.log(2.0), rel=1e-6)
    assert float(info["alpha"]) == pytest.approx(2.0, rel=1e-6)
    for _ in range(5):                                      # pushed up again and again
        new, info = update(scfg, new.replace(policy_params=at_bound.policy_params), batch,
                           PRIOR_FN, jax.random.PRNGKey(1))
    assert float(new.log_alpha) == pytest.approx(math.log(2.0), rel=1e-6)
    # KL under the target (pi == p): alpha leaves the bound at the first step, by lr
    back = state.replace(log_alpha=jnp.log(jnp.float32(2.0)))
    new, _ = update(scfg, back, batch, PRIOR_FN, jax.random.PRNGKey(1))
    assert float(new.log_alpha) == pytest.approx(math.log(2.0) - 1e-2, rel=1e-5)
    # the default has no bound: the same push takes alpha above 2
    new, _ = update(SCFG, at_bound, batch, PRIOR_FN, jax.random.PRNGKey(1))
    assert float(new.log_alpha) == pytest.approx(math.log(2.0) + 1e-2, rel=1e-5)


def test_fixed_alpha_is_never_tuned_and_enters_both_losses():
    scfg = dataclasses.replace(SCFG, fixed_alpha=0.3)
    batch = random_batch()
    state = _far_policy(sac.init_sac(jax.random.PRNGKey(0), scfg, PRIOR, D, Z), scfg)
    assert float(sac.alpha_value(scfg, state.log_alpha)) == pytest.approx(0.3, rel=1e-6)
    new = state
    for k in range(3):
        new, info = update(scfg, new, batch, PRIOR_FN, jax.random.PRNGKey(k))
        assert float(info["alpha"]) == pytest.approx(0.3, rel=1e-6)
    assert float(new.log_alpha) == float(state.log_alpha)
    # the critic's target uses 0.3 whatever the state's log_alpha says
    moved = state.replace(log_alpha=jnp.float32(5.0))
    y_fixed = sac.critic_target(scfg, moved, batch, PRIOR_FN, jax.random.PRNGKey(3))
    tuned = dataclasses.replace(SCFG)                       # exp(log_alpha) = 0.3 by hand
    y_hand = sac.critic_target(tuned, state.replace(log_alpha=jnp.log(jnp.float32(0.3))),
                               batch, PRIOR_FN, jax.random.PRNGKey(3))
    np.testing.assert_allclose(y_fixed, y_hand, rtol=1e-6)
    with pytest.raises(ValueError):
        sac.SACConfig(fixed_alpha=0.0)
    with pytest.raises(ValueError):
        sac.SACConfig(alpha_min=2.0, alpha_max=1.0)


def test_reward_scale_scales_the_reward_in_the_critic_target():
    batch = random_batch()
    state = sac.init_sac(jax.random.PRNGKey(0), SCFG, PRIOR, D, Z)
    key = jax.random.PRNGKey(3)
    y1 = sac.critic_target(SCFG, state, batch, PRIOR_FN, key)
    y01 = sac.critic_target(dataclasses.replace(SCFG, reward_scale=0.1), state, batch,
                            PRIOR_FN, key)
    np.testing.assert_allclose(y1 - y01, 0.9 * np.asarray(batch.reward), rtol=1e-5, atol=1e-6)


def test_polyak_target_update_exact():
    state = sac.init_sac(jax.random.PRNGKey(0), SCFG, PRIOR, D, Z)
    old_target = jax.tree.map(lambda x: x + 0.25, state.target_q_params)
    state = state.replace(target_q_params=old_target)
    new, _ = update(SCFG, state, random_batch(), PRIOR_FN, jax.random.PRNGKey(2))
    tau = SCFG.tau
    for new_t, new_q, old_t, old_q in zip(*map(jax.tree.leaves, (
            new.target_q_params, new.q_params, old_target, state.q_params))):
        np.testing.assert_allclose(new_t, tau * np.asarray(new_q) + (1 - tau) * np.asarray(old_t),
                                   rtol=1e-6, atol=1e-7)
        assert not np.allclose(new_q, old_q)       # the critics did move
    assert int(new.step) == 1


# --- jit / vmap ----------------------------------------------------------------------------

def test_update_jits_and_vmaps_over_seeds():
    batch = random_batch()
    init_keys = jax.random.split(jax.random.PRNGKey(7), 3)
    update_keys = jax.random.split(jax.random.PRNGKey(8), 3)

    def run(init_key, update_key):      # init and update of one seed, vmapped below
        state = sac.init_sac(init_key, SCFG, PRIOR, D, Z)
        return sac.update(SCFG, state, batch, PRIOR_FN, update_key)

    states, infos = jax.jit(jax.vmap(run))(init_keys, update_keys)
    for k in range(3):
        single = sac.init_sac(init_keys[k], SCFG, PRIOR, D, Z)            # eager
        single, info = update(SCFG, single, batch, PRIOR_FN, update_keys[k])   # plain jit
        for a, b in zip(jax.tree.leaves((states, infos)), jax.tree.leaves((single, info))):
            np.testing.assert_allclose(a[k], b, rtol=1e-5, atol=1e-6)
    assert not np.allclose(infos["critic_loss"][0], infos["critic_loss"][1])   # seeds differ


# --- learning sanity -----------------------------------------------------------------------

def test_bandit_moves_policy_toward_best_skill():
    """Reward -||z - z*||^2, terminal: Q learns the bowl, pi climbs it (alpha starts small).

    300 updates at lr 1e-2 take the mean distance of tanh(mean) to z* over 64 random
    observations from 0.73 to ~0.25 (three seeds 0.23-0.26); the margin asserted is 0.4."""
    z_star = jnp.array([0.6, -0.4])
    scfg = dataclasses.replace(SCFG, lr=1e-2, init_alpha=0.1, batch_size=64)
    prior = prior_head(seed=3)
    prior_fn = sac.make_prior_fn(scfg, prior)
    obs = jax.random.normal(jax.random.PRNGKey(4), (64, D))

    def step(state, key):
        k_z, k_u = jax.random.split(key)
        z = jax.random.uniform(k_z, (64, Z), minval=-1, maxval=1)
        batch = SkillTransition(obs=obs, z=z, reward=-jnp.sum((z - z_star) ** 2, -1),
                                next_obs=obs, terminal=jnp.ones(64), duration=jnp.ones(64))
        return sac.update(scfg, state, batch, prior_fn, k_u)[0], None

    state = sac.init_sac(jax.random.PRNGKey(0), scfg, prior, D, Z)
    dist = lambda s: float(jnp.mean(jnp.linalg.norm(
        sac.deterministic_skill(scfg, s.policy_params, obs) - z_star, axis=-1)))
    before = dist(state)
    keys = jax.random.split(jax.random.PRNGKey(9), 300)
    state, _ = jax.jit(lambda s: jax.lax.scan(step, s, keys))(state)
    after = dist(state)
    assert after < 0.4 and after < 0.5 * before, (before, after)


@pytest.mark.parametrize("norm", ["none", "layer"])
def test_the_critic_head_scale_scales_q_at_init(norm):
    """head_scale multiplies only the last Dense's init (zero bias): Q at the same key is
    head_scale times Q at 1; at 0, Q and dQ/dz are 0 everywhere; 1 is the default."""
    obs = jax.random.normal(jax.random.PRNGKey(0), (7, 4))
    z = jax.random.normal(jax.random.PRNGKey(1), (7, 5))
    q_of = lambda scale: sac.QNetwork(16, 4, norm=norm, head_scale=scale)
    key = jax.random.PRNGKey(2)
    p1, ph, p0 = (q_of(s).init(key, obs, z) for s in (1.0, 0.25, 0.0))
    q1 = q_of(1.0).apply(p1, obs, z)
    assert float(jnp.abs(q1).max()) > 1e-3
    np.testing.assert_allclose(q_of(0.25).apply(ph, obs, z), 0.25 * q1, rtol=1e-6)
    assert float(jnp.abs(q_of(0.0).apply(p0, obs, z)).max()) == 0.0
    dz = jax.grad(lambda zz: q_of(0.0).apply(p0, obs, zz).sum())(z)
    assert float(jnp.abs(dz).max()) == 0.0
    assert sac.SACConfig().critic_head_scale == 1.0
    assert sac._q_net(sac.SACConfig(critic_head_scale=0.0)).head_scale == 0.0
    default = sac.QNetwork(16, 4, norm=norm).init(key, obs, z)
    assert jax.tree_util.tree_all(jax.tree.map(lambda a, b: bool((a == b).all()), default, p1))


def test_a_negative_critic_head_scale_is_refused():
    with pytest.raises(ValueError, match="critic_head_scale"):
        sac.SACConfig(critic_head_scale=-1.0)
