"""Configuration: one frozen dataclass, and PRESETS = the paper's hyperparameter table.

`Config` is hashable, so it is passed as a *static* argument to every jitted function
(`jax.jit(f, static_argnames="cfg")`). Changing a field recompiles; nothing else does.

The values of the paper's table (appendix C.2) are the defaults. Every decision the paper
leaves open is a field here with a comment naming the choice; the docstrings of the code
that uses a field say why.
"""
from __future__ import annotations

import argparse
import ast
import dataclasses
import json
from dataclasses import dataclass

from dcsl_jax.tasks import BACKENDS, DEFAULT_TASK, TASKS, preset_fields

SKILL_ENCODERS = ("lstm", "mlp", "actions", "actions_mlp", "none")
ACTION_ENCODERS = ("actions", "actions_mlp")   # q over the action sequence (baselines)


@dataclass(frozen=True)
class Config:
    # --- which data -------------------------------------------------------------------
    env: str = "pointmaze-medium"
    obs_dim: int = 4                      # after obs_slice; checked against the dataset
    action_dim: int = 2
    obs_slice: int | None = None          # keep obs[:obs_slice] (kitchen 30, pick-place 18)
    minari_obs_keys: tuple[str, ...] = ("observation",)   # dict-obs keys, concatenated in order
    generator: str | None = "pointmaze-medium"            # offline generator when no file is given
    generator_episodes: int | None = None                  # None = the generator's default
    generator_backend: str | None = None                   # None/"mujoco": plain MuJoCo (CPU);
                                                           # "mjx": batched MJX (antmaze, GPU)

    # --- the paper's hyperparameter table -----------------------------------------------
    batch_size: int = 256
    steps: int = 100_000
    skill_dim: int = 5
    init_length: int = 10                 # initial skill length H
    relabel_every: int = 20_000           # T_relabel
    eps: float = 0.0                      # relabeling threshold epsilon
    delta_min: int = 4
    delta_max: int = 30
    lambda_bc: float = 2.0
    lambda_sp: float = 1.0
    lambda_cl: float = 1.0
    lambda_re: float = 1.0
    lambda_st: float = 2.0
    # beta is "small" in the paper, no value given; SPiRL's 5e-4 (which the paper builds on).
    beta: float = 5e-4
    lr: float = 3e-4
    termination_dims: tuple[int, ...] = (0, 1)
    termination_threshold: float = 0.1

    # --- networks (appendix C.1) --------------------------------------------------------
    hidden: int = 256                     # q, pi, p, O, T: "4-layer MLP, hidden 256, ELU"
    mlp_layers: int = 4                   # "n-layer" = n Dense layers (n-1 hidden + output)
    rep_hidden: int = 128                 # phi, psi: "2-layer MLP, hidden 128, ReLU"
    rep_layers: int = 2
    rep_dim: int = 16
    state_latent: int = 128               # E: "LSTM, hidden 128"
    # q's input: "lstm" (sec. 4.1: LSTM over the key states) | "mlp" (appendix: 4-layer MLP
    # on them) | "actions" (SPiRL's closed-loop q: LSTM over (a_t, s_t), t < H; clvrai/spirl
    # closed_loop_spirl_mdl.py) | "actions_mlp" (SkiMo's maze q: MLP on (a_0..a_{H-1},
    # s_0); clvrai/skimo skimo_agent.py, skimo_maze.yaml lstm: false) | "none" (BC: no
    # skill, the decoder sees s only). The action encoders need fixed lengths (below).
    skill_encoder: str = "lstm"
    state_encoder: str = "lstm_cell"      # "lstm_cell" (one LSTM step) | "mlp"
    log_std_min: float = -5.0
    log_std_max: float = 2.0

    # --- decisions the paper leaves open (see losses.py / data/dataset.py) ---------------
    bc_scope: str = "window"              # "window": every step t..t+H_t-1 | "key_states"

    # --- ablation switches ---------------------------------------------------------------
    use_relabel: bool = True              # False = fixed-length skills ("w/o relabel")
    use_contrastive: bool = True          # False = no L_contrastive ("w/o sim"); needs
                                          # use_relabel=False (checked below)
    num_key_states: int = 4               # 4 in the paper; 10 in its key-state ablation

    # --- readings: L_target's target, BC loss, observation normalisation -------------
    # L_target's target E(s_{t+H}): "online" (the default: the trained E, gradient flows, the
    # paper writes no sg) | "stop_grad" (the online E, no gradient) | "ema" (SkiMo: an EMA
    # copy of E's params, no gradient; tau and every-k from clvrai/skimo
    # config/algo/skimo.yaml target_update_tau 0.99, target_update_freq 2).
    target_encoder: str = "online"
    target_reduction: str = "sum"         # ||T(E(s),z) - E(s')||^2 over latent dims: "sum" |
                                          # "mean" (SkiMo's consistency loss)
    target_ema_tau: float = 0.99          # target <- tau * target + (1 - tau) * E
    target_ema_every: int = 2             # ... after every k-th update
    bc_loss: str = "nll"                  # "nll": Gaussian -log pi | "mse": SkiMo's MSE of
                                          # the decoder's mean, averaged over action dims
    obs_norm: bool = False                # normalise states by the dataset's mean / std
    obs_norm_min_std: float = 1e-2        # floor on that std (raw units)
    # --- lengths: contrastive negatives, NCE temperature, relabel stats ----------------
    # Same-episode negatives (losses.py, data/dataset.py): M states of the window's own
    # episode beyond it, s_{t+H_t-1+k} with k ~ U{1..episode_negative_gap}, masked where
    # that leaves the episode. 0 = off (only in-batch negatives: the paper's "states of
    # other skill trajectories", read as the other windows' s_{t+b}).
    episode_negatives: int = 0
    episode_negative_gap: int = 30
    # NCE logits f / tau (1.0 = the paper's plain f). Relabel compares the same logit to eps.
    nce_temperature: float = 1.0
    # f(s, z, s'): "dot" = <phi, psi> (the paper); "cosine" = <phi, psi> / (|phi| |psi|).
    similarity: str = "dot"
    # Relabel statistics (relabel.relabel_stats): a fixed probe of starts, f looked at
    # for alpha = 1..relabel_probe_horizon (the first alpha with f <= eps).
    relabel_probe: int = 2048
    relabel_probe_horizon: int = 120

    # --- baselines (extraction/methods.py sets them per method; docs/baselines.md) ------
    method: str = "dcsl"                  # the row of extraction/methods.py it was made
                                          # from (get_config); config.json records it
    # Skill execution downstream (SkillSet): "target" = until O(T(E(s0), z)) is reached or
    # delta_max steps (DCSL, sec. 4.3) | "fixed" = exactly init_length steps (SPiRL, SkiMo:
    # spirl/configs/hrl/maze/spirl_cl/conf.py hl_interval = n_rollout_steps), or the
    # episode's end.
    execution: str = "target"
    # The beta term's KL(q || N(0, I)) over latent dims: "sum" (the KL of the vector; DCSL,
    # SkiMo's mc_kl) | "mean" (SPiRL's KLDivLoss `.mean()`, spirl/modules/losses.py).
    kl_reduction: str = "sum"
    # The skill prior's fit to sg(q): "kl" = KL(sg(q) || p) (DCSL eq. 2, SkiMo) | "nll" =
    # -log p(sg(u)) of q's pre-tanh sample, log-prob clamped to [-20, 10] (SPiRL:
    # skill_prior_mdl.py nll_prior_train=True, variational_inference.py).
    prior_loss: str = "kl"
    # Consecutive skills per sampled row (SkiMo n_skill = 10): L_target becomes SkiMo's
    # consistency over the latent rollout T(...T(E(s_t), z_0)..., z_l) against E'(s_{t+(l+1)H})
    # weighted target_rho^l, and O reconstructs the L + 1 boundary states (losses.py).
    # 1 = DCSL's single skill. > 1 needs fixed lengths; batch_size then counts rows.
    skill_sequence: int = 1
    target_rho: float = 0.5               # skimo.yaml scalars.rho (skill_sequence > 1 only)
    optimizer: str = "adam"               # "adam" (the paper) | "radam" (spirl/train.py)
    grad_clip: float | None = None        # global-norm clip (SkiMo skimo.yaml grad_clip 100)

    # --- engineering ---------------------------------------------------------------------
    seed: int = 0
    # Train steps per jitted host call (one lax.scan). Results do not depend on it: the
    # chunk only sets how often metrics are logged and the host is visited.
    scan_steps: int = 100
    relabel_chunk: int = 65536            # states per lax.map chunk in relabel
    # Speed switches that leave the math unchanged (Adam is elementwise, so one flat
    # vector gives the same update; unrolling only changes the loop structure).
    flat_optimizer: bool = True           # optax.flatten: Adam on one vector, fewer kernels
    scan_unroll: int = 1                  # lax.scan(unroll=...) of the train chunk
    # --- single-seed speed ---
    # Same parameters and layout, fewer kernels (model.py / nets.py fast paths; tested
    # equal to the default path to float tolerance). Off by default: what they gain is
    # measured per device (docs/benchmarks.md, "Speed levers").
    fused_lstm: bool = False              # LSTM input projections in one matmul, no
                                          # recurrent matmul of the zero carry
    fused_heads: bool = False             # O(h)+T(h,z), phi(s,z)+psi(s') as stacked MLPs
    flat_params: bool = False             # the train chunk carries the params as one flat
                                          # vector (needs flat_optimizer; dcsl/train.py)
    # Opt-in, changes the numbers: matmul operands in bf16, float32 accumulation and
    # everything else float32; applies wherever the model is applied with this Config.
    matmul_dtype: str = "float32"         # "float32" | "bfloat16"
    checkpoint_every: int = 10_000
    keep_checkpoints: int = 3

    def __post_init__(self):
        problems = []
        if not 1 <= self.delta_min <= self.init_length <= self.delta_max:
            problems.append("need 1 <= delta_min <= init_length <= delta_max")
        if self.num_key_states < 2:
            problems.append("num_key_states must be >= 2")
        if self.delta_min < self.num_key_states:
            problems.append("delta_min must be >= num_key_states (key states are distinct)")
        for name in ("batch_size", "steps", "scan_steps", "relabel_every", "relabel_chunk",
                     "checkpoint_every", "skill_dim"):
            if getattr(self, name) <= 0:
                problems.append(f"{name} must be > 0")
        if self.batch_size < 2:
            problems.append("batch_size must be >= 2 (in-batch negatives)")
        if self.skill_encoder not in SKILL_ENCODERS:
            problems.append(f"skill_encoder must be one of {SKILL_ENCODERS}")
        if self.state_encoder not in ("lstm_cell", "mlp"):
            problems.append("state_encoder must be 'lstm_cell' or 'mlp'")
        if self.bc_scope not in ("window", "key_states"):
            problems.append("bc_scope must be 'window' or 'key_states'")
        # readings
        if self.target_encoder not in ("online", "stop_grad", "ema"):
            problems.append("target_encoder must be 'online', 'stop_grad' or 'ema'")
        if self.target_reduction not in ("sum", "mean"):
            problems.append("target_reduction must be 'sum' or 'mean'")
        if not 0.0 <= self.target_ema_tau <= 1.0:
            problems.append("target_ema_tau must be in [0, 1]")
        if self.target_ema_every < 1:
            problems.append("target_ema_every must be >= 1")
        if self.bc_loss not in ("nll", "mse"):
            problems.append("bc_loss must be 'nll' or 'mse'")
        if not self.obs_norm_min_std > 0.0:
            problems.append("obs_norm_min_std must be > 0")
        if self.use_relabel and not self.use_contrastive:
            problems.append("use_contrastive=False needs use_relabel=False too: without "
                            "L_contrastive the similarity f stays at its random init and "
                            "relabeling would follow it; the 'w/o sim' ablation is "
                            "fixed-length skills (set use_relabel=False)")
        problems += self._baseline_problems()
        if self.flat_params and not self.flat_optimizer:
            problems.append("flat_params needs flat_optimizer=True (Adam on the flat vector)")
        if self.matmul_dtype not in ("float32", "bfloat16"):
            problems.append("matmul_dtype must be 'float32' or 'bfloat16'")
        if self.generator_backend not in (None,) + BACKENDS:
            problems.append(f"generator_backend must be None or one of {BACKENDS}")
        if any(d < 0 or d >= self.obs_dim for d in self.termination_dims):
            problems.append("termination_dims must index the observation")
        # lengths
        if self.episode_negatives < 0:
            problems.append("episode_negatives must be >= 0 (0 = in-batch negatives only)")
        if self.episode_negative_gap < 1:
            problems.append("episode_negative_gap must be >= 1 (k ~ U{1..gap} steps past the window)")
        if not self.nce_temperature > 0:
            problems.append("nce_temperature must be > 0")
        if self.similarity not in ("dot", "cosine"):
            problems.append("similarity must be 'dot' or 'cosine'")
        if self.relabel_probe < 1 or self.relabel_probe_horizon < 1:
            problems.append("relabel_probe and relabel_probe_horizon must be >= 1")
        if problems:
            raise ValueError("invalid Config: " + "; ".join(problems))

    def _baseline_problems(self) -> list[str]:
        choices = {"execution": ("target", "fixed"),
                   "kl_reduction": ("sum", "mean"), "prior_loss": ("kl", "nll"),
                   "optimizer": ("adam", "radam")}
        problems = [f"{name} must be one of {allowed}" for name, allowed in choices.items()
                    if getattr(self, name) not in allowed]
        if self.grad_clip is not None and not self.grad_clip > 0:
            problems.append("grad_clip must be None or > 0")
        if self.skill_sequence < 1:
            problems.append("skill_sequence must be >= 1")
        if not 0.0 < self.target_rho <= 1.0:
            problems.append("target_rho must be in (0, 1]")
        fixed = not self.use_relabel and self.delta_min == self.init_length
        needs = [what for what, on in (
            (f"skill_encoder={self.skill_encoder!r}", self.skill_encoder in ACTION_ENCODERS
             + ("none",)), (f"skill_sequence={self.skill_sequence}", self.skill_sequence > 1))
            if on]
        if needs and not fixed:
            problems.append(f"{' and '.join(needs)} need fixed-length skills: use_relabel="
                            "False and delta_min == init_length (every window H steps)")
        if self.skill_encoder == "none" and self.use_contrastive:
            problems.append("skill_encoder='none' (BC) has no skill to contrast: "
                            "use_contrastive=False")
        return problems

    @property
    def chunk_steps(self) -> int:
        """Steps per jitted call: divides relabel_every and checkpoint_every, so relabels and
        checkpoints fall on chunk ends; never more than the run's steps."""
        import math
        return min(math.gcd(self.scan_steps, self.relabel_every, self.checkpoint_every),
                   self.steps)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "Config":
        raw = json.loads(text)
        known = {f.name: f for f in dataclasses.fields(cls)}
        if raw.pop("target_stop_grad", False) and "target_encoder" not in raw:
            raw["target_encoder"] = "stop_grad"     # the bool of older config.json files
        kwargs = {}
        for key, value in raw.items():
            if key not in known:
                continue
            kwargs[key] = tuple(value) if isinstance(value, list) else value
        return cls(**kwargs)


def step_config(cfg: Config) -> Config:
    """`cfg` as the jitted programs take it (their static argument). The fields that only
    the host loop reads -- which seed to start from, how many steps, when to relabel /
    checkpoint, where the data comes from; the jitted step, chunk, relabel and length
    summary never look at them -- are set to fixed values, with steps = scan_steps =
    relabel_every = checkpoint_every = cfg.chunk_steps so the chunk length is kept. Two
    runs that differ only in the seed, the step count or the relabel / checkpoint cadence
    (at the same chunk length) then share one compiled train chunk."""
    c = cfg.chunk_steps
    return dataclasses.replace(cfg, seed=0, steps=c, scan_steps=c, relabel_every=c,
                               checkpoint_every=c, keep_checkpoints=1, generator=None,
                               generator_episodes=None, generator_backend=None)


# One row per task in dcsl_jax/tasks.py (env, generator, dims, termination, batch, skill
# dim); the values of the paper's table that are the same for every task are the defaults
# of Config above.
PRESETS: dict[str, dict] = {name: preset_fields(name) for name in TASKS}
DEFAULT_PRESET = DEFAULT_TASK


_TYPES = {"int": (int,), "float": (int, float), "bool": (bool,), "str": (str,),
          "None": (type(None),), "tuple": (tuple,), "dict": (dict,), "list": (list,)}


def _accepted(annotation: str):
    """The Python types a field annotation (a string: `from __future__ import
    annotations`) accepts, or None where it says Any or something this check does not
    read."""
    out = []
    for part in annotation.replace("Optional[", "None | ").rstrip("]").split("|"):
        name = part.strip().split("[")[0]
        if name not in _TYPES:
            return None
        out += _TYPES[name]
    return tuple(out)


def check_types(cls, values: dict, prefix: str = "") -> None:
    """Raise ValueError naming the first of `values` (field -> value) that is not of the
    type the dataclass `cls` declares for it (an int is a float too; a bool is not an
    int): a user's `--set key=value` is checked before anything runs or is written."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key, value in values.items():
        accepted = _accepted(str(fields[key].type)) if key in fields else None
        if accepted is None:
            continue
        if isinstance(value, bool) and bool not in accepted or not isinstance(value, accepted):
            raise ValueError(f"{prefix}{key}={value!r}: expected {fields[key].type}, got "
                             f"{type(value).__name__}")


def parse_override(text: str):
    """`"key=value"` -> (key, value): the value a Python literal where it parses as one
    (a list becomes a tuple), else the string; what `--set` takes (an argparse type: a
    malformed item raises argparse.ArgumentTypeError)."""
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--set expects key=value, got {text!r}")
    key, raw = text.split("=", 1)
    try:
        value = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        value = raw
    if isinstance(value, list):
        value = tuple(value)
    return key.strip(), value


def parse_variants(text: str) -> dict[str, dict]:
    """`"base:;ema:target_encoder=ema,obs_norm=True"` -> {"base": {}, "ema": {...}}: named
    sets of Config overrides (values parsed as by --set), for the experiment scripts. The
    names become run directories, so they are letters, digits, '.', '_' and '-'."""
    variants = {}
    for item in filter(None, (part.strip() for part in text.split(";"))):
        name, sep, body = item.partition(":")
        if not sep or not name.strip():
            raise ValueError(f"variant {item!r}: expected name:key=value,key=value")
        if not all(c.isalnum() or c in "._-" for c in name.strip()):
            raise ValueError(f"variant name {name.strip()!r}: use letters, digits, '.', '_', '-'")
        if name.strip() in variants:
            raise ValueError(f"variant {name.strip()!r} named twice")
        try:
            variants[name.strip()] = dict(parse_override(kv) for kv in filter(None, body.split(",")))
        except argparse.ArgumentTypeError as err:
            raise ValueError(f"variant {name.strip()!r}: {err}") from None
    return variants
