"""SkiMo's losses in DCSL's latent space: the model's, the actor's, the distillation's.

The paper (appendix "Downstream RL", model-based part) trains, on sequences of executed
skills, lambda_L ||T(h_t, z_t) - h_{t+H}||^2 + lambda_R ||r_t - R(h_t, z_t)||^2 +
lambda_V ||Q(h_t, z_t) - Q_target||^2 with h = E(s), and points to SkiMo for the rest.
`model_loss` and `actor_loss` give the losses and where we part from SkiMo's code;
`distill_loss` is train.distill's, which stands in for SkiMo's pretrained pi (why:
docs/agents.md).
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from dcsl_jax.agents.skill_model.networks import (SkillModelConfig, actor_dist, dynamics,
                                                  encode, no_goal, q_values, reward,
                                                  sample_skill)
from dcsl_jax.nets import kl_tanh_gaussians


def _mask(batch):
    return batch.get("mask", jnp.ones_like(batch["reward"]))


def _goal(batch):
    """batch["goal"] [B, K+1, G], or a zero-width goal where the batch has none."""
    return batch["goal"] if "goal" in batch else no_goal(batch["obs"])


def model_loss(mcfg: SkillModelConfig, ecfg, model, target, actor, batch, rng):
    """SkiMo's model loss on rows of K consecutive skill transitions s_0 .. s_K.

      h_0 = E(s_0); h_{k+1} = T(h_k, z_k)          latent rollout (SkiMo / TD-MPC)
      consistency_k = mean_d (T(h_k, z_k) - sg(E_bar(s_{k+1})))^2    (mean over dims)
      y_k = r_k + gamma_k (1 - terminal_k) min_i Q_bar_i(h^q_{k+1}, z'),  z' ~ pi(.|h^q_{k+1})
      loss = 1/K sum_k m_k { 2 rho^k consistency_k
                             + 0.5 * 0.5 [rho^k (R(h_k, z_k) - r_k)^2 + (R(E(s_k), z_k) - r_k)^2]
                             + 0.1 [rho^k sum_i (Q_i(h_k, z_k) - y_k)^2
                                    + sum_i (Q_i(E(s_k), z_k) - y_k)^2] }

    averaged over the batch. As in SkiMo's `_update_network` (skimo_agent.py):
      - the extra, un-rho-weighted reward and value terms on the ENCODED real state E(s_k)
        (SkiMo's "Additional reward/value prediction loss"; `real_state_losses` switch);
      - the reward term carries a further 0.5 (SkiMo: `scalars.hl_reward * reward_loss * 0.5`);
      - squared errors summed over the twin Q heads, consistency averaged over latent dims;
      - per-row clamps at 1e5 and the 1/K gradient scale (SkiMo's `register_hook(1/n_skill)`);
      - the Q target's latent h^q_{k+1} is the ONLINE encoder's sg(E(s_{k+1})) fed to the
        EMA model's Q heads (SkiMo: `z_next_q = hl_feat[t + 1]` into `model_target.critic`);
        `q_target_latent="target"` uses E_bar(s_{k+1}) instead;
      - the target model is an EMA copy of the whole model (E, T, R, Q), blended every
        `target_ema_every` updates with target <- tau target + (1 - tau) online, tau =
        `target_ema_tau` (`train.update`).
    m_k is an optional mask (rows running past an episode end); SkiMo's sampler has none.
    gamma_k = gamma per skill (SkiMo; `discount="per_skill"`) or gamma ** duration_k
    (`discount="duration"`, for DCSL's variable-length skills).

    R and Q read the goal g_k of s_k (the same along a row within an episode).

    batch: obs [B, K+1, D] (s_k = where skill k-1 ended), z [B, K, Z], reward [B, K],
    terminal [B, K], duration [B, K], optional mask [B, K], optional goal [B, K+1, G].
    Returns (loss, metrics).
    """
    obs, zs, rew = batch["obs"], batch["z"], batch["reward"]
    num_skills = zs.shape[1]
    mask, goal = _mask(batch), _goal(batch)
    h_real = encode(ecfg, model, obs)                                   # [B, K+1, H]
    h_bar = jax.lax.stop_gradient(encode(ecfg, target, obs))
    h_q = jax.lax.stop_gradient(h_real) if mcfg.q_target_latent == "online" else h_bar
    mean, log_std = actor_dist(mcfg, actor, h_q[:, 1:])
    z_next = jax.lax.stop_gradient(sample_skill(mean, log_std, rng))
    q_next = q_values(mcfg, target, h_q[:, 1:], z_next, goal[:, 1:]).min(0)   # [B, K]
    disc = (mcfg.gamma if mcfg.discount == "per_skill"
            else mcfg.gamma ** batch["duration"].astype(jnp.float32))
    y = jax.lax.stop_gradient(rew + (1.0 - batch["terminal"]) * disc * q_next)

    def step(h, inputs):
        z, h_target, g = inputs
        h_next = dynamics(ecfg, model, h, z)
        return h_next, (jnp.mean((h_next - h_target) ** 2, -1),
                        reward(mcfg, model, h, z, g), q_values(mcfg, model, h, z, g))

    t_major = lambda x: jnp.swapaxes(x, 0, 1)
    _, (cons, r_roll, q_roll) = jax.lax.scan(
        step, h_real[:, 0], (t_major(zs), t_major(h_bar[:, 1:]), t_major(goal[:, :-1])))
    cons, r_roll, q_roll = t_major(cons), t_major(r_roll), jnp.moveaxis(q_roll, 0, 2)
    rho = mcfg.rho ** jnp.arange(num_skills)                             # [K]
    r_err = rho * (r_roll - rew) ** 2                                    # [B, K]
    v_err = rho * jnp.sum((q_roll - y) ** 2, 0)                          # q_roll [ens, B, K]
    if mcfg.real_state_losses:
        r_err += (reward(mcfg, model, h_real[:, :-1], zs, goal[:, :-1]) - rew) ** 2
        v_err += jnp.sum((q_values(mcfg, model, h_real[:, :-1], zs, goal[:, :-1]) - y) ** 2, 0)
    clamp = lambda x: jnp.minimum(jnp.sum(mask * x, 1), mcfg.loss_clamp)  # per row
    c_loss, r_loss, v_loss = clamp(rho * cons), clamp(r_err), clamp(v_err)
    total = (mcfg.consistency_coef * c_loss + mcfg.reward_coef * 0.5 * r_loss
             + mcfg.value_coef * v_loss)
    loss = jnp.mean(total) / num_skills
    metrics = {"model_loss": loss, "consistency_loss": jnp.mean(c_loss),
               "reward_loss": jnp.mean(r_loss), "value_loss": jnp.mean(v_loss),
               "q_target": jnp.mean(y), "q_pred": jnp.mean(q_roll)}
    return loss, metrics


def actor_loss(mcfg: SkillModelConfig, ecfg, model, actor, log_alpha, batch,
               prior_fn: Callable, rng):
    """pi's RL loss. On the encoded real states h_k = sg(E(s_k)), k < K:

      1/K sum_k m_k rho^k [ -min_i Q_i(h_k, z_k) + alpha KL(pi(.|h_k) || p(.|s_k)) ],

    z_k ~ pi(.|h_k) reparametrised, KL clamped to +-max_divergence (SkiMo, 100), and alpha
    tuned as SkiMo / SPiRL (`train.update`). SkiMo's code writes the Q term at h_0 for every k
    (its rollout variable is never advanced in the actor loop); we use every h_k. The KL
    is DCSL's closed form for tanh-Gaussians, with the prior evaluated on the real state
    s_k of the same row: DCSL's p(z|s) reads s, not h, so unlike SkiMo's it cannot be
    copied into pi(z|h) (`train.distill` makes pi match it instead).

    prior_fn(obs [..., D]) -> pre-tanh (mean, log_std) of DCSL's p(z|s). Returns
    (loss, (kl_mean, metrics)); kl_mean = masked mean KL(pi || p) for the alpha loss.
    """
    obs, num_skills = batch["obs"][:, :-1], batch["z"].shape[1]
    mask, goal = _mask(batch), _goal(batch)[:, :-1]
    h = jax.lax.stop_gradient(encode(ecfg, model, obs))                 # [B, K, H]
    mean, log_std = actor_dist(mcfg, actor, h)
    z = sample_skill(mean, log_std, rng)
    q = q_values(mcfg, jax.lax.stop_gradient(model), h, z, goal).min(0)
    p_mean, p_log_std = jax.tree.map(jax.lax.stop_gradient, prior_fn(obs))
    lim = mcfg.max_divergence
    kl = jnp.clip(kl_tanh_gaussians(mean, log_std, p_mean, p_log_std), -lim, lim)
    alpha = (jnp.exp(jax.lax.stop_gradient(log_alpha)) if mcfg.fixed_alpha is None
             else mcfg.fixed_alpha)
    rho = mcfg.rho ** jnp.arange(num_skills)
    prior_term = alpha * kl if mcfg.use_prior else 0.0
    loss = jnp.mean(jnp.sum(mask * rho * (-q + prior_term), 1)) / num_skills
    kl_mean = jnp.sum(mask * kl) / jnp.maximum(jnp.sum(mask), 1.0)
    return loss, (kl_mean, {"actor_loss": loss, "prior_kl": kl_mean, "actor_q": jnp.mean(q),
                            "alpha": jnp.asarray(alpha)})


def distill_loss(mcfg: SkillModelConfig, ecfg, model, actor, batch, prior_fn: Callable):
    """KL(p(.|s_k) || pi(.|sg E(s_k))), masked, summed over the K skills / K, batch mean:
    SkiMo's own pretraining loss for its policy, KL(q || pi), with DCSL's prior as q."""
    obs, num_skills = batch["obs"][:, :-1], batch["z"].shape[1]
    h = jax.lax.stop_gradient(encode(ecfg, model, obs))
    mean, log_std = actor_dist(mcfg, actor, h)
    p_mean, p_log_std = jax.tree.map(jax.lax.stop_gradient, prior_fn(obs))
    lim = mcfg.max_divergence
    kl = jnp.clip(kl_tanh_gaussians(p_mean, p_log_std, mean, log_std), -lim, lim)
    return jnp.mean(jnp.sum(_mask(batch) * kl, 1)) / num_skills
