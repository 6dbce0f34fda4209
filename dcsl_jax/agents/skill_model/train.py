"""SkiMo's training step in DCSL's latent space: the state, its initialisation, `update`
(model, actor, alpha, EMA target) and `distill` (pi towards DCSL's prior before RL).

Pure: jit with the config and prior_fn closed over; vmappable over seeds.
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from dcsl_jax.agents.skill_model.losses import actor_loss, distill_loss, model_loss
from dcsl_jax.agents.skill_model.networks import SkillModelConfig, init_networks
from dcsl_jax.nets import ema_update


class SkillModelState(struct.PyTreeNode):
    model: dict           # {"latent": E + T params (extraction layout), "reward", "critic"}
    target: dict          # EMA copy of `model`
    actor: dict           # pi(z | h): GaussianHead params
    log_alpha: jax.Array
    model_opt: optax.OptState
    actor_opt: optax.OptState
    alpha_opt: optax.OptState
    step: jax.Array
    extraction_cfg: object = struct.field(pytree_node=False)   # applies E and T


def optimizers(mcfg: SkillModelConfig):
    """(model, actor, alpha) optimisers: Adam, the first two after a global-norm clip."""
    clip = optax.clip_by_global_norm(mcfg.grad_clip)
    return (optax.chain(clip, optax.adam(mcfg.model_lr)),
            optax.chain(clip, optax.adam(mcfg.actor_lr)),
            optax.adam(mcfg.alpha_lr))


def init_skill_model(rng, mcfg: SkillModelConfig, extraction_cfg, extraction_params,
                     obs_dim: int, skill_dim: int, goal_dim: int = 0) -> SkillModelState:
    """The networks of `networks.init_networks` (same arguments), target = a copy of the
    model, log alpha = log init_alpha, fresh optimiser states, step 0."""
    model, actor = init_networks(rng, mcfg, extraction_cfg, extraction_params, obs_dim,
                                 skill_dim, goal_dim)
    log_alpha = jnp.log(jnp.asarray(mcfg.init_alpha, jnp.float32))
    model_tx, actor_tx, alpha_tx = optimizers(mcfg)
    return SkillModelState(model=model, target=jax.tree.map(jnp.array, model), actor=actor,
                           log_alpha=log_alpha, model_opt=model_tx.init(model),
                           actor_opt=actor_tx.init(actor), alpha_opt=alpha_tx.init(log_alpha),
                           step=jnp.zeros((), jnp.int32), extraction_cfg=extraction_cfg)


def distill(mcfg: SkillModelConfig, state: SkillModelState, batch_fn: Callable,
            prior_fn: Callable, rng, steps):
    """pi <- `steps` (traced ok; 0 runs nothing) Adam steps on `distill_loss`, each on
    batch_fn(key); returns (state, last loss).

    SkiMo starts RL with pi = its pretrained prior (skimo_agent.py: the checkpoint's
    "meta_agent" copied into "skill_prior"), so no RL update is spent making pi match the
    prior. DCSL's prior reads s, pi reads h = E(s): this distillation makes pi match it
    instead, before the first RL update (the CEM agent runs it once, at the end of the
    warm-up). Only the actor moves: the model, its target, alpha and `step` are untouched,
    and the RL actor optimiser keeps its initial state (the distillation's Adam is its
    own and discarded, as SkiMo's RL actor optimiser is fresh after pretraining).
    """
    ecfg = state.extraction_cfg
    tx = optimizers(mcfg)[1]
    grad_fn = jax.value_and_grad(lambda a, b: distill_loss(mcfg, ecfg, state.model, a, b,
                                                           prior_fn))

    def body(i, carry):
        actor, opt, _ = carry
        loss, grads = grad_fn(actor, batch_fn(jax.random.fold_in(rng, i)))
        upd, opt = tx.update(grads, opt, actor)
        return optax.apply_updates(actor, upd), opt, loss

    actor, _, loss = jax.lax.fori_loop(0, steps, body,
                                       (state.actor, tx.init(state.actor), jnp.float32(0)))
    return state.replace(actor=actor), loss


def update(mcfg: SkillModelConfig, state: SkillModelState, batch, prior_fn: Callable, rng):
    """One SkiMo update: model step, then actor step (on the new model), alpha, EMA target.

    alpha (unless `fixed_alpha`) follows SkiMo / SPiRL: loss_alpha = alpha (target_kl
    - sg(mean KL)).

    Pure; jit with mcfg and prior_fn closed over (`jax.jit(lambda s, b, k: update(mcfg, s,
    b, prior_fn, k))`), vmappable over seeds. Returns (state, metrics).
    """
    ecfg = state.extraction_cfg
    model_tx, actor_tx, alpha_tx = optimizers(mcfg)
    k_model, k_actor = jax.random.split(rng)
    (_, m_info), grads = jax.value_and_grad(model_loss, argnums=2, has_aux=True)(
        mcfg, ecfg, state.model, state.target, state.actor, batch, k_model)
    upd, model_opt = model_tx.update(grads, state.model_opt, state.model)
    model = optax.apply_updates(state.model, upd)

    (_, (kl_mean, a_info)), a_grads = jax.value_and_grad(actor_loss, argnums=3, has_aux=True)(
        mcfg, ecfg, model, state.actor, state.log_alpha, batch, prior_fn, k_actor)
    upd, actor_opt = actor_tx.update(a_grads, state.actor_opt, state.actor)
    actor = optax.apply_updates(state.actor, upd)

    log_alpha, alpha_opt = state.log_alpha, state.alpha_opt
    if mcfg.fixed_alpha is None:
        alpha_grad = jax.grad(lambda la: jnp.exp(la) * (mcfg.target_kl - kl_mean))(
            state.log_alpha)
        upd, alpha_opt = alpha_tx.update(alpha_grad, state.alpha_opt)
        log_alpha = optax.apply_updates(log_alpha, upd)

    step = state.step + 1
    target = ema_update(state.target, model, mcfg.target_ema_tau,
                        due=step % mcfg.target_ema_every == 0)
    state = state.replace(model=model, target=target, actor=actor, log_alpha=log_alpha,
                          model_opt=model_opt, actor_opt=actor_opt, alpha_opt=alpha_opt,
                          step=step)
    return state, {**m_info, **a_info, "log_alpha": log_alpha}
