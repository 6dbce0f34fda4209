"""SkiMo's model in DCSL's latent space: its settings, networks and planning pieces.

E and T are the extraction's state encoder and target predictor, fine-tuned; R and twin Q
are rolf's `TDMPCModel` heads (rolf/networks/tdmpc_model.py, as SkiMo imports it); pi(z | h)
is a Gaussian head. Every value the paper leaves out is SkiMo's (`clvrai/skimo`; the file is
named next to each field). Losses: losses.py; updates and the state: train.py.

A task's goal (DownstreamConfig.goal_dims, e.g. pick-place's goal xyz, which varies per
episode while E reads only the skills' view) is a third input of R and Q, as SAC's pi and
Q see it: R(h, z, g), Q(h, z, g). The goal rows of their first kernels start at zero, so at
initialisation both heads (and the EMA target, a copy) are the goal-less heads of the same
key, and the goal's weights learn from there. pi(z | h) stays goal-blind (a proposal
distribution; the score sees the goal through R and Q). Batches carry it as
batch["goal"] [B, K+1, G] beside obs; absent = no goal (G = 0).
"""
from __future__ import annotations

from dataclasses import dataclass

import flax.linen as nn
import jax
import jax.numpy as jnp

from dcsl_jax.agents.cem import sequence_score
from dcsl_jax.extraction import skillset
from dcsl_jax.nets import GaussianHead


@dataclass(frozen=True)
class SkillModelConfig:
    """SkiMo's model settings (`--set model.<field>=...`). A name it shares with SACConfig
    or the extraction Config means the same there (docs/glossary.md)."""
    horizon: int = 10                 # skimo.yaml: n_skill (consecutive skills per row)
    gamma: float = 0.99               # skimo.yaml: rl_discount
    consistency_coef: float = 2.0     # skimo.yaml: scalars.consistency
    reward_coef: float = 0.5          # skimo.yaml: scalars.hl_reward (x 0.5 in the code)
    value_coef: float = 0.1           # skimo.yaml: scalars.hl_value
    rho: float = 0.5                  # skimo.yaml: scalars.rho (per-step weight rho^k)
    grad_clip: float = 100.0          # skimo.yaml: grad_clip (global norm, AdamAMP)
    model_lr: float = 1e-3            # skimo.yaml: model_lr
    actor_lr: float = 1e-3            # skimo.yaml: actor_lr
    alpha_lr: float = 3e-4            # skimo.yaml: alpha_lr
    init_alpha: float = 1.0           # skimo.yaml: alpha_init
    # the next two per task (tasks.Task.downstream_model, DownstreamConfig.for_task):
    target_kl: float = 1.0            # skimo.yaml: target_divergence (skimo_maze.yaml 3,
    #                                   skimo_kitchen.yaml 5)
    fixed_alpha: float | None = None  # skimo.yaml null (skimo_kitchen.yaml: 0.5)
    use_prior: bool = True            # skimo_maze/kitchen.yaml: use_prior true
    max_divergence: float = 100.0     # skimo.yaml: max_divergence (KL clamp)
    target_ema_tau: float = 0.99      # skimo.yaml: target_update_tau (kept fraction)
    target_ema_every: int = 2         # skimo.yaml: target_update_freq
    heads_hidden: int = 128           # skimo_maze/kitchen.yaml: num_units
    # skimo.yaml num_layers 4 = four hidden layers, i.e. five Dense layers in our
    # "n-layer = n Dense" reading (nets.py); R and Q: Dense-LayerNorm-tanh first (rolf Critic)
    heads_layers: int = 5
    q_ensemble: int = 2               # rolf tdmpc_model.py: critic = Critic(..., 2) (twin)
    log_std_min: float = -5.0         # the DCSL heads' range (config.py), so pi can match p
    log_std_max: float = 2.0
    loss_clamp: float = 1e5           # skimo_agent.py: consistency/reward/value .clamp(max=1e5)
    # --- our decisions (model_loss / actor_loss docstrings) -----------------------------
    real_state_losses: bool = True    # SkiMo's extra R/Q terms on E(s_k)
    q_target_latent: str = "online"   # "online": sg E(s') (SkiMo) | "target": E_bar(s')
    discount: str = "per_skill"       # "per_skill": gamma per skill | "duration": gamma^duration
    distill_steps: int = 1000         # actor-only steps distilling p(z|s) into pi (`distill`)
    batch_size: int = 64              # skimo.yaml: batch_size (rows of `horizon` skills);
    #                                   for_task: the task's, table C.2 (256 / 256 / 128)
    episode_skills: int | None = None  # most skills stored per episode (seq_replay's S);
    #                                    None: episode length // 2

    def __post_init__(self):
        if self.q_target_latent not in ("online", "target"):
            raise ValueError("q_target_latent must be 'online' or 'target'")
        if self.discount not in ("per_skill", "duration"):
            raise ValueError("discount must be 'per_skill' or 'duration'")
        if self.heads_layers < 2:
            raise ValueError("heads_layers must be >= 2")


class CriticHead(nn.Module):
    """rolf's Critic head: Dense -> LayerNorm -> tanh -> ELU MLP -> 1 (small last layer)."""
    hidden: int
    layers: int

    @nn.compact
    def __call__(self, x):
        x = jnp.tanh(nn.LayerNorm(name="norm")(nn.Dense(self.hidden, name="dense_in")(x)))
        for i in range(self.layers - 2):
            x = nn.elu(nn.Dense(self.hidden, name=f"dense_{i}")(x))
        # rolf utils.py weight_init_small: orthogonal(gain 0.01), zero bias
        return nn.Dense(1, kernel_init=nn.initializers.orthogonal(0.01), name="out")(x)[..., 0]


class Critic(nn.Module):
    """`ensemble` independent heads on concat(h, z, g) -> [ensemble, ...] (g: the task's
    goal, [..., 0] without one)."""
    hidden: int
    layers: int
    ensemble: int

    @nn.compact
    def __call__(self, h, z, g):
        x = jnp.concatenate([h, z, g], -1)
        return jnp.stack([CriticHead(self.hidden, self.layers, name=f"head_{i}")(x)
                          for i in range(self.ensemble)], 0)


# --- the networks ---------------------------------------------------------------------
def _reward_net(mcfg):
    return Critic(mcfg.heads_hidden, mcfg.heads_layers, 1)


def _critic_net(mcfg):
    return Critic(mcfg.heads_hidden, mcfg.heads_layers, mcfg.q_ensemble)


def _actor_net(mcfg, skill_dim):
    return GaussianHead(hidden=mcfg.heads_hidden, layers=mcfg.heads_layers, out=skill_dim,
                        log_std_min=mcfg.log_std_min, log_std_max=mcfg.log_std_max)


def encode(ecfg, model, obs):
    """h = E(s) with the (fine-tuned) extraction state encoder."""
    return skillset.encode(ecfg, model["latent"], obs)


def dynamics(ecfg, model, h, z):
    """h' = T(h, z): the extraction's target predictor, as skill dynamics."""
    return skillset.dynamics(ecfg, model["latent"], h, z)


def no_goal(h):
    """A zero-width goal: the inputs of a task without one."""
    return jnp.zeros(h.shape[:-1] + (0,), h.dtype)


def reward(mcfg, model, h, z, goal=None):
    """R(h, z, g); goal None: no goal dims."""
    goal = no_goal(h) if goal is None else goal
    return _reward_net(mcfg).apply(model["reward"], h, z, goal)[0]


def q_values(mcfg, model, h, z, goal=None):
    """[q_ensemble, ...] Q heads; take .min(0) for targets, the actor and planning."""
    goal = no_goal(h) if goal is None else goal
    return _critic_net(mcfg).apply(model["critic"], h, z, goal)


def _with_goal_rows(head_params, goal_dim: int):
    """A Critic's params with `goal_dim` zero rows appended to every head's first kernel:
    the same function of (h, z), blind to g until the rows learn."""
    def head(p):
        k = p["dense_in"]["kernel"]
        kernel = jnp.concatenate([k, jnp.zeros((goal_dim,) + k.shape[1:], k.dtype)])
        return {**p, "dense_in": {**p["dense_in"], "kernel": kernel}}
    return {"params": {name: head(p) for name, p in head_params["params"].items()}}


def actor_dist(mcfg, actor, h):
    """pi(z | h): pre-tanh (mean, log_std)."""
    last = actor["params"]["mlp"][f"dense_{mcfg.heads_layers - 1}"]
    skill_dim = last["bias"].shape[-1] // 2
    return _actor_net(mcfg, skill_dim).apply(actor, h)


def sample_skill(mean, log_std, key):
    """z = tanh(mean + std * eps), reparametrised."""
    return jnp.tanh(mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype))


def init_networks(rng, mcfg: SkillModelConfig, extraction_cfg, extraction_params,
                  obs_dim: int, skill_dim: int, goal_dim: int = 0):
    """(model, actor) params: E and T copied from the extraction params (the whole tree,
    or `SkillSet.latent_params()`); fresh R, twin Q and pi. `goal_dim` > 0: R and Q also
    read the goal, through zero-initialised rows (module docstring), so they equal the
    goal-less heads of the same key."""
    if obs_dim != extraction_cfg.data.obs_dim or skill_dim != extraction_cfg.model.skill_dim:
        raise ValueError("obs_dim / skill_dim differ from the extraction config")
    enc = "state_encoder_cell" if extraction_cfg.model.state_encoder == "lstm_cell" else "state_encoder_mlp"
    src = extraction_params["params"]
    latent = {"params": {enc: src[enc], "target_predictor_mlp": src["target_predictor_mlp"]}}
    k_r, k_q, k_a = jax.random.split(rng, 3)
    h = jnp.zeros((1, extraction_cfg.model.state_latent))
    z = jnp.zeros((1, skill_dim))
    g = no_goal(h)
    model = {"latent": latent,
             "reward": _with_goal_rows(_reward_net(mcfg).init(k_r, h, z, g), goal_dim),
             "critic": _with_goal_rows(_critic_net(mcfg).init(k_q, h, z, g), goal_dim)}
    return model, _actor_net(mcfg, skill_dim).init(k_a, h)


# --- pieces for the CEM planner ----------------------------------------------------------
def planning_fns(mcfg: SkillModelConfig, state, num_steps: int, score: str = "tdmpc"):
    """(encode_fn, score_fn, policy_fn) for `cem.plan` from the current model
    (`state`: a train.SkillModelState).

    The planner's state is x = [h, g]: the latent h = E(s) and the task's goal g, which no
    skill changes, so the latent rollout carries it along, x_{k+1} = [T(h_k, z_k), g], and
    R and Q read it at every step (cem.py needs no goal of its own).
    encode_fn(obs, goal=None) -> x [..., H + G]; score_fn(x [H + G], zs [N, K, Z],
    horizon) -> [N] via `cem.sequence_score` with R, min of the twin Q, T and pi's
    deterministic skill tanh(mean) at the horizon's end; gamma once per skill (the model
    does not predict a skill's duration). policy_fn(x, rng) -> [num_steps, Z]: skills
    sampled from pi along the latent rollout (SkiMo's policy trajectories).
    """
    ecfg = state.extraction_cfg
    model, actor = state.model, state.actor
    latent = ecfg.model.state_latent
    split = lambda x: (x[..., :latent], x[..., latent:])

    def enc(obs, goal=None):
        h = encode(ecfg, model, obs)
        return h if goal is None else jnp.concatenate([h, goal.astype(h.dtype)], -1)

    def dyn(x, z):
        h, g = split(x)
        return jnp.concatenate([dynamics(ecfg, model, h, z), g], -1)

    pi_mode = lambda x: jnp.tanh(actor_dist(mcfg, actor, split(x)[0])[0])
    reward_fn = lambda x, z: reward(mcfg, model, split(x)[0], z, split(x)[1])
    q_fn = lambda x, z: q_values(mcfg, model, split(x)[0], z, split(x)[1]).min(0)

    def score_fn(x, zs, horizon):
        return sequence_score(x, zs, horizon, reward_fn=reward_fn, q_fn=q_fn,
                              dynamics_fn=dyn, policy_fn=pi_mode, gamma=mcfg.gamma,
                              score=score)

    def policy_fn(x, rng):
        def step(x, key):
            z = sample_skill(*actor_dist(mcfg, actor, split(x)[0]), key)
            return dyn(x, z), z
        return jax.lax.scan(step, x, jax.random.split(rng, num_steps))[1]

    return enc, score_fn, policy_fn
