"""The DCSL skill model: q, pi, p, phi, psi, E, O, T as pure functions of one parameter tree.

Names follow the paper (section 4.1, appendix C.1; appendix C.1's sizes from cfg); skills
are tanh-squashed Gaussians and every head returns the pre-tanh (mean, log_std):

  skill_encoder    q(z | key states)    LSTM over the K key states, then a 4-layer MLP
                                        Gaussian head (cfg.model.skill_encoder; the baselines:
                                        q(z | a_0..a_{H-1}, s_0..) or none for BC)
  skill_decoder    pi(a | s, z)         4-layer MLP, hidden 256, ELU; Gaussian (BC: pi(a|s))
  skill_prior      p(z | s_t)           4-layer MLP Gaussian head (pre-tanh)
  skill_state_rep  phi(s, z) -> R^16    2-layer MLP, hidden 128, ReLU
  state_rep        psi(s') -> R^16      2-layer MLP, hidden 128, ReLU
  state_encoder    E(s) -> R^128        one LSTM cell step (cfg.model.state_encoder)
  obs_decoder      O(h) -> s            4-layer MLP
  target_predictor T(h, z) -> h'        4-layer MLP

Each is `f(cfg, params, *inputs)` over the tree `init_params` makes ({"params": {name:
...}}; a tree holding only the sub-networks a call needs will do); `apply(cfg, params,
"similarity", s, z, s2)` calls one by name. The building blocks are dcsl_jax/nets.py's.

The speed switches of cfg are options of these same functions, and keep the tree:
  fused_lstm    both LSTMs do their input projections in one matmul and skip the
                recurrent matmul of the zero carry (E becomes one matmul)
  fused_heads   the sub-networks one step applies to inputs of the same batch run as one
                batched (stacked) MLP: O(h_t) with T(h_t, z) (`target_heads`), phi(s_t, z)
                with psi(s_{t+b}) (`contrastive_reps`)
  matmul_dtype  "bfloat16": every matmul's operands in bf16, float32 accumulation (opt-in:
                this one changes the numbers)
The first two are the same math (tested equal to the default to float tolerance). The
architecture readings: docs/extraction.md.
"""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from dcsl_jax import nets
from dcsl_jax.config import ACTION_ENCODERS

LSTM_ENCODERS = {"lstm": "key_state_lstm", "actions": "action_lstm"}   # q's LSTM, by name


def _cat(*xs):
    return jnp.concatenate(xs, -1)


def _layers(params, name):
    return nets.mlp_layers(params["params"][name])


def _mlp(cfg, params, name, x, activation="elu"):
    return nets.mlp_forward(_layers(params, name), x, activation, cfg.train.matmul_dtype)


def _head(cfg, params, name, x):
    return nets.gaussian_head(params["params"][name], x, cfg.model.log_std_min, cfg.model.log_std_max,
                              cfg.train.matmul_dtype)


def _lstm(cfg, cell, seq):
    return nets.lstm_last_hidden(cell, seq, cfg.train.matmul_dtype, hoist=cfg.model.fused_lstm)


# ---------------------------------------------------------------- the sub-networks
def skill_encoder(cfg, params, inputs):
    """q(z | s_t, s_{t+a}, s_{t+b}, s_{t+H-1}): inputs = key states [..., K, D]; the action
    encoders read (a_t, s_t) pairs [..., H, A + D] instead (`encoder_input_shape`)."""
    return _head(cfg, params, "skill_encoder_head", skill_features(cfg, params, inputs))


def skill_features(cfg, params, inputs):
    """What q's Gaussian head reads. The paper calls q both "LSTM-based" (sec. 4.1) and "a
    4-layer MLP" (appendix). Default ("lstm"): an LSTM over the key states, then the
    appendix's MLP as the Gaussian head; "mlp": the MLP head on the concatenated key
    states. The baselines': an LSTM over the (a_t, s_t) pairs ("actions") or
    `flat_features` ("actions_mlp")."""
    if cfg.model.skill_encoder in LSTM_ENCODERS:
        cell = params["params"][LSTM_ENCODERS[cfg.model.skill_encoder]]["cell"]
        return _lstm(cfg, cell, inputs)
    return flat_features(cfg, inputs)


def skill_decoder(cfg, params, obs, z):
    return _head(cfg, params, "skill_decoder_head", decoder_input(cfg, obs, z))


def skill_prior(cfg, params, obs):
    return _head(cfg, params, "skill_prior_head", obs)


def skill_state_rep(cfg, params, obs, z):
    return _mlp(cfg, params, "skill_state_rep_mlp", _cat(obs, z), "relu")


def state_rep(cfg, params, obs):
    return _mlp(cfg, params, "state_rep_mlp", obs, "relu")


def state_encoder(cfg, params, obs):
    """E is "an LSTM with hidden 128" applied to ONE state: read as one LSTM cell step
    from a zero carry ("lstm_cell"), or an MLP ("mlp")."""
    if cfg.model.state_encoder == "lstm_cell":
        return _lstm(cfg, params["params"]["state_encoder_cell"], obs[..., None, :])
    return _mlp(cfg, params, "state_encoder_mlp", obs)


def obs_decoder(cfg, params, latent):
    return _mlp(cfg, params, "obs_decoder_mlp", latent)


def target_predictor(cfg, params, latent, z):
    return _mlp(cfg, params, "target_predictor_mlp", _cat(latent, z))


def similarity(cfg, params, obs, z, next_obs):
    """f(s, z, s') = <phi(s, z), psi(s')>, broadcasting over leading axes."""
    return jnp.sum(skill_state_rep(cfg, params, obs, z) * state_rep(cfg, params, next_obs), -1)


def target_heads(cfg, params, latent, z):
    """(O(h), T(h, z)): the two sub-networks L_target applies to h_t, in one call so that
    cfg.model.fused_heads can run them as one stacked MLP."""
    if not cfg.model.fused_heads:
        return obs_decoder(cfg, params, latent), target_predictor(cfg, params, latent, z)
    return tuple(nets.stacked_mlp([(_layers(params, "obs_decoder_mlp"), latent),
                                   (_layers(params, "target_predictor_mlp"), _cat(latent, z))],
                                  "elu", cfg.train.matmul_dtype))


def contrastive_reps(cfg, params, obs, z, next_obs):
    """(phi(s, z), psi(s')) for inputs of the same batch shape, in one call so that
    cfg.model.fused_heads can run them as one stacked MLP."""
    if not cfg.model.fused_heads:
        return skill_state_rep(cfg, params, obs, z), state_rep(cfg, params, next_obs)
    return tuple(nets.stacked_mlp([(_layers(params, "skill_state_rep_mlp"), _cat(obs, z)),
                                   (_layers(params, "state_rep_mlp"), next_obs)],
                                  "relu", cfg.train.matmul_dtype))


METHODS = {f.__name__: f for f in (
    skill_encoder, skill_decoder, skill_prior, skill_state_rep, state_rep, state_encoder,
    obs_decoder, target_predictor, similarity, target_heads, contrastive_reps)}


def apply(cfg, params, method: str, *args):
    """`apply(cfg, params, "similarity", s, z, s2)`: one sub-network of the model."""
    if method not in METHODS:
        raise ValueError(f"unknown model method {method!r}; one of {sorted(METHODS)}")
    return METHODS[method](cfg, params, *args)


def predicted_target_state(cfg, params, obs, z):
    """O(T(E(s), z)): the skill's predicted target state, for skill execution downstream."""
    h = state_encoder(cfg, params, obs)
    return obs_decoder(cfg, params, target_predictor(cfg, params, h, z))


# ---------------------------------------------------------------- inputs
def encoder_input_shape(cfg) -> tuple[int, int]:
    """(steps, dims) of q's input: the K key states, or the H (a_t, s_t) pairs."""
    if cfg.model.skill_encoder in ACTION_ENCODERS:
        return cfg.relabel.init_length, cfg.data.action_dim + cfg.data.obs_dim
    return cfg.model.num_key_states, cfg.data.obs_dim


def flat_features(cfg, inputs):
    """q's MLP input. "mlp": the K key states concatenated. "actions_mlp": SkiMo's maze
    encoder input (clvrai/skimo skimo_agent.py `_pretrain`, lstm: false: `cat([actions
    flattened, ll_embed[:, :-1:H]])`), the H actions flattened and the first state s_0
    (SkiMo's low-level encoder E_ll is one linear layer before q's MLP, which q's first
    Dense absorbs, so q reads s_0 itself)."""
    if cfg.model.skill_encoder == "actions_mlp":
        a = inputs[..., : cfg.data.action_dim]
        return jnp.concatenate([a.reshape(a.shape[:-2] + (-1,)),
                                inputs[..., 0, cfg.data.action_dim:]], -1)
    return inputs.reshape(inputs.shape[:-2] + (-1,))


def decoder_input(cfg, obs, z):
    """pi's input: (s, z); BC (skill_encoder="none") sees s alone, so it ignores z."""
    return obs if cfg.model.skill_encoder == "none" else jnp.concatenate([obs, z], -1)


# ---------------------------------------------------------------- parameters
class _ParameterTree(nn.Module):
    """Creates each sub-network's parameters under its name: nets' modules on zeros of the
    input the functions above give it (init only; the outputs are dropped)."""
    cfg: object  # dcsl_jax.config.Config (static, hashable)

    @nn.compact
    def __call__(self):
        c = self.cfg
        obs, z, h = (jnp.zeros((1, n)) for n in (c.data.obs_dim, c.model.skill_dim, c.model.state_latent))
        head = lambda name, x, out: nets.GaussianHead(
            c.model.hidden, c.model.mlp_layers, out, c.model.log_std_min, c.model.log_std_max, name=name)(x)
        mlp = lambda name, x, out: nets.MLP(c.model.hidden, c.model.mlp_layers, out, "elu", name=name)(x)
        rep = lambda name, x: nets.MLP(c.model.rep_hidden, c.model.rep_layers, c.model.rep_dim, "relu",
                                       name=name)(x)
        inputs = jnp.zeros((1,) + encoder_input_shape(c))
        if c.model.skill_encoder in LSTM_ENCODERS:
            features = nets.LSTMEncoder(c.model.hidden, name=LSTM_ENCODERS[c.model.skill_encoder])(inputs)
            head("skill_encoder_head", features, c.model.skill_dim)
        elif c.model.skill_encoder != "none":
            head("skill_encoder_head", flat_features(c, inputs), c.model.skill_dim)
        head("skill_decoder_head", decoder_input(c, obs, z), c.data.action_dim)
        head("skill_prior_head", obs, c.model.skill_dim)
        rep("skill_state_rep_mlp", _cat(obs, z))
        rep("state_rep_mlp", obs)
        if c.model.state_encoder == "lstm_cell":
            nets.LSTMCellParams(c.model.state_latent, name="state_encoder_cell")(c.data.obs_dim)
        else:
            mlp("state_encoder_mlp", obs, c.model.state_latent)
        mlp("obs_decoder_mlp", h, c.data.obs_dim)
        mlp("target_predictor_mlp", _cat(h, z), c.model.state_latent)


def init_params(rng: jax.Array, cfg) -> dict:
    """{"params": {sub-network name: its parameters}}: the tree checkpoints hold, with the
    names, shapes and values from `rng` that flax's Dense and OptimizedLSTMCell give
    (nets.py; pinned by tests/extraction/test_model.py)."""
    return _ParameterTree(cfg).init(rng)
