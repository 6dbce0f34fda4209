"""SAC's critic against closed-form fixed points, on synthetic batches (no env).

Every batch is drawn from a tiny "class" MDP: an observation is one-hot(c) of three classes
plus a noise dim, the skill z is uniform, and the next observation is of the same class
(fresh noise), so a class's value is a closed form: with a constant reward r per skill,
Q_c = r / (1 - g_c) (g_c = gamma per skill, or gamma**d_c with the class's duration d_c),
and Q = r on a terminal bandit. The actor is held at the prior (pi == p, KL = 0) so the
critic's fixed point is exactly that closed form, apart from one test that holds pi at a
known distance from p to check the KL term's place in the target. Each test names in its
docstring the broken update it catches; each was checked to fail against that break.
"""
import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcsl_jax.agents import sac
from dcsl_jax.agents.skill_env import SkillTransition
from dcsl_jax.nets import GaussianHead

CLASSES, Z, B = 3, 2, 64
D = CLASSES + 1                                   # one-hot class + one noise dim
DURATIONS = jnp.array([1.0, 2.0, 4.0])            # class c's skills run DURATIONS[c] steps
SCFG = sac.SACConfig(batch_size=B, critic_hidden=16, critic_layers=3, policy_hidden=16,
                     policy_layers=3, lr=1e-2, tau=0.05, gamma=0.8)
PRIOR = GaussianHead(SCFG.policy_hidden, SCFG.policy_layers, Z, SCFG.log_std_min,
                     SCFG.log_std_max).init(jax.random.PRNGKey(0), jnp.zeros((1, D)))["params"]
PRIOR_FN = sac.make_prior_fn(SCFG, PRIOR)
REL = 0.05                                        # the 5 % of the brief


def class_batch(key, reward=1.0, terminal=0.0, n=B):
    """A batch of the class MDP (module docstring): a constant `reward` and `terminal`."""
    k_c, k_n, k_z, k_n2 = jax.random.split(key, 4)
    c = jax.random.randint(k_c, (n,), 0, CLASSES)
    hot = jax.nn.one_hot(c, CLASSES)
    return SkillTransition(
        obs=jnp.concatenate([hot, jax.random.normal(k_n, (n, 1))], -1),
        z=jax.random.uniform(k_z, (n, Z), minval=-1, maxval=1),
        reward=jnp.full((n,), reward), terminal=jnp.full((n,), terminal),
        next_obs=jnp.concatenate([hot, jax.random.normal(k_n2, (n, 1))], -1),
        duration=DURATIONS[c])


def train_critic(scfg, steps, state=None, prior_fn=PRIOR_FN, **batch_kw):
    """`steps` full sac.update calls on fresh class batches, the actor reset to its start
    after each (so pi stays where it began) -> (state, per-step metrics)."""
    state = sac.init_sac(jax.random.PRNGKey(1), scfg, PRIOR, D, Z) if state is None else state
    pi0 = state.policy_params

    def step(st, key):
        k_batch, k_update = jax.random.split(key)
        st, metrics = sac.update(scfg, st, class_batch(k_batch, **batch_kw), prior_fn, k_update)
        return st.replace(policy_params=pi0), metrics
    keys = jax.random.split(jax.random.PRNGKey(2), steps)
    return jax.jit(lambda s: jax.lax.scan(step, s, keys))(state)


def q_by_class(scfg, state):
    """[2, n] Q of both critics on a fresh probe batch, split by class (a list of 3)."""
    probe = class_batch(jax.random.PRNGKey(3), n=256)
    q = np.asarray(sac.q_values(scfg, state.q_params, probe.obs, probe.z))
    c = np.argmax(np.asarray(probe.obs[:, :CLASSES]), -1)
    return [q[:, c == k] for k in range(CLASSES)]


def assert_q_near(scfg, state, want):
    """Every probe Q of class c (both critics) within REL of want[c]."""
    for c, (q, w) in enumerate(zip(q_by_class(scfg, state), want)):
        err = np.max(np.abs(q - w)) / abs(w)
        assert err < REL, f"class {c}: Q in [{q.min():.3f}, {q.max():.3f}], want {w:.3f}"


def set_last_layer(params, layers, bias):
    """The net's output layer zeroed and its bias set: it outputs `bias` for every input
    (params of GaussianHead ("mlp") or of one QNetwork)."""
    params = jax.tree.map(lambda x: x, params)
    holder = params["mlp"] if "mlp" in params else params
    last = f"dense_{layers - 1}"
    holder[last] = {"kernel": jnp.zeros_like(holder[last]["kernel"]),
                    "bias": jnp.broadcast_to(jnp.asarray(bias, jnp.float32),
                                             holder[last]["bias"].shape)}
    return params


# --- fixed points ------------------------------------------------------------------------

def test_per_skill_discount_converges_to_r_over_one_minus_gamma():
    """Constant reward r, gamma once per skill: Q -> r / (1 - gamma) in every class, whatever
    the skill's duration. Catches: a per_skill target discounted by gamma**duration (the
    classes of duration 2 and 4 would go to r / (1 - gamma**d)); a target without gamma or
    with gamma**2; a reward left out of / counted twice in the target; the online critics
    in the target in place of the target critics would still converge (not caught here:
    test_sac.py's test_critic_target_by_hand)."""
    r = 1.5
    state, metrics = train_critic(SCFG, 800, reward=r)
    assert_q_near(SCFG, state, [r / (1 - SCFG.gamma)] * CLASSES)
    # the health readings agree: |Q| at the fixed point, a small TD error
    assert float(metrics["q_abs_max"][-1]) == pytest.approx(r / (1 - SCFG.gamma), rel=REL)
    assert float(metrics["td_rel"][-1]) < 1e-2


def test_duration_discount_converges_to_r_over_one_minus_gamma_to_the_d():
    """discount="duration": a skill of d steps is discounted by gamma**d, so class c's
    Q -> r / (1 - gamma**d_c) (d = 1, 2, 4: 5.0, 2.78, 1.69 at gamma 0.8). Catches: gamma
    in place of gamma**d (every class at 5.0); gamma**(d - 1) or gamma**(d + 1); the
    duration of the wrong row (a class's Q mixed with the others')."""
    scfg = dataclasses.replace(SCFG, discount="duration")
    r = 1.0
    state, _ = train_critic(scfg, 800, reward=r)
    assert_q_near(scfg, state, [r / (1 - scfg.gamma ** float(d)) for d in DURATIONS])


def test_terminal_bandit_converges_to_r():
    """terminal = 1 on every row: no bootstrap, Q -> r (here 2.0; bootstrapping at gamma 0.8
    would give 10). Catches: a target without (1 - terminal); (1 - terminal) applied to the
    reward as well (Q -> 0); terminal read as 'continue' (1 + terminal)."""
    r = 2.0
    state, _ = train_critic(SCFG, 600, reward=r, terminal=1.0)
    assert_q_near(SCFG, state, [r] * CLASSES)


def test_kl_term_enters_the_target_times_alpha_and_gamma():
    """pi held at a fixed Gaussian, p another, so KL(pi || p) = k on every s' (prior_divergence,
    mean over z), with fixed alpha: y = r + gamma (Q' - alpha k), so
    Q -> (r - gamma alpha k) / (1 - gamma). Catches: the KL term's sign flipped or left
    out; alpha missing; the term not discounted (r - alpha k); the KL summed over z where
    kl_reduction is "mean"."""
    alpha = 0.5
    scfg = dataclasses.replace(SCFG, fixed_alpha=alpha)
    m0, l0, m1, l1 = 0.4, -0.7, -0.1, 0.2       # pi's and p's pre-tanh mean, log_std per dim
    state = sac.init_sac(jax.random.PRNGKey(1), scfg, PRIOR, D, Z)
    state = state.replace(policy_params=set_last_layer(state.policy_params,
                                                       scfg.policy_layers, [m0] * Z + [l0] * Z))
    prior_fn = lambda obs: (jnp.full(obs.shape[:-1] + (Z,), m1),
                            jnp.full(obs.shape[:-1] + (Z,), l1))
    k = l1 - l0 + (np.exp(2 * l0) + (m0 - m1) ** 2) / (2 * np.exp(2 * l1)) - 0.5   # per dim
    r = 1.0
    state, metrics = train_critic(scfg, 800, state=state, prior_fn=prior_fn, reward=r)
    assert float(metrics["prior_divergence"][-1]) == pytest.approx(k, rel=1e-4)
    want = (r - scfg.gamma * alpha * k) / (1 - scfg.gamma)
    assert_q_near(scfg, state, [want] * CLASSES)


# --- bounds ------------------------------------------------------------------------------

def test_clipped_target_stays_in_q_bounds_from_a_critic_far_outside():
    """clip_q_target with q_bounds: every target y of every update lies in q_bounds though
    the critics (online and target) start at +1000 or -1000, far outside, and also where
    the reward itself leaves the range the bounds were made for (+-4 against [-1, 1]: y is
    clipped, not only Q'); the same starts unclipped give targets far outside (so the
    check can fail). The bounds are value_bounds of rewards in [-1, 1] per one-step skill
    (hi = 1 / (1 - gamma) = 5, the fixed point of reward 1, which the clipped critic
    still reaches). Catches: the clip skipped; clipping to the wrong interval; the clip
    applied to the bootstrapped value Q' - alpha KL only, not to y (r + gamma * hi > hi
    for r = 4)."""
    scfg = dataclasses.replace(SCFG, fixed_alpha=0.01, clip_q_target=True)
    bounds = sac.value_bounds(scfg, (-1.0, 1.0), max_skill_steps=1)
    assert bounds[1] == pytest.approx(1 / (1 - scfg.gamma))
    scfg = dataclasses.replace(scfg, q_bounds=bounds)
    lo, hi = bounds
    fresh = sac.init_sac(jax.random.PRNGKey(1), scfg, PRIOR, D, Z)
    far = lambda v: jax.vmap(lambda p: set_last_layer(p, scfg.critic_layers, v))(
        fresh.q_params)

    @functools.partial(jax.jit, static_argnums=(0, 3))
    def targets(scfg, state, reward, steps):
        """Each update's y [steps, B], recomputed exactly as update draws it."""
        def step(st, key):
            k_batch, k_update = jax.random.split(key)
            batch = class_batch(k_batch, reward=reward)
            y = sac.critic_target(scfg, st, batch, PRIOR_FN, jax.random.split(k_update)[1])
            st, metrics = sac.update(scfg, st, batch, PRIOR_FN, k_update)
            return st.replace(policy_params=fresh.policy_params), (y, metrics["q_target"])
        return jax.lax.scan(step, state, jax.random.split(jax.random.PRNGKey(2), steps))

    unclipped = dataclasses.replace(scfg, clip_q_target=False)
    for v, r in ((1000.0, 1.0), (-1000.0, 1.0), (1000.0, 4.0), (-1000.0, -4.0)):
        start = fresh.replace(q_params=far(v), target_q_params=far(v))
        _, (y, q_target) = targets(scfg, start, r, 200)
        np.testing.assert_allclose(q_target, jnp.mean(y, -1), rtol=1e-5)   # update's own y
        assert float(jnp.min(y)) >= lo and float(jnp.max(y)) <= hi, (v, r, jnp.min(y),
                                                                     jnp.max(y))
        _, (y_free, _) = targets(unclipped, start, r, 3)
        assert float(jnp.max(jnp.abs(y_free))) > 10 * max(abs(lo), abs(hi))
    # clipping does not bias a critic whose exact value is at the bound: Q -> hi
    state, _ = train_critic(scfg, 800, reward=1.0)
    assert_q_near(scfg, state, [hi] * CLASSES)
    with pytest.raises(ValueError, match="q_bounds"):
        sac.critic_target(dataclasses.replace(scfg, q_bounds=None), fresh,
                          class_batch(jax.random.PRNGKey(0)), PRIOR_FN, jax.random.PRNGKey(0))


def test_alpha_never_exceeds_alpha_max_over_a_run():
    """alpha_max (SACConfig's ceiling on the temperature): with pi far from p and a target
    KL it cannot reach soon, the controller pushes alpha up at every step; over 200 full
    updates (actor free) alpha -- the losses' value and exp(log_alpha) -- never exceeds
    alpha_max, and it does reach it; without the ceiling the same run goes far past it;
    alpha_min floors it from below. Catches: the clip of log_alpha missing, applied
    before the Adam step, or applied only to the value the losses read (wind-up)."""
    ceiling, floor = 2.0, 0.5
    scfg = dataclasses.replace(SCFG, alpha_max=ceiling, alpha_min=floor, alpha_lr=0.05,
                               target_kl=1e-3, init_alpha=1.0)
    start = sac.init_sac(jax.random.PRNGKey(1), scfg, PRIOR, D, Z)
    far_pi = jax.tree.map(lambda x: x, start.policy_params)
    last = far_pi["mlp"][f"dense_{scfg.policy_layers - 1}"]
    last["bias"] = last["bias"].at[:Z].add(2.0)                 # pi's mean 2 away from p's
    start = start.replace(policy_params=far_pi)

    def run(scfg):
        def step(st, key):
            k_batch, k_update = jax.random.split(key)
            st, metrics = sac.update(scfg, st, class_batch(k_batch), PRIOR_FN, k_update)
            return st, (metrics["alpha"], jnp.exp(st.log_alpha), metrics["prior_divergence"])
        keys = jax.random.split(jax.random.PRNGKey(2), 200)
        return jax.jit(lambda s: jax.lax.scan(step, s, keys))(start)[1]

    alpha, alpha_state, kl = map(np.asarray, run(scfg))
    assert kl[0] > 1.0                                            # pushed up at the start
    tol = 1e-6 * ceiling
    assert alpha.max() <= ceiling + tol and alpha_state.max() <= ceiling + tol
    assert alpha.max() >= ceiling - tol                           # the ceiling was hit
    assert alpha.min() >= floor - 1e-6
    free, _, _ = map(np.asarray, run(dataclasses.replace(scfg, alpha_max=None)))
    assert free.max() > 1.25 * ceiling                           # (3.08 here)
