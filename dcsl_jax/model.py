"""The DCSL skill model: q, pi, p, phi, psi, E, O, T as one Flax module tree.

Names follow the paper (section 4.1, appendix C.1):
  skill_encoder    q(z | key states)          LSTM over the K key states, then a 4-layer
                                              MLP Gaussian head (or a 4-layer MLP on the
                                              concatenated key states: cfg.skill_encoder)
  skill_decoder    pi(a | s, z)               4-layer MLP, hidden 256, ELU; Gaussian
  skill_prior      p(z | s_t)                 4-layer MLP Gaussian head (pre-tanh)
  skill_state_rep  phi(s, z) -> R^16          2-layer MLP, hidden 128, ReLU
  state_rep        psi(s') -> R^16            2-layer MLP, hidden 128, ReLU
  state_encoder    E(s) -> R^128              "an LSTM with hidden 128" on ONE state: one
                                              LSTM cell step from a zero carry (or an MLP)
  obs_decoder      O(h) -> s                  4-layer MLP
  target_predictor T(h, z) -> h'              4-layer MLP

The paper calls the skill encoder both "LSTM-based" (sec. 4.1) and "a 4-layer MLP"
(appendix); the default is the LSTM followed by the appendix's MLP as the Gaussian head.
Skills are tanh-squashed Gaussians; every head returns the pre-tanh (mean, log_std).
"""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from dcsl_jax.nets import MLP, GaussianHead, LSTMEncoder


class DCSLModel(nn.Module):
    cfg: object  # dcsl_jax.config.Config (static, hashable)

    def setup(self):
        c = self.cfg
        head = dict(hidden=c.hidden, layers=c.mlp_layers, log_std_min=c.log_std_min,
                    log_std_max=c.log_std_max)
        if c.skill_encoder == "lstm":
            self.key_state_lstm = LSTMEncoder(c.hidden)
        self.skill_encoder_head = GaussianHead(out=c.skill_dim, **head)
        self.skill_decoder_head = GaussianHead(out=c.action_dim, **head)
        self.skill_prior_head = GaussianHead(out=c.skill_dim, **head)
        self.skill_state_rep_mlp = MLP(c.rep_hidden, c.rep_layers, c.rep_dim, "relu")
        self.state_rep_mlp = MLP(c.rep_hidden, c.rep_layers, c.rep_dim, "relu")
        if c.state_encoder == "lstm_cell":
            self.state_encoder_cell = nn.OptimizedLSTMCell(c.state_latent)
        else:
            self.state_encoder_mlp = MLP(c.hidden, c.mlp_layers, c.state_latent, "elu")
        self.obs_decoder_mlp = MLP(c.hidden, c.mlp_layers, c.obs_dim, "elu")
        self.target_predictor_mlp = MLP(c.hidden, c.mlp_layers, c.state_latent, "elu")

    # q(z | s_t, s_{t+a}, s_{t+b}, s_{t+H-1}): key_states [..., K, D]
    def skill_encoder(self, key_states):
        if self.cfg.skill_encoder == "lstm":
            features = self.key_state_lstm(key_states)
        else:
            features = key_states.reshape(key_states.shape[:-2] + (-1,))
        return self.skill_encoder_head(features)

    def skill_decoder(self, obs, z):
        return self.skill_decoder_head(jnp.concatenate([obs, z], -1))

    def skill_prior(self, obs):
        return self.skill_prior_head(obs)

    def skill_state_rep(self, obs, z):
        return self.skill_state_rep_mlp(jnp.concatenate([obs, z], -1))

    def state_rep(self, obs):
        return self.state_rep_mlp(obs)

    def state_encoder(self, obs):
        if self.cfg.state_encoder == "lstm_cell":
            zeros = jnp.zeros(obs.shape[:-1] + (self.cfg.state_latent,), obs.dtype)
            (_, h), _ = self.state_encoder_cell((zeros, zeros), obs)
            return h
        return self.state_encoder_mlp(obs)

    def obs_decoder(self, latent):
        return self.obs_decoder_mlp(latent)

    def target_predictor(self, latent, z):
        return self.target_predictor_mlp(jnp.concatenate([latent, z], -1))

    def similarity(self, obs, z, next_obs):
        """f(s, z, s') = <phi(s, z), psi(s')>, broadcasting over leading axes."""
        return jnp.sum(self.skill_state_rep(obs, z) * self.state_rep(next_obs), -1)

    def __call__(self, key_states, obs, z):
        """Touches every sub-network once (used only by init)."""
        h = self.state_encoder(obs)
        return (self.skill_encoder(key_states), self.skill_decoder(obs, z),
                self.skill_prior(obs), self.similarity(obs, z, obs),
                self.obs_decoder(h), self.target_predictor(h, z))


def init_params(rng: jax.Array, cfg) -> dict:
    model = DCSLModel(cfg)
    key_states = jnp.zeros((1, cfg.num_key_states, cfg.obs_dim))
    obs = jnp.zeros((1, cfg.obs_dim))
    z = jnp.zeros((1, cfg.skill_dim))
    return model.init(rng, key_states, obs, z)


def apply(cfg, params, method: str, *args):
    """`apply(cfg, params, "similarity", s, z, s2)`: one sub-network of the model."""
    return DCSLModel(cfg).apply(params, *args, method=getattr(DCSLModel, method))


def predicted_target_state(cfg, params, obs, z):
    """O(T(E(s), z)): the skill's predicted target state, for skill execution downstream."""
    h = apply(cfg, params, "state_encoder", obs)
    return apply(cfg, params, "obs_decoder", apply(cfg, params, "target_predictor", h, z))
