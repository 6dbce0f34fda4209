"""Skill model learning: the loss at hand-set constants, EMA, jit/vmap over seeds, learning,
the prior distillation (actor only, its own optimiser)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcsl_jax.agents import cem
from dcsl_jax.agents.skill_model.losses import distill_loss, model_loss
from dcsl_jax.agents.skill_model.networks import SkillModelConfig, planning_fns
from dcsl_jax.agents.skill_model.train import distill, init_skill_model, update
from dcsl_jax.config import Config
from dcsl_jax.extraction.dcsl.model import apply, init_params
from dcsl_jax.nets import ema_update

ECFG = Config().replace(data=dict(obs_dim=4, action_dim=2),
                        model=dict(skill_dim=2, hidden=16, mlp_layers=3, state_latent=8,
                                   rep_hidden=8, state_encoder="mlp", skill_encoder="mlp"))
B, K, D, Z = 8, 3, 4, 2
MCFG = SkillModelConfig(horizon=K, heads_hidden=16, heads_layers=3, distill_steps=50)
EXT = init_params(jax.random.PRNGKey(42), ECFG)
PRIOR_FN = lambda obs: apply(ECFG, EXT, "skill_prior", obs)    # noqa: E731


def _init(key):
    return init_skill_model(key, MCFG, ECFG, EXT, D, Z)


def _update(state, batch, key):
    return update(MCFG, state, batch, PRIOR_FN, key)


STEP = jax.jit(_update)      # one compile shared by the tests below (CPU time is scarce)


def _batch(seed=0):
    k = jax.random.split(jax.random.PRNGKey(seed), 4)
    return {"obs": jax.random.normal(k[0], (B, K + 1, D)),
            "z": 0.9 * jax.random.uniform(k[1], (B, K, Z), minval=-1, maxval=1),
            "reward": jax.random.uniform(k[2], (B, K)),
            "terminal": jnp.zeros((B, K)).at[1, 2].set(1.0).at[4, 0].set(1.0),
            "duration": jax.random.randint(k[3], (B, K), 4, 13).astype(jnp.float32),
            "mask": jnp.ones((B, K)).at[4, 1:].set(0.0)}


def _set_const(params, path, bias):
    """Zero the kernel of the Dense at `path` and set its bias: the net outputs `bias`."""
    def go(tree, keys):
        if not keys:
            return {"kernel": jnp.zeros_like(tree["kernel"]),
                    "bias": jnp.broadcast_to(jnp.asarray(bias, jnp.float32), tree["bias"].shape)}
        return {**tree, keys[0]: go(tree[keys[0]], keys[1:])}
    return go(params, path)


def _constant_model(model, e, t, r0, q):
    last = f"dense_{ECFG.model.mlp_layers - 1}"
    model = _set_const(model, ("latent", "params", "state_encoder_mlp", last), e)
    model = _set_const(model, ("latent", "params", "target_predictor_mlp", last), t)
    model = _set_const(model, ("reward", "params", "head_0", "out"), r0)
    for i, qi in enumerate(q):
        model = _set_const(model, ("critic", "params", f"head_{i}", "out"), qi)
    return model


@pytest.mark.parametrize("discount", ["per_skill", "duration"])
def test_model_loss_at_hand_set_constants(discount):
    mcfg = SkillModelConfig(**{**MCFG.__dict__, "discount": discount})
    state = init_skill_model(jax.random.PRNGKey(0), mcfg, ECFG, EXT, D, Z)
    e, t, ebar = (np.linspace(-1, 1, 8), np.linspace(0.5, -0.3, 8), np.linspace(0.2, 0.9, 8))
    r0, q, qbar = 0.3, (1.5, 2.0), (0.7, 0.4)
    model = _constant_model(state.model, e, t, r0, q)
    target = _constant_model(state.target, ebar, 0.0, 0.0, qbar)
    batch = _batch()
    loss, info = jax.jit(lambda *a: model_loss(mcfg, ECFG, *a))(
        model, target, state.actor, batch, jax.random.PRNGKey(1))

    r, term = np.asarray(batch["reward"], np.float64), np.asarray(batch["terminal"])
    m, dur = np.asarray(batch["mask"]), np.asarray(batch["duration"])
    disc = 0.99 if discount == "per_skill" else 0.99 ** dur
    y = r + (1 - term) * disc * min(qbar)
    rho = 0.5 ** np.arange(K)
    cons = np.mean((t - ebar) ** 2)
    rows = (2.0 * np.sum(m * rho * cons, 1)
            + 0.5 * 0.5 * np.sum(m * (rho + 1) * (r0 - r) ** 2, 1)
            + 0.1 * np.sum(m * (rho + 1) * ((q[0] - y) ** 2 + (q[1] - y) ** 2), 1))
    np.testing.assert_allclose(loss, rows.mean() / K, rtol=1e-5)
    np.testing.assert_allclose(info["consistency_loss"], np.mean(np.sum(m * rho * cons, 1)),
                               rtol=1e-5)


def test_ema_moves_by_exactly_one_minus_tau():
    """nets.ema_update (the skill model's and the extraction's EMA target) at known values:
    blended where due, unchanged where not."""
    a = {"w": jnp.array([0.0, 1.0, -2.0])}
    b = {"w": jnp.array([1.0, 1.0, 2.0])}
    np.testing.assert_allclose(ema_update(a, b, 0.99)["w"], [0.01, 1.0, -1.96], rtol=1e-6)
    np.testing.assert_array_equal(ema_update(a, b, 0.99, due=jnp.bool_(False))["w"], a["w"])
    # inside update: untouched after the 1st update, blended after the 2nd (every 2)
    state = _init(jax.random.PRNGKey(0))
    s1, _ = STEP(state, _batch(), jax.random.PRNGKey(1))
    jax.tree.map(np.testing.assert_array_equal, s1.target, state.target)
    s2, _ = STEP(s1, _batch(), jax.random.PRNGKey(2))
    expect = jax.tree.map(lambda t, o: 0.99 * t + 0.01 * o, s1.target, s2.model)
    jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7),
                 s2.target, expect)
    assert not np.allclose(s2.target["critic"]["params"]["head_0"]["out"]["kernel"],
                           s1.target["critic"]["params"]["head_0"]["out"]["kernel"])


def test_update_jit_vmap_over_seeds_equals_single_runs():
    batch = _batch()
    keys = jax.random.split(jax.random.PRNGKey(7), 3)
    states = jax.vmap(_init)(keys)
    vstep = jax.jit(jax.vmap(_update, (0, None, 0)))
    singles = [_init(k) for k in keys]
    for t in range(4):
        step_keys = jax.vmap(lambda k: jax.random.fold_in(k, t))(keys)
        states, vinfo = vstep(states, batch, step_keys)
        for i in range(3):
            singles[i], info = STEP(singles[i], batch, step_keys[i])
            np.testing.assert_allclose(vinfo["model_loss"][i], info["model_loss"], rtol=1e-5)
    for i in range(3):
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5),
                     jax.tree.map(lambda x: x[i], (states.actor, states.model, states.log_alpha)),
                     (singles[i].actor, singles[i].model, singles[i].log_alpha))
    assert not np.allclose(vinfo["model_loss"][0], vinfo["model_loss"][1])   # seeds differ
    assert float(states.log_alpha[0]) != 0.0      # log(init_alpha = 1) moved from the start


def test_loss_decreases_on_a_fixed_batch():
    batch, state = _batch(3), _init(jax.random.PRNGKey(0))
    losses = []
    for t in range(100):
        state, info = STEP(state, batch, jax.random.PRNGKey(t))
        losses.append(float(info["model_loss"]))
    losses = np.asarray(losses)
    assert np.all(np.isfinite(losses))
    assert losses[-10:].mean() < 0.5 * losses[:5].mean(), (losses[:5], losses[-10:])


def test_distill_pulls_pi_to_the_prior_and_moves_nothing_else():
    """`distill` (SkiMo's pi = prior at the start of RL, made so for DCSL's p(z|s)): the
    closed-form KL(p || pi) falls; the model, its target, alpha, the RL actor optimiser
    and the update count are untouched; zero steps (traced) leave pi as it was."""
    batch, state0 = _batch(5), _init(jax.random.PRNGKey(0))
    loss = jax.jit(lambda a: distill_loss(MCFG, ECFG, state0.model, a, batch, PRIOR_FN))
    run = jax.jit(lambda s, n: distill(MCFG, s, lambda k: batch, PRIOR_FN,
                                       jax.random.PRNGKey(1), n))
    state, last = run(state0, 40)
    assert float(loss(state.actor)) < 0.5 * float(loss(state0.actor))
    assert 0.0 < float(last) < float(loss(state0.actor))     # the last step's loss
    for name in ("model", "target", "log_alpha", "actor_opt", "alpha_opt", "step"):
        jax.tree.map(np.testing.assert_array_equal, getattr(state, name), getattr(state0, name))
    assert not np.allclose(state.actor["params"]["mlp"]["dense_0"]["kernel"],
                           state0.actor["params"]["mlp"]["dense_0"]["kernel"])
    same, _ = run(state0, 0)
    jax.tree.map(np.testing.assert_array_equal, same.actor, state0.actor)


def test_update_steps_alpha_from_the_first_update():
    """No update is a distillation update any more: alpha moves at once."""
    state0 = _init(jax.random.PRNGKey(0))
    state, info = STEP(state0, _batch(5), jax.random.PRNGKey(1))
    assert float(state.log_alpha) != float(state0.log_alpha) and int(state.step) == 1
    assert "distill_loss" not in info


def test_planning_fns_plug_into_cem():
    state = _init(jax.random.PRNGKey(0))
    enc, score_fn, policy_fn = planning_fns(MCFG, state, K)
    ccfg = cem.CEMConfig(horizon=K, num_samples=64, num_policy=5, num_elites=8)
    h = enc(jnp.ones((2, D)))
    z, mean, planned = jax.jit(lambda h: cem.plan_where(
        ccfg, score_fn, policy_fn, h, jax.random.split(jax.random.PRNGKey(0), 2),
        jnp.zeros((2, K, Z)), jnp.zeros((2, Z)), jnp.array([True, False]), 2, 2, 0.05))(h)
    assert z.shape == (2, Z) and mean.shape == (2, K, Z)
    assert bool(planned[0]) and not bool(planned[1])
    assert float(jnp.abs(z[0]).max()) > 0 and float(jnp.abs(z[1]).max()) == 0


G = 3


def _goal_batch(seed=0):
    """_batch plus per-row goals; the reward is the goal's first coordinate, so only a
    model that reads the goal can fit it."""
    batch = _batch(seed)
    goal = jax.random.normal(jax.random.PRNGKey(100 + seed), (B, 1, G))
    goal = jnp.broadcast_to(goal, (B, K + 1, G))
    return {**batch, "goal": goal, "reward": goal[:, :-1, 0]}


def test_goal_heads_equal_the_goal_less_heads_at_init_and_then_read_the_goal():
    """R(h, z, g) and Q(h, z, g) start as the goal-less heads of the same key (zero goal
    rows; the target a copy), so a plan at init does not depend on the goal; updates on
    goal-dependent rewards move the goal rows and the plan's scores then differ by goal."""
    key = jax.random.PRNGKey(0)
    blind = _init(key)
    state = init_skill_model(key, MCFG, ECFG, EXT, D, Z, goal_dim=G)
    jax.tree.map(np.testing.assert_array_equal, state.target, state.model)
    for name in ("reward", "critic"):
        heads = state.model[name]["params"]
        for head, p in heads.items():
            np.testing.assert_array_equal(p["dense_in"]["kernel"][-G:], 0.0)
            np.testing.assert_array_equal(p["dense_in"]["kernel"][:-G],
                                          blind.model[name]["params"][head]["dense_in"]["kernel"])
    obs = jax.random.normal(jax.random.PRNGKey(1), (D,))
    zs = jax.random.uniform(jax.random.PRNGKey(2), (16, K, Z), minval=-1, maxval=1)
    goal_a, goal_b = jnp.array([0.5, -0.2, 0.1]), jnp.array([-0.4, 0.3, 0.2])

    def scores(s):
        enc, score_fn, _ = planning_fns(MCFG, s, K)
        return [np.asarray(score_fn(enc(obs, g), zs, K)) for g in (goal_a, goal_b)]
    s_a, s_b = scores(state)
    np.testing.assert_array_equal(s_a, s_b)
    enc_blind, score_blind, _ = planning_fns(MCFG, blind, K)
    np.testing.assert_allclose(s_a, score_blind(enc_blind(obs), zs, K), rtol=1e-5, atol=1e-6)

    batch = _goal_batch()
    for t in range(20):
        state, info = STEP(state, batch, jax.random.PRNGKey(t))
    assert np.isfinite(float(info["model_loss"]))
    assert np.abs(state.model["reward"]["params"]["head_0"]["dense_in"]["kernel"][-G:]).max() > 0
    assert np.abs(state.model["critic"]["params"]["head_1"]["dense_in"]["kernel"][-G:]).max() > 0
    s_a, s_b = scores(state)
    assert np.abs(s_a - s_b).max() > 1e-3
