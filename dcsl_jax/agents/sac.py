"""SPiRL's skill-prior SAC over DCSL skills (paper sec. 4.3 and appendix "Downstream RL").

The high-level policy pi(z|s) is a tanh-Gaussian over skills, initialised as a copy of the
frozen skill prior p(z|s) and regularised toward it (alpha * KL(pi || p), alpha tuned toward
a target KL, `target_kl`) instead of toward maximum entropy. Every setting the DCSL paper leaves
open is read from clvrai/spirl and named where it is used (SACConfig, the functions below);
the equations and readings in one place: docs/agents.md. Nothing here is jitted: call
`update` inside your own jit / lax.scan with `scfg` and `prior_fn` as Python-level
constants. Everything is pure (keys passed explicitly, no host callbacks), so it vmaps
over a leading seed axis of (state, rng) and of the batch.
"""
from __future__ import annotations

from dataclasses import dataclass

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import optax

from dcsl_jax.agents.skill_env import SkillTransition
from dcsl_jax.nets import GaussianHead, kl_tanh_gaussians


@dataclass(frozen=True)
class SACConfig:
    """SPiRL's values (read there, no code copied). Files are clvrai/spirl's: agent.py =
    spirl/rl/components/agent.py, ac_agent.py and prior_sac_agent.py under spirl/rl/agents/,
    prior_policies.py under spirl/rl/policies/, the configs under spirl/configs/. As there:
    no gradient clipping, no Q-target clipping, no alpha floor, reward scale 1."""
    batch_size: int = 256          # spirl/configs/hrl/{maze,kitchen}/base_conf.py base_agent_params
    lr: float = 3e-4               # actor and critics: ac_agent.py policy_lr / critic_lr
    tau: float = 5e-3              # agent.py target_network_update_factor
    gamma: float = 0.99            # agent.py discount_factor
    discount: str = "per_skill"    # "per_skill": gamma once per skill | "duration": gamma**duration
    target_kl: float = 1.0         # hrl/maze/spirl_cl/conf.py td p=1; hrl/kitchen/spirl/conf.py p=5
    init_alpha: float = 1.0        # ac_agent.py: log_alpha initialised to 0
    alpha_lr: float = 3e-4         # ac_agent.py: the alpha optimiser uses policy_lr
    alpha_loss: str = "spirl"      # "spirl": alpha*(target-KL) (prior_sac_agent.py) | "log_alpha"
    alpha_min: float | None = None     # prior_sac_agent.py alpha_min (None = no floor)
    alpha_max: float | None = None     # ours: a ceiling on alpha (None = none; alpha_value)
    fixed_alpha: float | None = None   # ours: alpha held at this value, never tuned (None:
                                       # tuned toward target_kl); SkiMo's fixed_alpha
    kl_reduction: str = "mean"     # "mean" over skill dims | "sum" = the references' full KL
                                   # (prior_policies.py at 21a8813; see prior_divergence)
    max_divergence: float = 100.0  # prior_policies.py max_divergence_range
    critic_hidden: int = 256       # hrl/{maze,kitchen} hl_critic_params nz_mid
    critic_layers: int = 4         # Dense layers; maze n_layers=2 -> 4, kitchen n_layers=5 -> 7
    critic_activation: str = "leaky_relu"   # spirl/modules/layers.py Block: LeakyReLU(0.2)
    policy_hidden: int = 256       # must equal the prior head's architecture (Config.model.hidden,
    policy_layers: int = 4         #   Config.model.mlp_layers, Config.model.log_std_min/max)
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    adam_b1: float = 0.9           # agent.py adam_beta, betas=(adam_beta, 0.999)
    adam_b2: float = 0.999
    grad_clip: float | None = None     # agent.py gradient_clip (None = off)
    reward_scale: float = 1.0      # ac_agent.py reward_scale: r in the critic's target is
                                   # reward_scale * r (critic_target)
    clip_q_target: bool = False    # ours: y clipped to `q_bounds` (SPiRL's base_conf.py
                                   # clip_q_target clips to +-1/(1-gamma), a bound only for
                                   # rewards in [-1, 1] per skill; ours is the task's)
    # the interval every return lies in (value_bounds): set by the agent from the task's
    # reward range, the skills' max_skill_steps and the temperature's ceiling; None: unknown
    q_bounds: tuple[float, float] | None = None
    critic_norm: str = "none"      # "none": SPiRL's critic | "layer": LayerNorm after every
                                   # hidden Dense (RLPD, Ball et al. 2023)
    critic_head_scale: float = 1.0  # ours: the critic's last Dense initialised at this
                                    # multiple of Xavier-normal (0: zeros, so Q = 0 and
                                    # dQ/dz = 0 at the start; QNetwork)
    explore_beta: float | None = None  # ours: optimistic exploration (agents/optimism.py,
                                       # OAC's beta_UB); None: pi's own samples
    explore_shift_kl: float = 1.0      # its step's KL to pi (OAC's delta; 1 nat is ours:
                                       # OAC's 23.5 moves a 5-dim skill past tanh's range)

    def __post_init__(self):
        if self.discount not in ("per_skill", "duration"):
            raise ValueError("discount must be 'per_skill' or 'duration'")
        if self.alpha_loss not in ("spirl", "log_alpha"):
            raise ValueError("alpha_loss must be 'spirl' or 'log_alpha'")
        if self.kl_reduction not in ("mean", "sum"):
            raise ValueError("kl_reduction must be 'mean' or 'sum'")
        if self.critic_norm not in ("none", "layer"):
            raise ValueError("critic_norm must be 'none' or 'layer'")
        if self.critic_head_scale < 0:
            raise ValueError("critic_head_scale must be >= 0")
        if self.explore_shift_kl <= 0:
            raise ValueError("explore_shift_kl must be > 0")
        for name in ("alpha_min", "alpha_max", "fixed_alpha"):
            if getattr(self, name) is not None and getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0 (or None)")
        if (self.alpha_min is not None and self.alpha_max is not None
                and self.alpha_min > self.alpha_max):
            raise ValueError("alpha_min must be <= alpha_max")


class QNetwork(nn.Module):
    """Q(s, z): SPiRL's MLPCritic (spirl/rl/components/critic.py MLPCritic -> Predictor ->
    spirl/modules/layers.py BaseProcessingNet/Block): an MLP on concat(s, z), hidden 256,
    LeakyReLU(0.2), Xavier-normal weights, zero biases, no normalisation. SPiRL's
    `n_layers` counts the middle layers only (input + n_layers + head Linear layers);
    `layers` counts all Dense layers like nets.MLP: maze n_layers=2 -> 4 (the default),
    kitchen n_layers=5 -> 7. `norm` "layer": LayerNorm between every hidden Dense and its
    activation (RLPD's critic), which bounds what the hidden features can grow to.
    `head_scale`: the last Dense's Xavier-normal kernel times this (0: zeros). Why a
    switch: LayerNorm keeps the hidden features at unit scale, so at the start the
    normalised critic's Q has ~5x the slope in z of SPiRL's, whose features shrink layer
    by layer (docs/results.md, "Why LayerNorm stops the mazes"); before a sparse task's
    first success that slope is all that moves pi off the prior."""
    hidden: int
    layers: int
    activation: str = "leaky_relu"
    norm: str = "none"
    head_scale: float = 1.0

    @nn.compact
    def __call__(self, obs, z):
        act = {"leaky_relu": lambda x: nn.leaky_relu(x, 0.2), "relu": nn.relu,
               "elu": nn.elu}[self.activation]
        x = jnp.concatenate([obs, z], axis=-1)
        dense = lambda n, name: nn.Dense(n, kernel_init=nn.initializers.xavier_normal(),
                                         name=name)
        for i in range(self.layers - 1):
            x = dense(self.hidden, f"dense_{i}")(x)
            if self.norm == "layer":
                x = nn.LayerNorm(name=f"norm_{i}")(x)
            x = act(x)
        xavier = nn.initializers.xavier_normal()
        head_init = lambda key, shape, dtype=jnp.float32: self.head_scale * xavier(key, shape, dtype)
        return nn.Dense(1, kernel_init=head_init, name=f"dense_{self.layers - 1}")(x)[..., 0]


class SACState(flax.struct.PyTreeNode):
    policy_params: dict        # GaussianHead params (same tree as the prior head's)
    q_params: dict             # twin critics: every leaf has a leading axis of 2
    target_q_params: dict
    log_alpha: jax.Array       # f32 scalar
    policy_opt: optax.OptState
    q_opt: optax.OptState
    alpha_opt: optax.OptState
    step: jax.Array            # i32 number of updates done


def _policy_net(scfg: SACConfig, skill_dim: int) -> GaussianHead:
    return GaussianHead(scfg.policy_hidden, scfg.policy_layers, skill_dim,
                        scfg.log_std_min, scfg.log_std_max)


def _q_net(scfg: SACConfig) -> QNetwork:
    return QNetwork(scfg.critic_hidden, scfg.critic_layers, scfg.critic_activation,
                    scfg.critic_norm, scfg.critic_head_scale)


def _adam(scfg: SACConfig, lr: float) -> optax.GradientTransformation:
    adam = optax.adam(lr, b1=scfg.adam_b1, b2=scfg.adam_b2)
    return adam if scfg.grad_clip is None else optax.chain(
        optax.clip_by_global_norm(scfg.grad_clip), adam)


def _skill_dim(scfg: SACConfig, policy_params) -> int:
    return policy_params["mlp"][f"dense_{scfg.policy_layers - 1}"]["bias"].shape[-1] // 2


def init_sac(rng, scfg: SACConfig, prior_head_params, obs_dim: int, skill_dim: int,
             goal_dim: int = 0) -> SACState:
    """pi = a copy of the prior head's params (so pi == p at init); twin critics; targets = critics.

    SPiRL's "PI" = prior-initialised policies (spirl/rl/policies/prior_policies.py
    PriorInitializedPolicy, used by the HL agent in spirl/configs/hrl/{maze,kitchen}/
    spirl*/conf.py), so pi has the prior's architecture. The twins share one optax state,
    which equals two separate Adams because Adam is elementwise.
    `prior_head_params` is `extraction_params["params"]["skill_prior_head"]`.

    `goal_dim` > 0: pi and Q see [s, g] (obs_dim + goal_dim inputs; a task's goal, which
    the prior never saw). pi's first kernel is the prior's with goal_dim ZERO rows below,
    so pi(s, g) == p(s) at initialisation and the goal's weights learn from there."""
    k_pi, k_q = jax.random.split(rng)
    obs, z = jnp.zeros((1, obs_dim)), jnp.zeros((1, skill_dim))
    expected = jax.eval_shape(_policy_net(scfg, skill_dim).init, k_pi, obs)["params"]
    same = jax.tree.structure(expected) == jax.tree.structure(prior_head_params) and all(
        a.shape == b.shape for a, b in zip(jax.tree.leaves(expected),
                                           jax.tree.leaves(prior_head_params)))
    if not same:
        raise ValueError("prior_head_params do not match SACConfig's policy architecture "
                         "(policy_hidden / policy_layers / skill_dim)")
    policy_params = jax.tree.map(lambda x: jnp.array(x, jnp.float32), prior_head_params)
    if goal_dim:
        first = policy_params["mlp"]["dense_0"]
        kernel = jnp.concatenate([first["kernel"],
                                  jnp.zeros((goal_dim,) + first["kernel"].shape[1:])])
        policy_params = {**policy_params, "mlp": {**policy_params["mlp"],
                                                  "dense_0": {**first, "kernel": kernel}}}
    obs = jnp.zeros((1, obs_dim + goal_dim))
    q_params = jax.vmap(lambda k: _q_net(scfg).init(k, obs, z)["params"])(
        jax.random.split(k_q, 2))
    log_alpha = jnp.log(jnp.asarray(scfg.init_alpha if scfg.fixed_alpha is None
                                    else scfg.fixed_alpha, jnp.float32))
    return SACState(
        policy_params=policy_params, q_params=q_params,
        target_q_params=jax.tree.map(jnp.copy, q_params), log_alpha=log_alpha,
        policy_opt=_adam(scfg, scfg.lr).init(policy_params),
        q_opt=_adam(scfg, scfg.lr).init(q_params),
        alpha_opt=_adam(scfg, scfg.alpha_lr).init(log_alpha),
        step=jnp.zeros((), jnp.int32))


def make_prior_fn(scfg: SACConfig, prior_head_params):
    """prior_fn(obs) -> (mean, log_std) of the frozen skill prior (gradient stopped)."""
    frozen = jax.lax.stop_gradient(prior_head_params)
    net = _policy_net(scfg, _skill_dim(scfg, prior_head_params))
    return lambda obs: net.apply({"params": frozen}, obs)


def policy_dist(scfg: SACConfig, policy_params, obs):
    """Pre-tanh (mean, log_std) of pi(z|s)."""
    return _policy_net(scfg, _skill_dim(scfg, policy_params)).apply(
        {"params": policy_params}, obs)


def _sample(mean, log_std, rng):
    """z = tanh(u): DCSL's skills are tanh(.) in (-1, 1) (losses.py), where SPiRL's policy
    outputs 2 * tanh(.) (`max_action_range=2.`); the KL does not depend on that scale."""
    return jnp.tanh(mean + jnp.exp(log_std) * jax.random.normal(rng, mean.shape, mean.dtype))


def sample_skill(scfg: SACConfig, policy_params, obs, rng):
    return _sample(*policy_dist(scfg, policy_params, obs), rng)


def deterministic_skill(scfg: SACConfig, policy_params, obs):
    return jnp.tanh(policy_dist(scfg, policy_params, obs)[0])


def prior_divergence(scfg: SACConfig, mean, log_std, p_mean, p_log_std):
    """KL(pi || p) per row: analytic, reduced over z, clamped.

    Analytic (prior_policies.py `analytic_KL: True`): the KL of two tanh-Gaussians is the
    KL of the pre-tanh Gaussians (tanh is a bijection), nets.kl_tanh_gaussians. The
    reduction over the skill dimensions is a decision: the references take the FULL KL
    (clvrai/spirl spirl/rl/policies/prior_policies.py `_analytic_divergence` sums the
    per-dimension KL `.sum(dim=-1)` since commit 21a8813 and averaged it `.mean(dim=-1)`
    before; its default Monte-Carlo branch uses MultivariateGaussian.log_prob, summed over
    dims, spirl/modules/variational_inference.py; SkiMo's `mc_kl`, skimo_agent.py, is the
    full KL too). `kl_reduction="mean"` (the default) divides it by the skill dim, so
    a target KL is Z times looser than the references' reading of the same
    number; the evidence for keeping it and the paper-task measurement that decides it
    are in docs/agents.md ("The KL's reduction"). Clamped at `max_divergence` = 100
    (prior_policies.py PriorAugmentedPolicy `max_divergence_range`)."""
    kl = kl_tanh_gaussians(mean, log_std, p_mean, p_log_std)        # summed over z
    if scfg.kl_reduction == "mean":
        kl = kl / mean.shape[-1]
    return jnp.minimum(kl, scfg.max_divergence)


def alpha_value(scfg: SACConfig, log_alpha):
    """The temperature the losses use: exp(log_alpha), floored at `alpha_min` (SPiRL's
    clamp); `fixed_alpha` where set.

    The two switches against a runaway temperature are ours, not the references':
    SPiRL's controller raises alpha at Adam's rate for as long as KL(pi || p) stays
    above its target, and where alpha * KL comes to dominate the critic (Q ~ -alpha),
    raising alpha no longer pulls pi back (docs/results.md, "Why SPiRL-SAC collapses").
    `alpha_max` bounds it: log_alpha itself is clipped at log(alpha_max) after each
    temperature step (`update`), so the bound holds no wind-up and alpha comes back down
    at the first step the KL is under its target. `fixed_alpha` takes the controller out
    (as SkiMo's `fixed_alpha`, skill_model/networks.py)."""
    if scfg.fixed_alpha is not None:
        return jnp.asarray(scfg.fixed_alpha, jnp.float32)
    alpha = jnp.exp(log_alpha)
    return alpha if scfg.alpha_min is None else jnp.maximum(alpha, scfg.alpha_min)


def q_values(scfg: SACConfig, q_params, obs, z):
    """[2, B]: both critics."""
    return jax.vmap(lambda p: _q_net(scfg).apply({"params": p}, obs, z))(q_params)


def _prior(prior_fn, obs):
    return jax.tree.map(jax.lax.stop_gradient, prior_fn(obs))


def critic_target(scfg: SACConfig, state: SACState, batch: SkillTransition, prior_fn, rng):
    """y = r + g (1 - terminal) (min_i Q'_i(s', z') - alpha KL(pi(.|s') || p(.|s'))),
    z' ~ pi(.|s'), with the state's alpha; g = gamma once per skill ("per_skill", the
    paper's equation) or gamma**duration. Min over both target critics
    (spirl/rl/agents/prior_sac_agent.py `_compute_next_value`). [B]; no gradient flows
    through it."""
    mean, log_std = policy_dist(scfg, state.policy_params, batch.next_obs)
    z_next = _sample(mean, log_std, rng)
    kl_next = prior_divergence(scfg, mean, log_std, *_prior(prior_fn, batch.next_obs))
    q_next = jnp.min(q_values(scfg, state.target_q_params, batch.next_obs, z_next), axis=0)
    value_next = q_next - alpha_value(scfg, state.log_alpha) * kl_next
    g = (jnp.full_like(batch.duration, scfg.gamma) if scfg.discount == "per_skill"
         else scfg.gamma ** batch.duration)
    y = scfg.reward_scale * batch.reward + g * (1.0 - batch.terminal) * value_next
    if scfg.clip_q_target:
        if scfg.q_bounds is None:
            raise ValueError("clip_q_target needs q_bounds (the SAC agent sets them from "
                             "the task: make_sac_agent)")
        y = jnp.clip(y, *scfg.q_bounds)
    return jax.lax.stop_gradient(y)


def value_bounds(scfg: SACConfig, reward_range, max_skill_steps: int) -> tuple[float, float]:
    """The interval [lo, hi] every soft return lies in, so every exact Q and target does.

    A skill of at most n = `max_skill_steps` low-level steps earns R in [n * r_min,
    n * r_max] (reward_scale applied; r_min is taken <= 0 and r_max >= 0, so a shorter
    skill stays inside); its successor is discounted by g = gamma ("per_skill") or by
    gamma**d >= gamma**n ("duration", where d / (1 - gamma**d) grows with d, so skills of
    the full n steps earn the most). The KL term -alpha * KL(pi || p) of each later skill
    lies in [-alpha_top * max_divergence, 0] with alpha_top the temperature's ceiling
    (fixed_alpha, else alpha_max; unbounded without one: lo = -inf); there is one per
    skill, so under "duration" the most of them come with 1-step skills, discounted by
    gamma each. So
        hi = n * r_max / (1 - g),
        lo = n * r_min / (1 - g) - gamma * alpha_top * max_div / (1 - gamma).
    A truncated episode (the time limit) bootstraps past its end, which the bound allows."""
    r_lo = min(float(reward_range[0]), 0.0) * scfg.reward_scale
    r_hi = max(float(reward_range[1]), 0.0) * scfg.reward_scale
    n = max_skill_steps
    g = scfg.gamma if scfg.discount == "per_skill" else scfg.gamma ** n
    alpha_top = scfg.fixed_alpha if scfg.fixed_alpha is not None else scfg.alpha_max
    hi = n * r_hi / (1.0 - g)
    if alpha_top is None:
        return (-float("inf"), hi)
    g_kl = scfg.gamma     # one KL term per skill: the most of them where skills last 1 step
    return (n * r_lo / (1.0 - g) - g_kl * alpha_top * scfg.max_divergence / (1.0 - g_kl),
            hi)


def update(scfg: SACConfig, state: SACState, batch: SkillTransition, prior_fn, rng):
    """One SPiRL update -> (new state, scalar metrics).

        L_alpha = alpha * (target_kl - sg(KL))  (SPiRL's form; "log_alpha": log_alpha * (...))
                  (no step with `fixed_alpha`; log_alpha clipped at log(alpha_max))
        L_Q     = sum_i 0.5 * mean((Q_i(s, z) - y)^2)            (critic_target's y)
        L_pi    = mean(alpha * KL(pi(.|s) || p(.|s)) - min_i Q_i(s, z~pi))  (z reparameterised)

    Order (spirl/rl/agents/ac_agent.py SACAgent.update): alpha is stepped first, from the
    KL of the current policy on the batch; the NEW alpha then enters both the actor loss
    and the critic target; actor and critics are stepped from the same (pre-update)
    parameters; then the targets move by Polyak averaging. The actor loss takes the min
    over both critics, as the target does (prior_sac_agent.py `_compute_policy_loss`);
    the critic loss is 0.5 * MSE per critic (ac_agent.py).
    """
    k_pi, k_next = jax.random.split(rng)
    p_mean, p_log_std = _prior(prior_fn, batch.obs)

    # --- alpha, from the current policy's KL on the batch ----------------------------
    kl_now = jax.lax.stop_gradient(prior_divergence(
        scfg, *policy_dist(scfg, state.policy_params, batch.obs), p_mean, p_log_std))
    gap = scfg.target_kl - jnp.mean(kl_now)

    def alpha_loss_fn(log_alpha):
        scale = alpha_value(scfg, log_alpha) if scfg.alpha_loss == "spirl" else log_alpha
        return scale * gap

    alpha_loss, alpha_grad = jax.value_and_grad(alpha_loss_fn)(state.log_alpha)
    if scfg.fixed_alpha is None:
        alpha_step, alpha_opt = _adam(scfg, scfg.alpha_lr).update(alpha_grad, state.alpha_opt)
        log_alpha = optax.apply_updates(state.log_alpha, alpha_step)
        if scfg.alpha_max is not None:
            log_alpha = jnp.minimum(log_alpha, jnp.log(jnp.float32(scfg.alpha_max)))
        state = state.replace(log_alpha=log_alpha, alpha_opt=alpha_opt)
    alpha = alpha_value(scfg, state.log_alpha)

    # --- critics and actor, both from the pre-update parameters ----------------------
    y = critic_target(scfg, state, batch, prior_fn, k_next)

    def q_loss_fn(q_params):
        q = q_values(scfg, q_params, batch.obs, batch.z)
        return jnp.sum(0.5 * jnp.mean((q - y) ** 2, axis=-1)), q

    def policy_loss_fn(policy_params):
        mean, log_std = policy_dist(scfg, policy_params, batch.obs)
        kl = prior_divergence(scfg, mean, log_std, p_mean, p_log_std)
        q = jnp.min(q_values(scfg, state.q_params, batch.obs, _sample(mean, log_std, k_pi)),
                    axis=0)
        return jnp.mean(alpha * kl - q), (kl, log_std)

    (q_loss, q), q_grad = jax.value_and_grad(q_loss_fn, has_aux=True)(state.q_params)
    (pi_loss, (kl, log_std)), pi_grad = jax.value_and_grad(
        policy_loss_fn, has_aux=True)(state.policy_params)
    q_step, q_opt = _adam(scfg, scfg.lr).update(q_grad, state.q_opt)
    pi_step, policy_opt = _adam(scfg, scfg.lr).update(pi_grad, state.policy_opt)
    q_params = optax.apply_updates(state.q_params, q_step)
    target_q_params = jax.tree.map(lambda q_, t: scfg.tau * q_ + (1.0 - scfg.tau) * t,
                                   q_params, state.target_q_params)
    new_state = state.replace(
        policy_params=optax.apply_updates(state.policy_params, pi_step),
        q_params=q_params, target_q_params=target_q_params,
        policy_opt=policy_opt, q_opt=q_opt, step=state.step + 1)
    metrics = {"critic_loss": q_loss, "policy_loss": pi_loss, "alpha_loss": alpha_loss,
               "alpha": alpha, "prior_divergence": jnp.mean(kl), "q": jnp.mean(q),
               "q_target": jnp.mean(y), "policy_log_std": jnp.mean(log_std),
               **critic_health(q, y, q_grad, pi_grad)}
    return new_state, metrics


def critic_health(q, y, q_grad, pi_grad) -> dict:
    """The update's health readings (agents/health.py reads them): |Q|'s largest value on
    the batch, the TD error relative to the values' scale (mean (Q - y)^2 over the larger
    of mean Q^2 and mean y^2, both critics: 1 at a critic of zeros, so a fresh critic
    reads <= 1), and the global gradient norms of the critics and the actor."""
    scale = jnp.maximum(jnp.maximum(jnp.mean(q ** 2), jnp.mean(y ** 2)), 1e-8)
    return {"q_abs_max": jnp.max(jnp.abs(q)),
            "td_rel": jnp.mean((q - y) ** 2) / scale,
            "critic_grad_norm": optax.global_norm(q_grad),
            "policy_grad_norm": optax.global_norm(pi_grad)}
