"""The DCSL skill model: q, pi, p, phi, psi, E, O, T as one Flax module tree.

Names follow the paper (section 4.1, appendix C.1); skills are tanh-squashed Gaussians and
every head returns the pre-tanh (mean, log_std). `apply(cfg, params, method, ...)` runs one
sub-network, through the Flax modules or, with a speed switch on (`uses_fast_path`), as pure
functions of the same parameter tree. The architecture readings: docs/extraction.md.
"""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from dcsl_jax import nets
from dcsl_jax.config import ACTION_ENCODERS
from dcsl_jax.nets import MLP, GaussianHead, LSTMEncoder, lstm_cell


class DCSLModel(nn.Module):
    """The sub-networks, in the paper's words (appendix C.1's sizes from cfg):

      skill_encoder    q(z | key states)    LSTM over the K key states, then a 4-layer MLP
                                            Gaussian head (cfg.skill_encoder; the baselines:
                                            q(z | a_0..a_{H-1}, s_0..) or none for BC)
      skill_decoder    pi(a | s, z)         4-layer MLP, hidden 256, ELU; Gaussian (BC: pi(a|s))
      skill_prior      p(z | s_t)           4-layer MLP Gaussian head (pre-tanh)
      skill_state_rep  phi(s, z) -> R^16    2-layer MLP, hidden 128, ReLU
      state_rep        psi(s') -> R^16      2-layer MLP, hidden 128, ReLU
      state_encoder    E(s) -> R^128        one LSTM cell step (cfg.state_encoder)
      obs_decoder      O(h) -> s            4-layer MLP
      target_predictor T(h, z) -> h'        4-layer MLP
    """
    cfg: object  # dcsl_jax.config.Config (static, hashable)

    def setup(self):
        c = self.cfg
        head = dict(hidden=c.hidden, layers=c.mlp_layers, log_std_min=c.log_std_min,
                    log_std_max=c.log_std_max)
        if c.skill_encoder == "lstm":
            self.key_state_lstm = LSTMEncoder(c.hidden)
        elif c.skill_encoder == "actions":
            self.action_lstm = LSTMEncoder(c.hidden)
        if c.skill_encoder != "none":
            self.skill_encoder_head = GaussianHead(out=c.skill_dim, **head)
        self.skill_decoder_head = GaussianHead(out=c.action_dim, **head)
        self.skill_prior_head = GaussianHead(out=c.skill_dim, **head)
        self.skill_state_rep_mlp = MLP(c.rep_hidden, c.rep_layers, c.rep_dim, "relu")
        self.state_rep_mlp = MLP(c.rep_hidden, c.rep_layers, c.rep_dim, "relu")
        if c.state_encoder == "lstm_cell":
            self.state_encoder_cell = lstm_cell(c.state_latent)
        else:
            self.state_encoder_mlp = MLP(c.hidden, c.mlp_layers, c.state_latent, "elu")
        self.obs_decoder_mlp = MLP(c.hidden, c.mlp_layers, c.obs_dim, "elu")
        self.target_predictor_mlp = MLP(c.hidden, c.mlp_layers, c.state_latent, "elu")

    # q(z | s_t, s_{t+a}, s_{t+b}, s_{t+H-1}): inputs = key states [..., K, D]; the action
    # encoders read (a_t, s_t) pairs [..., H, A + D] instead (`encoder_inputs`)
    def skill_encoder(self, inputs):
        """The paper calls q both "LSTM-based" (sec. 4.1) and "a 4-layer MLP" (appendix).
        Default ("lstm"): an LSTM over the key states, then the appendix's MLP as the
        Gaussian head; "mlp": the MLP head on the concatenated key states. The baselines'
        ("actions", "actions_mlp"): `flat_features`."""
        c = self.cfg
        if c.skill_encoder == "lstm":
            features = self.key_state_lstm(inputs)
        elif c.skill_encoder == "actions":
            features = self.action_lstm(inputs)
        else:
            features = flat_features(c, inputs)
        return self.skill_encoder_head(features)

    def skill_decoder(self, obs, z):
        return self.skill_decoder_head(decoder_input(self.cfg, obs, z))

    def skill_prior(self, obs):
        return self.skill_prior_head(obs)

    def skill_state_rep(self, obs, z):
        return self.skill_state_rep_mlp(jnp.concatenate([obs, z], -1))

    def state_rep(self, obs):
        return self.state_rep_mlp(obs)

    def state_encoder(self, obs):
        """E is "an LSTM with hidden 128" applied to ONE state: read as one LSTM cell step
        from a zero carry ("lstm_cell"), or an MLP ("mlp")."""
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

    def target_heads(self, latent, z):
        """(O(h), T(h, z)): the two sub-networks L_target applies to h_t, in one call so
        that cfg.fused_heads can run them as one stacked MLP."""
        return self.obs_decoder(latent), self.target_predictor(latent, z)

    def contrastive_reps(self, obs, z, next_obs):
        """(phi(s, z), psi(s')) for inputs of the same batch shape, in one call so that
        cfg.fused_heads can run them as one stacked MLP."""
        return self.skill_state_rep(obs, z), self.state_rep(next_obs)

    def __call__(self, encoder_inputs, obs, z):
        """Touches every sub-network once (used only by init)."""
        h = self.state_encoder(obs)
        q = () if self.cfg.skill_encoder == "none" else self.skill_encoder(encoder_inputs)
        return (q, self.skill_decoder(obs, z),
                self.skill_prior(obs), self.similarity(obs, z, obs),
                self.obs_decoder(h), self.target_predictor(h, z))


def encoder_input_shape(cfg) -> tuple[int, int]:
    """(steps, dims) of q's input: the K key states, or the H (a_t, s_t) pairs."""
    if cfg.skill_encoder in ACTION_ENCODERS:
        return cfg.init_length, cfg.action_dim + cfg.obs_dim
    return cfg.num_key_states, cfg.obs_dim


def flat_features(cfg, inputs):
    """q's MLP input. "mlp": the K key states concatenated. "actions_mlp": SkiMo's maze
    encoder input (clvrai/skimo skimo_agent.py `_pretrain`, lstm: false: `cat([actions
    flattened, ll_embed[:, :-1:H]])`), the H actions flattened and the first state s_0
    (SkiMo's low-level encoder E_ll is one linear layer before q's MLP, which q's first
    Dense absorbs, so q reads s_0 itself)."""
    if cfg.skill_encoder == "actions_mlp":
        a = inputs[..., : cfg.action_dim]
        return jnp.concatenate([a.reshape(a.shape[:-2] + (-1,)),
                                inputs[..., 0, cfg.action_dim:]], -1)
    return inputs.reshape(inputs.shape[:-2] + (-1,))


def decoder_input(cfg, obs, z):
    """pi's input: (s, z); BC (skill_encoder="none") sees s alone, so it ignores z."""
    return obs if cfg.skill_encoder == "none" else jnp.concatenate([obs, z], -1)


def init_params(rng: jax.Array, cfg) -> dict:
    model = DCSLModel(cfg)
    encoder_inputs = jnp.zeros((1,) + encoder_input_shape(cfg))
    obs = jnp.zeros((1, cfg.obs_dim))
    z = jnp.zeros((1, cfg.skill_dim))
    return model.init(rng, encoder_inputs, obs, z)


def uses_fast_path(cfg) -> bool:
    """Whether `apply` runs `_fast_apply` (any speed switch on) rather than the modules.

    The switches (Config) keep the parameter layout, so checkpoints, SkillSet and the
    downstream agents see the same tree:
      fused_lstm    both LSTMs do their input projections in one matmul and skip the
                    recurrent matmul of the zero carry (E becomes one matmul)
      fused_heads   the sub-networks one step applies to inputs of the same batch run as
                    one batched (stacked) MLP: O(h_t) with T(h_t, z) (`target_heads`),
                    phi(s_t, z) with psi(s_{t+b}) (`contrastive_reps`)
      matmul_dtype  "bfloat16": every matmul's operands in bf16, float32 accumulation
                    (opt-in: this one changes the numbers)
    The first two are the same math (tested equal to the modules to float tolerance).
    """
    return cfg.fused_lstm or cfg.fused_heads or cfg.matmul_dtype != "float32"


def apply(cfg, params, method: str, *args):
    """`apply(cfg, params, "similarity", s, z, s2)`: one sub-network of the model."""
    if uses_fast_path(cfg):
        return _fast_apply(cfg, params["params"], method, *args)
    return DCSLModel(cfg).apply(params, *args, method=getattr(DCSLModel, method))


def _fast_apply(cfg, p: dict, method: str, *args):
    """DCSLModel's methods as pure functions of its parameter dict `p` (the switches:
    `uses_fast_path`): the same functions, computed with dcsl_jax/nets.py's fast paths."""
    dtype = cfg.matmul_dtype
    cat = lambda *xs: jnp.concatenate(xs, -1)
    layers = lambda name: nets.mlp_layers(p[name])
    mlp = lambda name, x, act="elu": nets.mlp_forward(layers(name), x, act, dtype)
    lstm = lambda cell, seq: nets.lstm_last_hidden(cell, seq, dtype, hoist=cfg.fused_lstm)

    def head(name, x):                                 # GaussianHead: MLP, split, clip
        y = nets.mlp_forward(nets.mlp_layers(p[name]["mlp"]), x, "elu", dtype)
        mean, log_std = jnp.split(y, 2, axis=-1)
        return mean, jnp.clip(log_std, cfg.log_std_min, cfg.log_std_max)

    def skill_encoder(inputs):
        if cfg.skill_encoder in ("lstm", "actions"):
            name = "key_state_lstm" if cfg.skill_encoder == "lstm" else "action_lstm"
            features = lstm(p[name]["cell"], inputs)
        else:
            features = flat_features(cfg, inputs)
        return head("skill_encoder_head", features)

    def state_encoder(obs):
        if cfg.state_encoder == "lstm_cell":
            return lstm(p["state_encoder_cell"], obs[..., None, :])
        return mlp("state_encoder_mlp", obs)

    skill_state_rep = lambda obs, z: mlp("skill_state_rep_mlp", cat(obs, z), "relu")
    state_rep = lambda obs: mlp("state_rep_mlp", obs, "relu")
    obs_decoder = lambda latent: mlp("obs_decoder_mlp", latent)
    target_predictor = lambda latent, z: mlp("target_predictor_mlp", cat(latent, z))

    def target_heads(latent, z):
        if not cfg.fused_heads:
            return obs_decoder(latent), target_predictor(latent, z)
        return tuple(nets.stacked_mlp([(layers("obs_decoder_mlp"), latent),
                                       (layers("target_predictor_mlp"), cat(latent, z))],
                                      "elu", dtype))

    def contrastive_reps(obs, z, next_obs):
        if not cfg.fused_heads:
            return skill_state_rep(obs, z), state_rep(next_obs)
        return tuple(nets.stacked_mlp([(layers("skill_state_rep_mlp"), cat(obs, z)),
                                       (layers("state_rep_mlp"), next_obs)], "relu", dtype))

    methods = {
        "skill_encoder": skill_encoder,
        "skill_decoder": lambda obs, z: head("skill_decoder_head", decoder_input(cfg, obs, z)),
        "skill_prior": lambda obs: head("skill_prior_head", obs),
        "skill_state_rep": skill_state_rep,
        "state_rep": state_rep,
        "state_encoder": state_encoder,
        "obs_decoder": obs_decoder,
        "target_predictor": target_predictor,
        "similarity": lambda obs, z, nxt: jnp.sum(skill_state_rep(obs, z) * state_rep(nxt), -1),
        "target_heads": target_heads,
        "contrastive_reps": contrastive_reps,
    }
    if method not in methods:
        raise ValueError(f"unknown DCSLModel method {method!r}")
    return methods[method](*args)


def predicted_target_state(cfg, params, obs, z):
    """O(T(E(s), z)): the skill's predicted target state, for skill execution downstream."""
    h = apply(cfg, params, "state_encoder", obs)
    return apply(cfg, params, "obs_decoder", apply(cfg, params, "target_predictor", h, z))
