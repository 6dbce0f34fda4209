"""Optimistic exploration for skill-level SAC (OAC: Ciosek et al. 2019, "Better Exploration
with Optimistic Actor-Critic").

A training rollout's skill is drawn from pi's pre-tanh Gaussian with its mean moved along
the gradient of an upper bound of Q, Q_UB = mean(Q1, Q2) + beta * |Q1 - Q2| / 2, by the
step whose KL to pi's own Gaussian is exactly delta:

    mu_E = mu + sqrt(2 delta) * Sigma g / sqrt(g' Sigma g),   g = dQ_UB/du at u = mu,

with Sigma = diag(sigma^2). The update and the greedy evaluation are untouched: only the
data the critic learns from differs. `SACConfig.explore_beta` (beta; None = off, pi's
own samples) and `explore_shift_kl` (delta). Why it is here, and what it was tried on:
docs/results.md ("Why LayerNorm stops the mazes").
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from dcsl_jax.agents import sac


def upper_bound(scfg: sac.SACConfig, q_params, obs, z):
    """[B] Q_UB: the twin critics' mean plus beta times half their disagreement."""
    q = sac.q_values(scfg, q_params, obs, z)
    return q.mean(axis=0) + scfg.explore_beta * jnp.abs(q[0] - q[1]) / 2


def shifted_mean(scfg: sac.SACConfig, q_params, obs, mean, log_std):
    """The exploration mean mu_E (pre-tanh), gradient stopped; mu where Q_UB is flat."""
    grad = jax.grad(lambda u: upper_bound(scfg, q_params, obs, jnp.tanh(u)).sum())(mean)
    var = jnp.exp(2.0 * log_std)
    norm = jnp.sqrt(jnp.sum(var * grad * grad, axis=-1, keepdims=True))
    shift = jnp.sqrt(2.0 * scfg.explore_shift_kl) * var * grad / jnp.maximum(norm, 1e-12)
    return jax.lax.stop_gradient(mean + jnp.where(norm > 0, shift, 0.0))


def optimistic_skill(scfg: sac.SACConfig, policy_params, q_params, obs, rng):
    """z = tanh(u), u ~ N(mu_E, Sigma): pi's spread around the shifted mean."""
    mean, log_std = sac.policy_dist(scfg, policy_params, obs)
    mu = shifted_mean(scfg, q_params, obs, mean, log_std)
    return jnp.tanh(mu + jnp.exp(log_std) * jax.random.normal(rng, mean.shape, mean.dtype))


__all__ = ["upper_bound", "shifted_mean", "optimistic_skill"]
