"""THE method table: DCSL, its ablations and the paper's baselines, one row each.

A row names its skill model, skill length rule and execution rule, and the Config fields
(and, for BC, the downstream settings) that make it; `presets.get_config(preset,
method=name)` applies it, the one place configs are made; the Config class does not read
it. A leaf like tasks.py (imports only the task table). Where each value comes from: the comments, and docs/baselines.md.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from dcsl_jax.tasks import TASKS

H = 10   # the paper: "the predefined skill length for the baseline methods and the
         # initial skill length for DCSL were set to 10"; SPiRL n_rollout_steps, SkiMo
         # skill_horizon (configs cited in the rows)


@dataclass(frozen=True)
class Method:
    """One method. `length`: "relabel" (DCSL's H_t, relabeled every T_relabel) or "fixed"
    (every skill H steps long: no relabel, delta_min = init_length = H, so every window
    and every valid start is exactly H). `execution` (Config.relabel.execution, read by SkillSet):
    "target" (until O(T(E(s0), z)) is reached, or delta_max steps) or "fixed" (exactly H
    low-level steps, or to the episode's end). `fields`: Config fields ("group.field") for every task;
    `by_family`: fields where the references' maze and kitchen configs differ (`family`);
    `downstream`: DownstreamConfig fields the method fixes."""
    model: str                      # which skill model: dcsl | spirl | skimo | bc
    length: str                     # "relabel" | "fixed"
    execution: str                  # "target" | "fixed"
    summary: str
    fields: dict = field(default_factory=dict)
    by_family: dict = field(default_factory=dict)
    downstream: dict = field(default_factory=dict)


_OFF_TARGET = {"loss.lambda_re": 0.0, "loss.lambda_st": 0.0}   # no E / O / T loss (untrained, unused)

# SPiRL's closed-loop skill VAE (clvrai/spirl spirl/models/closed_loop_spirl_mdl.py
# ClSPiRLMdl, on spirl/models/skill_prior_mdl.py SkillPriorMdl):
#   q(z | a_0..a_{H-1}, s_0..s_{H-1}): `_run_inference` runs an LSTM over cat(actions,
#     states[:-1]) and reads its last output           -> skill_encoder="actions"
#   reconstruction: NLL of a unit-variance Gaussian (`log_sigma` fixed at 0), `.mean()`
#     over batch, steps and action dims, weight reconstruction_mse_weight = 1; its
#     gradient is that of 0.5 x the mean squared error -> bc_loss="mse", lambda_bc=0.5
#   KL(q || N(0, I)): `.mean()` over batch and latent dims -> kl_reduction="mean", beta =
#     kl_div_weight: 1e-2 (configs/skill_prior_learning/maze/hierarchical_cl/conf.py),
#     5e-4 (.../kitchen/hierarchical_cl/conf.py)
#   learned prior p(z | s_0): nll_prior_train=True: NLL of the detached posterior sample,
#     log-prob summed over dims, clamped to [-20, 10], weight 1 -> prior_loss="nll"
#   spirl/train.py: batch_size 128, lr 1e-3, optimizer "radam"
_SPIRL = {"model.skill_encoder": "actions", "loss.bc_loss": "mse", "loss.lambda_bc": 0.5,
          "loss.kl_reduction": "mean", "loss.prior_loss": "nll", "loss.lambda_sp": 1.0,
          "loss.use_contrastive": False, **_OFF_TARGET, "train.batch_size": 128,
          "train.lr": 1e-3, "train.optimizer": "radam", "relabel.delta_max": H}

# SkiMo's joint skill + skill-dynamics pre-training (clvrai/skimo skimo_agent.py
# SkiMoAgent._pretrain; config/algo/skimo.yaml, config/skimo_{maze,kitchen}.yaml; rolf =
# youngwoon/robot-learning rolf/networks/tdmpc_model.py, dreamer.py, distributions.py):
#   skills: n_skill = 10 consecutive skills of skill_horizon = 10 steps per row
#     -> skill_sequence=10 (batch_size counts rows: pretrain.batch_size 512)
#   q: maze lstm: false = DenseDecoderTanh on cat(a_0..a_{H-1}, E_ll(s_0)) -> "actions_mlp";
#     kitchen lstm: true = LSTMEncoder over cat(a_t, E_ll(s_t)) -> "actions"
#   BC: MSE of the decoder's mean, `.mean()`, scalars.ll_actor = 2 (skimo_{maze,kitchen})
#   KL(q || tanh N(0, I)): mc_kl summed over dims, scalars.encoder_kl = 1e-4
#   prior: KL(sg(q) || p), scalars.hl_actor = 1
#   model loss (its gradient scaled by 1 / n_skill through a hook, folded in here):
#     consistency scalars.consistency 2 / 10 = 0.2 on sum_l rho^l mean_dims(T^l - E'(s))^2,
#     rho 0.5, E' the EMA encoder (target_update_tau 0.99, target_update_freq 2 = the
#     Config defaults of target_ema_*); reconstruction scalars.hl_model 1 / 10 of a
#     Gaussian NLL over the n_skill + 1 boundary states, read with unit std: 0.5 / 10
#   E: rolf Encoder, an MLP -> state_encoder="mlp"; joint_lr 1e-3, grad_clip 100
_SKIMO = {"loss.bc_loss": "mse", "loss.lambda_bc": 2.0, "loss.beta": 1e-4,
          "loss.lambda_sp": 1.0, "loss.use_contrastive": False, "loss.skill_sequence": 10,
          "loss.target_rho": 0.5, "model.target_encoder": "ema",
          "loss.target_reduction": "mean", "loss.lambda_st": 0.2, "loss.lambda_re": 0.05,
          "model.state_encoder": "mlp", "train.batch_size": 512, "train.lr": 1e-3,
          "train.grad_clip": 100.0, "relabel.delta_max": H}

# BC (the paper's Pomerleau 1988 baseline): pi(a | s) regressed on every (s_t, a_t) pair,
# no skill: skill_encoder="none" (the decoder sees s only, z is ignored). Windows of 2
# pairs (the shortest the sampler draws), so every pair of an episode but its last
# weighs the same. Downstream: the greedy flat policy on the fixed evaluation episodes;
# the row fixes one chunk of 16 episodes without updates before that evaluation.
_BC = {"model.skill_encoder": "none", "loss.bc_loss": "mse", "loss.lambda_bc": 1.0,
       "loss.beta": 0.0, "loss.lambda_sp": 0.0, "loss.use_contrastive": False, **_OFF_TARGET,
       "model.num_key_states": 2, "relabel.init_length": 2, "relabel.delta_min": 2,
       "relabel.delta_max": 2}
_BC_DOWNSTREAM = dict(updates_per_episode=0, episodes=16, num_envs=16, eval_every=16)

METHODS: dict[str, Method] = {
    "dcsl": Method("dcsl", "relabel", "target", "DCSL (the paper's defaults)"),
    # fixed H = 10 for training; executed as DCSL's (until the target, cap delta_max 30)
    "dcsl-norelabel": Method("dcsl", "fixed", "target", "DCSL w/o relabeling: H = 10"),
    "dcsl-nosim": Method("dcsl", "fixed", "target",
                         "DCSL w/o similarity: no L_contrastive, so no relabeling (H = 10)",
                         fields={"loss.use_contrastive": False}),
    "dcsl-k10": Method("dcsl", "relabel", "target", "10 key states, delta_min = 10",
                       fields={"model.num_key_states": 10, "relabel.delta_min": 10}),
    **{f"dcsl-eps-{'m' if eps < 0 else ''}{abs(eps)}": Method(   # dcsl-eps-m30: eps = -30
        "dcsl", "relabel", "target", f"relabeling threshold eps = {eps}",
        fields={"relabel.eps": float(eps)}) for eps in (-30, -5, 0, 5, 30)},
    "spirl": Method("spirl", "fixed", "fixed", "SPiRL, closed-loop skill decoder (H = 10)",
                    fields=_SPIRL, by_family={"maze": {"loss.beta": 1e-2},
                                              "kitchen": {"loss.beta": 5e-4}}),
    "skimo": Method("skimo", "fixed", "fixed", "SkiMo: skills + skill dynamics (H = 10)",
                    fields=_SKIMO, by_family={"maze": {"model.skill_encoder": "actions_mlp"},
                                              "kitchen": {"model.skill_encoder": "actions"}}),
    "bc": Method("bc", "fixed", "fixed", "behaviour cloning: a flat policy pi(a | s)",
                 fields=_BC, downstream=_BC_DOWNSTREAM),
}
DEFAULT_METHOD = "dcsl"


def family(task: str) -> str:
    """Which reference config a task takes where SPiRL's / SkiMo's differ: their "maze"
    for navigation (pointmaze, antmaze), their "kitchen" for manipulation (kitchen and
    Meta-World, for which neither publishes a config)."""
    env = TASKS[task].env
    return "maze" if env.startswith(("pointmaze", "antmaze")) else "kitchen"


def get_method(name: str) -> Method:
    try:
        return METHODS[name]
    except KeyError:
        raise ValueError(f"unknown method {name!r}; known: {', '.join(METHODS)}") from None


def method_fields(name: str, task: str) -> dict:
    """The Config fields of method `name` on `task`, dotted ("relabel.delta_min"; what
    get_config applies over the task's preset): the length rule, the execution rule, the
    row's fields, its family's."""
    m = get_method(name)
    rule = ({"relabel.use_relabel": False, "relabel.init_length": H, "relabel.delta_min": H}
            if m.length == "fixed" else {})
    return {**rule, "relabel.execution": m.execution, **m.fields,
            **m.by_family.get(family(task), {}), "method": name}


__all__ = ["Method", "METHODS", "DEFAULT_METHOD", "H", "family", "get_method", "method_fields"]
