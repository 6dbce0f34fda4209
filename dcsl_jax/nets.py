"""Flax building blocks: MLP, LSTM sequence encoder, diagonal-Gaussian heads, KL terms.

"n-layer MLP with hidden h" (appendix C.1) is read as n Dense layers: n-1 hidden layers
of width h with the activation, then a linear output layer.
"""
from __future__ import annotations

from typing import Callable

import distrax
import flax.linen as nn
import jax
import jax.numpy as jnp

ACTIVATIONS: dict[str, Callable] = {"elu": nn.elu, "relu": nn.relu, "tanh": jnp.tanh}


class MLP(nn.Module):
    hidden: int
    layers: int
    out: int
    activation: str = "elu"

    @nn.compact
    def __call__(self, x):
        act = ACTIVATIONS[self.activation]
        for i in range(self.layers - 1):
            x = act(nn.Dense(self.hidden, name=f"dense_{i}")(x))
        return nn.Dense(self.out, name=f"dense_{self.layers - 1}")(x)


class LSTMEncoder(nn.Module):
    """Runs an LSTM over a short sequence [..., T, D] and returns the last hidden state."""
    hidden: int

    @nn.compact
    def __call__(self, seq):
        cell = nn.OptimizedLSTMCell(self.hidden, name="cell")
        batch_shape = seq.shape[:-2]
        carry = cell.initialize_carry(jax.random.PRNGKey(0), batch_shape + (seq.shape[-1],))
        for t in range(seq.shape[-2]):          # K is 4 (or 10): unrolled, no scan overhead
            carry, _ = cell(carry, seq[..., t, :])
        return carry[1]


class GaussianHead(nn.Module):
    """MLP -> (mean, log_std) of a diagonal Gaussian, log_std clipped for stability."""
    hidden: int
    layers: int
    out: int
    log_std_min: float
    log_std_max: float

    @nn.compact
    def __call__(self, x):
        y = MLP(self.hidden, self.layers, 2 * self.out, "elu", name="mlp")(x)
        mean, log_std = jnp.split(y, 2, axis=-1)
        return mean, jnp.clip(log_std, self.log_std_min, self.log_std_max)


def normal(mean, log_std) -> distrax.MultivariateNormalDiag:
    return distrax.MultivariateNormalDiag(mean, jnp.exp(log_std))


def kl_tanh_gaussians(mean_p, log_std_p, mean_q, log_std_q) -> jax.Array:
    """KL(tanh N_p || tanh N_q) = KL(N_p || N_q): KL is invariant under the bijection tanh."""
    return normal(mean_p, log_std_p).kl_divergence(normal(mean_q, log_std_q))


def gaussian_log_prob(x, mean, log_std) -> jax.Array:
    """log N(x; mean, diag(exp(log_std)^2)), summed over the last axis."""
    return normal(mean, log_std).log_prob(x)

