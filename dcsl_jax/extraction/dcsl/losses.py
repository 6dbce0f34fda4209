"""DCSL's losses as pure functions `(params, batch, rng, cfg) -> (loss, metrics)`.

  L_total = L_embedding (eq. 2) + L_contrastive (eq. 4) + L_target (eq. 5)     (eq. 6)

with one skill sample z ~ q per window shared by the three (`total_loss`). Each term's
formula and the readings the paper leaves open (BC scope and loss, negatives, the NCE
logit, L_target's target encoder and reduction) are in its `*_terms` docstring; the
derivations and SkiMo's code behind the switches: docs/extraction.md; the baselines'
switches (SPiRL's, SkiMo's, BC's terms): docs/baselines.md.
"""
from __future__ import annotations

import functools
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from dcsl_jax.config import ACTION_ENCODERS
from dcsl_jax.data.dataset import SkillBatch
from dcsl_jax.extraction.dcsl.model import apply
from dcsl_jax.nets import gaussian_log_prob, kl_tanh_gaussians


class Skill(NamedTuple):
    mean: jax.Array       # [B, Z] pre-tanh
    log_std: jax.Array    # [B, Z]
    z: jax.Array          # [B, Z] tanh-squashed sample
    pre_tanh: Optional[jax.Array] = None   # [B, Z] the sample before tanh


def encoder_inputs(batch: SkillBatch, cfg) -> jax.Array:
    """q's input: the key states [B, K, D], or for the action encoders (SPiRL, SkiMo) the
    window's first H = init_length (a_t, s_t) pairs [B, H, A + D], actions first as
    SPiRL's `cat(actions, states[:-1])` (closed_loop_spirl_mdl.py `_run_inference`).
    Those need fixed lengths (Config), so every one of the H pairs lies in the skill."""
    if cfg.model.skill_encoder not in ACTION_ENCODERS:
        return batch.key_states
    h = cfg.relabel.init_length
    return jnp.concatenate([batch.window_actions[:, :h], batch.window_obs[:, :h]], -1)


def encode_skill(params, batch: SkillBatch, rng: jax.Array, cfg) -> Skill:
    """One reparameterised sample z = tanh(mu + sigma * eps) per window: the paper's E_q[...],
    shared by all three losses, so the gradients of every term reach q through it. BC
    (cfg.model.skill_encoder="none") has no q: z = 0, q = N(0, I) (both KL terms vanish)."""
    if cfg.model.skill_encoder == "none":
        zeros = jnp.zeros((batch.index.shape[0], cfg.model.skill_dim), jnp.float32)
        return Skill(zeros, zeros, zeros, zeros)
    mean, log_std = apply(cfg, params, "skill_encoder", encoder_inputs(batch, cfg))
    eps = jax.random.normal(rng, mean.shape)
    u = mean + jnp.exp(log_std) * eps
    return Skill(mean, log_std, jnp.tanh(u), u)


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean over the last axis counting only mask == 1 entries, then mean over the batch."""
    per_row = jnp.sum(x * mask, -1) / jnp.maximum(jnp.sum(mask, -1), 1.0)
    return jnp.mean(per_row)


# ---------------------------------------------------------------- L_embedding
def embedding_terms(params, batch: SkillBatch, skill: Skill, cfg):
    """L_embedding = lambda_BC * (-log pi(a | s, z))  over the window (masked by H_t)
                   + beta      * KL(q(z|key states) || tanh N(0, I))
                   + lambda_SP * KL(sg(q) || p(z | s_t))                          (eq. 2)

    BC covers every step t..t+H_t-1 of the window (cfg.loss.bc_scope="window"), averaged per
    window then over the batch; "key_states" uses only the K key states' actions. BC is
    the decoder's Gaussian NLL with a learned state-dependent sigma (cfg.loss.bc_loss="nll", the
    paper's log pi), or SkiMo's behaviour cloning ("mse": the squared error of the
    decoder's MEAN action, averaged over action dims, masked over the window as the NLL;
    clvrai/skimo skimo_agent.py `_pretrain`, weight scalars.ll_actor = 2 in
    config/skimo_maze.yaml = our lambda_BC); the decoder's log-std then gets no gradient.
    The KL terms of tanh-Gaussians are the closed-form KL of the pre-tanh Gaussians (tanh
    is a bijection, KL is invariant under it); the skill prior is fitted to sg(q).
    The baselines' readings of the two KL terms: `kl_terms`.
    """
    if cfg.loss.bc_scope == "window":
        obs, act, mask = batch.window_obs, batch.window_actions, batch.window_mask
    else:
        obs, act = batch.key_states, batch.key_actions
        mask = jnp.ones(act.shape[:2], jnp.float32)
    z = jnp.broadcast_to(skill.z[:, None, :], obs.shape[:2] + skill.z.shape[-1:])
    a_mean, a_log_std = apply(cfg, params, "skill_decoder", obs, z)
    nll = masked_mean(-gaussian_log_prob(act, a_mean, a_log_std), mask)
    bc = nll if cfg.loss.bc_loss == "nll" else masked_mean(jnp.mean((a_mean - act) ** 2, -1), mask)

    kl_reg, kl_prior = kl_terms(params, batch, skill, cfg)
    loss = cfg.loss.lambda_bc * bc + cfg.loss.beta * kl_reg + cfg.loss.lambda_sp * kl_prior
    return loss, {"bc": bc, "bc_nll": nll, "kl_q_prior": kl_reg, "kl_skill_prior": kl_prior,
                  "action_mse": masked_mean(jnp.sum((a_mean - act) ** 2, -1), mask)}


def kl_terms(params, batch: SkillBatch, skill: Skill, cfg):
    """(KL(q || N(0, I)), the skill prior's fit to sg(q)), each averaged over the batch.

    KL(q || N(0, I)) is summed over latent dims (cfg.loss.kl_reduction="sum": the KL of the
    vector, DCSL and SkiMo's mc_kl) or averaged ("mean": SPiRL's KLDivLoss `.mean()`
    over batch and dims, spirl/modules/losses.py). The prior's fit is KL(sg(q) ||
    p(z | s_t)) (cfg.loss.prior_loss="kl") or SPiRL's NLL of the detached posterior sample
    ("nll", skill_prior_mdl.py `nll_prior_train`): -log p(sg(u)) of the pre-tanh sample u
    under the pre-tanh prior (tanh's log-Jacobian does not depend on p), the log-prob
    summed over dims and clamped to [-20, 10] as SPiRL's MultivariateGaussian.log_prob.
    """
    zeros = jnp.zeros_like(skill.mean)
    if cfg.loss.kl_reduction == "sum":
        kl_reg = jnp.mean(kl_tanh_gaussians(skill.mean, skill.log_std, zeros, zeros))
    else:
        kl_reg = jnp.mean(normal_kl(skill.mean, skill.log_std, zeros, zeros))
    p_mean, p_log_std = apply(cfg, params, "skill_prior", batch.key_states[:, 0])
    if cfg.loss.prior_loss == "nll":
        u = jax.lax.stop_gradient(skill.pre_tanh)
        log_p = jnp.clip(gaussian_log_prob(u, p_mean, p_log_std), -20.0, 10.0)
        return kl_reg, jnp.mean(-log_p)
    q_sg = jax.lax.stop_gradient((skill.mean, skill.log_std))
    return kl_reg, jnp.mean(kl_tanh_gaussians(*q_sg, p_mean, p_log_std))


def normal_kl(mean_p, log_std_p, mean_q, log_std_q) -> jax.Array:
    """Per-dimension KL(N_p || N_q) of diagonal Gaussians, [..., Z] (its sum over the last
    axis is nets.kl_tanh_gaussians)."""
    var_p, var_q = jnp.exp(2 * log_std_p), jnp.exp(2 * log_std_q)
    return log_std_q - log_std_p + (var_p + (mean_p - mean_q) ** 2) / (2 * var_q) - 0.5


# ---------------------------------------------------------------- L_contrastive
def _unit(x: jax.Array, cfg) -> jax.Array:
    if cfg.loss.similarity == "cosine":
        return x * jax.lax.rsqrt(jnp.maximum(jnp.sum(x * x, -1, keepdims=True), 1e-12))
    return x


def _as_logit_phi(phi: jax.Array, cfg) -> jax.Array:
    phi = _unit(phi, cfg)
    return phi if cfg.loss.nce_temperature == 1.0 else phi / cfg.loss.nce_temperature


def phi_logit_rep(params, obs: jax.Array, z: jax.Array, cfg) -> jax.Array:
    """phi(s, z) as the logits use it: unit length for "cosine", divided by tau, so that
    <phi_logit_rep, psi_logit_rep> is the NCE logit (relabel uses the same two)."""
    return _as_logit_phi(apply(cfg, params, "skill_state_rep", obs, z), cfg)


def psi_logit_rep(params, obs: jax.Array, cfg) -> jax.Array:
    """psi(s') as the logits use it (unit length for "cosine")."""
    return _unit(apply(cfg, params, "state_rep", obs), cfg)


def contrastive_logits(params, batch: SkillBatch, skill: Skill, cfg) -> jax.Array:
    """[B, B] logits f(s_t^i, z^i, s^j) / tau: the diagonal holds positives, the rest negatives
    (phi and psi from one `contrastive_reps` call: one fused program under cfg.model.fused_heads)."""
    phi, psi = apply(cfg, params, "contrastive_reps", batch.key_states[:, 0], skill.z,
                     batch.positive_state)
    return _as_logit_phi(phi, cfg) @ _unit(psi, cfg).T


def episode_negative_logits(params, batch: SkillBatch, skill: Skill, cfg) -> jax.Array:
    """[B, M] logits of window i against its own same-episode negatives."""
    phi = phi_logit_rep(params, batch.key_states[:, 0], skill.z, cfg)
    return jnp.einsum("br,bmr->bm", phi, psi_logit_rep(params, batch.negative_states, cfg))


def nce_binary_loss(logits: jax.Array, extra: jax.Array | None = None,
                    extra_mask: jax.Array | None = None) -> jax.Array:
    """-log s(f_ii) - mean over row i's negatives of log(1 - s(f)), averaged over rows i.

    Row i's negatives are f_ij, j != i, and (if given) the extra logits [B, M] where
    extra_mask [B, M] is 1: mean over (B - 1 + sum_m extra_mask) negatives.
    """
    b = logits.shape[0]
    eye = jnp.eye(b, dtype=bool)
    positive = -jax.nn.log_sigmoid(jnp.diagonal(logits))
    in_batch = jnp.sum(jnp.where(eye, 0.0, jax.nn.log_sigmoid(-logits)), -1)
    if extra is None:
        return jnp.mean(positive + -in_batch / (b - 1))
    more = jnp.sum(extra_mask * jax.nn.log_sigmoid(-extra), -1)
    return jnp.mean(positive - (in_batch + more) / (b - 1 + jnp.sum(extra_mask, -1)))


def contrastive_terms(params, batch: SkillBatch, skill: Skill, cfg):
    """L_contrastive = lambda_CL * [ -log sigma(f(s_t, z, s_{t+b}))
                                     - mean_{j != i} log(1 - sigma(f(s_t, z, s^-_j))) ]  (eq. 4)

    Negatives (eq. 3) are in-batch: for window i, the positive states s_{t_j+b_j} of the
    other windows j != i, i.e. states of other skills' trajectories. With
    cfg.loss.episode_negatives = M > 0, also M states of window i's own episode past its end
    (data.dataset.episode_negative_index); the negative term is the mean over all valid
    negatives of the row (B - 1 in-batch + the unmasked episode ones). The logit is
    f / cfg.loss.nce_temperature (1 = the paper's f); cfg.loss.similarity = "cosine" uses unit-length
    phi and psi (f in [-1, 1], the logit in [-1/tau, 1/tau]). Relabel compares the same
    logit with eps (relabel.py), so eps is a log-odds threshold.
    """
    logits = contrastive_logits(params, batch, skill, cfg)
    eye = jnp.eye(logits.shape[0], dtype=bool)
    metrics = {"sim_positive": jnp.mean(jnp.diagonal(logits)),
               "sim_negative": jnp.sum(jnp.where(eye, 0.0, logits)) / jnp.sum(~eye),
               "contrastive_acc": jnp.mean(jnp.argmax(logits, -1) == jnp.arange(logits.shape[0]))}
    if cfg.loss.episode_negatives > 0:
        extra, mask = episode_negative_logits(params, batch, skill, cfg), batch.negative_mask
        nce = nce_binary_loss(logits, extra, mask)
        count = jnp.maximum(jnp.sum(mask), 1.0)
        # the positive against its own episode's negatives: does f rank s_{t+b} first?
        beats = jnp.all((extra < jnp.diagonal(logits)[:, None]) | (mask == 0), -1)
        metrics.update(sim_episode_negative=jnp.sum(mask * extra) / count,
                       episode_negative_acc=jnp.mean(beats),
                       episode_negative_valid=jnp.mean(mask))
    else:
        nce = nce_binary_loss(logits)
    metrics["nce"] = nce
    weight = cfg.loss.lambda_cl if cfg.loss.use_contrastive else 0.0
    return weight * nce, metrics


# ---------------------------------------------------------------- L_target
def state_encoder_params(params) -> dict:
    """E's part of the model's variables ({"params": {"state_encoder_*": ...}}): what the
    EMA target encoder keeps. A partial variables dict, enough for `apply(...,
    "state_encoder", ...)`."""
    return {"params": {k: v for k, v in params["params"].items()
                       if k.startswith("state_encoder")}}


def target_terms(params, batch: SkillBatch, skill: Skill, cfg, target_params=None):
    """L_target = lambda_RE ||s_t - O(E(s_t))||^2 + lambda_ST ||T(E(s_t), z) - E'(s_{t+H})||^2
    (eq. 5); ||.||^2 is the squared L2 norm summed over dimensions, averaged over the batch.

    E' is cfg.model.target_encoder's reading of E: "online" (default) the trained E with its
    gradient, as the paper writes it (no sg); "stop_grad" the same values without gradient;
    "ema" an exponential moving average of E's parameters without gradient, as SkiMo's
    consistency loss (skimo_agent.py `_pretrain`: `model_target.encoder` under no_grad,
    soft-copied with tau 0.99 every 2 updates, config/algo/skimo.yaml); `target_params`
    are the EMA encoder's variables (`state_encoder_params` shape), needed for "ema" only.
    The latent error is summed over the state_latent dims (cfg.loss.target_reduction="sum", the
    paper's ||.||^2) or averaged ("mean", SkiMo's `mse(...).mean(dim=1)`). The metric
    `latent_norm` (mean ||E(s_t)||_2) shows whether E shrinks its outputs (docs/extraction.md).
    With cfg.loss.skill_sequence > 1 the batch holds rows of consecutive skills: SkiMo's
    form, `sequence_target_terms`.
    """
    if cfg.loss.skill_sequence > 1:
        return sequence_target_terms(params, batch, skill, cfg, target_params)
    s_t = batch.key_states[:, 0]
    if cfg.model.target_encoder == "ema":
        h_t, h_online = apply(cfg, params, "state_encoder", s_t), None
    else:
        both = apply(cfg, params, "state_encoder", jnp.stack([s_t, batch.target_state]))
        h_t, h_online = both[0], both[1]
    h_target = target_latents(target_params, batch.target_state, h_online, cfg)
    decoded, pred = apply(cfg, params, "target_heads", h_t, skill.z)   # O(h_t), T(h_t, z)
    recon = jnp.mean(jnp.sum((s_t - decoded) ** 2, -1))
    reduce = jnp.sum if cfg.loss.target_reduction == "sum" else jnp.mean
    target = jnp.mean(reduce((pred - h_target) ** 2, -1))
    loss = cfg.loss.lambda_re * recon + cfg.loss.lambda_st * target
    return loss, {"reconstruction": recon, "target_prediction": target,
                  "latent_norm": jnp.mean(jnp.linalg.norm(h_t, axis=-1))}


def target_latents(target_params, states, h_online, cfg):
    """E'(states) as cfg.model.target_encoder reads it: `h_online` (= E(states), the online
    encoder's; None for "ema") with its gradient, without it, or the EMA encoder's."""
    if cfg.model.target_encoder == "online":
        return h_online
    if cfg.model.target_encoder == "ema":
        if target_params is None:
            raise ValueError("target_encoder='ema' needs the EMA encoder's target_params "
                             "(extraction.dcsl.train.TrainState.target_params)")
        h_online = apply(cfg, target_params, "state_encoder", states)
    return jax.lax.stop_gradient(h_online)


def sequence_target_terms(params, batch: SkillBatch, skill: Skill, cfg, target_params=None):
    """SkiMo's skill-dynamics loss over rows of L = cfg.loss.skill_sequence consecutive skills
    (clvrai/skimo skimo_agent.py `_pretrain`); the batch's B * L windows are row-major
    (data.dataset.sample_batch), the boundary states s_t, s_{t+H}, ..., s_{t+LH}:

      lambda_RE * mean over the L + 1 boundary states of ||s - O(E(s))||^2
    + lambda_ST * mean_rows sum_{l < L} rho^l ||T(...T(E(s_t), z_0)..., z_l) - E'(s_{t+(l+1)H})||^2

    The latent rollout starts from E(s_t) and feeds T its own predictions (SkiMo's
    `h = h_next_pred`); E' and the latent reduction are cfg.model.target_encoder /
    cfg.loss.target_reduction as in `target_terms`, rho^l = cfg.loss.target_rho ** l.
    """
    L, d = cfg.loss.skill_sequence, batch.key_states.shape[-1]
    starts = batch.key_states[:, 0].reshape(-1, L, d)
    last = batch.target_state.reshape(-1, L, d)[:, -1:]
    boundaries = jnp.concatenate([starts, last], 1)                       # [B, L + 1, D]
    h = apply(cfg, params, "state_encoder", boundaries)
    online = None if cfg.model.target_encoder == "ema" else h[:, 1:]
    targets = target_latents(target_params, boundaries[:, 1:], online, cfg)
    recon = jnp.mean(jnp.sum((boundaries - apply(cfg, params, "obs_decoder", h)) ** 2, -1))
    z = skill.z.reshape(-1, L, skill.z.shape[-1])
    reduce = jnp.sum if cfg.loss.target_reduction == "sum" else jnp.mean
    pred, consistency = h[:, 0], 0.0
    for l in range(L):
        pred = apply(cfg, params, "target_predictor", pred, z[:, l])
        consistency = consistency + cfg.loss.target_rho ** l * reduce((pred - targets[:, l]) ** 2, -1)
    target = jnp.mean(consistency)
    loss = cfg.loss.lambda_re * recon + cfg.loss.lambda_st * target
    return loss, {"reconstruction": recon, "target_prediction": target,
                  "latent_norm": jnp.mean(jnp.linalg.norm(h[:, 0], axis=-1))}


# ---------------------------------------------------------------- public losses
def _single(terms):
    def loss_fn(params, batch: SkillBatch, rng: jax.Array, cfg, **kwargs):
        return terms(params, batch, encode_skill(params, batch, rng, cfg), cfg, **kwargs)
    loss_fn.__name__ = terms.__name__.replace("_terms", "_loss")
    loss_fn.__doc__ = f"`{terms.__name__}` with z sampled from q using `rng`."
    return loss_fn


embedding_loss = _single(embedding_terms)
contrastive_loss = _single(contrastive_terms)
target_loss = _single(target_terms)


def total_loss(params, batch: SkillBatch, rng: jax.Array, cfg, target_params=None):
    """L_total with one skill sample shared by the three terms (`target_params`: the EMA
    state encoder's variables, for cfg.model.target_encoder="ema")."""
    skill = encode_skill(params, batch, rng, cfg)
    metrics = {}
    total = 0.0
    for name, terms in (("embedding", embedding_terms), ("contrastive", contrastive_terms),
                        ("target", functools.partial(target_terms,
                                                     target_params=target_params))):
        loss, m = terms(params, batch, skill, cfg)
        total = total + loss
        metrics[f"loss_{name}"] = loss
        metrics.update(m)
    metrics["loss_total"] = total
    metrics["skill_std"] = jnp.mean(jnp.exp(skill.log_std))
    return total, metrics
