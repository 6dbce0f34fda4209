"""Configuration: `Config`, frozen dataclasses in groups by the paper's parts, and PRESETS
= the paper's hyperparameter table.

`Config` is hashable, so it is passed as a *static* argument to every jitted function
(`jax.jit(f, static_argnames="cfg")`). Changing a field recompiles; nothing else does.
A field is named by its group: `cfg.model.hidden`, `--set model.hidden=64`.

The values of the paper's table (appendix C.2) are the defaults. Every decision the paper
leaves open is a field here with a comment naming the choice; the docstrings of the code
that uses a field say why.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

from dcsl_jax.overrides import check_types
from dcsl_jax.tasks import BACKENDS, DEFAULT_TASK, TASKS, preset_fields

SKILL_ENCODERS = ("lstm", "mlp", "actions", "actions_mlp", "none")
ACTION_ENCODERS = ("actions", "actions_mlp")   # q over the action sequence (baselines)


@dataclass(frozen=True)
class DataConfig:
    """Which data, and how a state is read from it. The termination dims and threshold
    are here: they name observation dims of the task (appendix C.1), set per task with
    its layout; the skills' execution reads them (SkillSet), training does not."""
    env: str = "pointmaze-medium"
    obs_dim: int = 4                      # after obs_slice; checked against the dataset
    action_dim: int = 2
    obs_slice: int | None = None          # keep obs[:obs_slice] (kitchen 30, pick-place 18)
    minari_obs_keys: tuple[str, ...] = ("observation",)   # dict-obs keys, concatenated in order
    generator: str | None = "pointmaze-medium"            # offline generator when no file is given
    generator_episodes: int | None = None                  # None = the generator's default
    generator_backend: str | None = None                   # None/"mujoco": plain MuJoCo (CPU);
                                                           # "mjx": batched MJX (antmaze, GPU)
    termination_dims: tuple[int, ...] = (0, 1)
    termination_threshold: float = 0.1
    obs_norm: bool = False                # normalise states by the dataset's mean / std
    obs_norm_min_std: float = 1e-2        # floor on that std (raw units)


@dataclass(frozen=True)
class ModelConfig:
    """The networks (appendix C.1) and how they are applied."""
    skill_dim: int = 5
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
    # skill, the decoder sees s only). The action encoders need fixed lengths (relabel).
    skill_encoder: str = "lstm"
    state_encoder: str = "lstm_cell"      # "lstm_cell" (one LSTM step) | "mlp"
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    num_key_states: int = 4               # 4 in the paper; 10 in its key-state ablation
    # L_target's target E(s_{t+H}): "online" (the default: the trained E, gradient flows, the
    # paper writes no sg) | "stop_grad" (the online E, no gradient) | "ema" (SkiMo: an EMA
    # copy of E's params, no gradient; tau and every-k from clvrai/skimo
    # config/algo/skimo.yaml target_update_tau 0.99, target_update_freq 2).
    target_encoder: str = "online"
    target_ema_tau: float = 0.99          # target <- tau * target + (1 - tau) * E
    target_ema_every: int = 2             # ... after every k-th update
    # Same parameters and layout, fewer kernels (model.py / nets.py fast paths; tested
    # equal to the default path to float tolerance). Off by default: what they gain is
    # measured per device (docs/benchmarks.md, "Speed levers").
    fused_lstm: bool = False              # LSTM input projections in one matmul, no
                                          # recurrent matmul of the zero carry
    fused_heads: bool = False             # O(h)+T(h,z), phi(s,z)+psi(s') as stacked MLPs


@dataclass(frozen=True)
class LossConfig:
    """The training objective: the weights of the paper's table, and the readings the
    paper leaves open (see losses.py / data/dataset.py)."""
    lambda_bc: float = 2.0
    lambda_sp: float = 1.0
    lambda_cl: float = 1.0
    lambda_re: float = 1.0
    lambda_st: float = 2.0
    # beta is "small" in the paper, no value given; SPiRL's 5e-4 (which the paper builds on).
    beta: float = 5e-4
    bc_scope: str = "window"              # "window": every step t..t+H_t-1 | "key_states"
    use_contrastive: bool = True          # False = no L_contrastive ("w/o sim"); needs
                                          # relabel.use_relabel=False (checked in Config)
    target_reduction: str = "sum"         # ||T(E(s),z) - E(s')||^2 over latent dims: "sum" |
                                          # "mean" (SkiMo's consistency loss)
    bc_loss: str = "nll"                  # "nll": Gaussian -log pi | "mse": SkiMo's MSE of
                                          # the decoder's mean, averaged over action dims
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
    # 1 = DCSL's single skill. > 1 needs fixed lengths; train.batch_size then counts rows.
    skill_sequence: int = 1
    target_rho: float = 0.5               # skimo.yaml scalars.rho (skill_sequence > 1 only)


@dataclass(frozen=True)
class RelabelConfig:
    """Skill lengths: the initial H, the relabeling that changes it (sec. 4.2), and how
    long a skill runs when executed (sec. 4.3)."""
    init_length: int = 10                 # initial skill length H
    relabel_every: int = 20_000           # T_relabel
    eps: float = 0.0                      # relabeling threshold epsilon
    delta_min: int = 4
    delta_max: int = 30
    use_relabel: bool = True              # False = fixed-length skills ("w/o relabel")
    # Relabel statistics (relabel.relabel_stats): a fixed probe of starts, f looked at
    # for alpha = 1..relabel_probe_horizon (the first alpha with f <= eps).
    relabel_probe: int = 2048
    relabel_probe_horizon: int = 120
    relabel_chunk: int = 65536            # states per lax.map chunk in relabel
    # Skill execution downstream (SkillSet): "target" = until O(T(E(s0), z)) is reached or
    # delta_max steps (DCSL, sec. 4.3) | "fixed" = exactly init_length steps (SPiRL, SkiMo:
    # spirl/configs/hrl/maze/spirl_cl/conf.py hl_interval = n_rollout_steps), or the
    # episode's end.
    execution: str = "target"


@dataclass(frozen=True)
class TrainConfig:
    """The optimisation and the host loop: batch, steps, optimizer, seed, chunks,
    checkpoints, and the speed switches."""
    batch_size: int = 256
    steps: int = 100_000
    lr: float = 3e-4
    optimizer: str = "adam"               # "adam" (the paper) | "radam" (spirl/train.py)
    grad_clip: float | None = None        # global-norm clip (SkiMo skimo.yaml grad_clip 100)
    seed: int = 0
    # Train steps per jitted host call (one lax.scan). Results do not depend on it: the
    # chunk only sets how often metrics are logged and the host is visited.
    scan_steps: int = 100
    # Speed switches that leave the math unchanged (Adam is elementwise, so one flat
    # vector gives the same update; unrolling only changes the loop structure).
    flat_optimizer: bool = True           # optax.flatten: Adam on one vector, fewer kernels
    scan_unroll: int = 1                  # lax.scan(unroll=...) of the train chunk
    flat_params: bool = False             # the train chunk carries the params as one flat
                                          # vector (needs flat_optimizer; dcsl/train.py)
    # Opt-in, changes the numbers: matmul operands in bf16, float32 accumulation and
    # everything else float32; applies wherever the model is applied with this Config.
    matmul_dtype: str = "float32"         # "float32" | "bfloat16"
    checkpoint_every: int = 10_000
    keep_checkpoints: int = 3


# group name -> its dataclass, in the order config.json lists them
GROUPS = {"data": DataConfig, "model": ModelConfig, "loss": LossConfig,
          "relabel": RelabelConfig, "train": TrainConfig}
# every leaf field -> the group that holds it (leaf names are unique across groups)
GROUP_OF = {f.name: group for group, cls in GROUPS.items() for f in dataclasses.fields(cls)}


@dataclass(frozen=True)
class Config:
    """One extraction run's settings, in groups by the paper's parts: `data`, `model`,
    `loss`, `relabel` (skill lengths), `train`; `method` is the run's identity."""
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    relabel: RelabelConfig = field(default_factory=RelabelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    method: str = "dcsl"                  # the row of extraction/methods.py it was made
                                          # from (get_config); config.json records it

    def __post_init__(self):
        problems = []
        if not 1 <= self.relabel.delta_min <= self.relabel.init_length <= self.relabel.delta_max:
            problems.append("need 1 <= delta_min <= init_length <= delta_max")
        if self.model.num_key_states < 2:
            problems.append("num_key_states must be >= 2")
        if self.relabel.delta_min < self.model.num_key_states:
            problems.append("delta_min must be >= num_key_states (key states are distinct)")
        for name in ("batch_size", "steps", "scan_steps", "relabel_every", "relabel_chunk",
                     "checkpoint_every", "skill_dim"):
            if getattr(getattr(self, GROUP_OF[name]), name) <= 0:
                problems.append(f"{name} must be > 0")
        if self.train.batch_size < 2:
            problems.append("batch_size must be >= 2 (in-batch negatives)")
        if self.model.skill_encoder not in SKILL_ENCODERS:
            problems.append(f"skill_encoder must be one of {SKILL_ENCODERS}")
        if self.model.state_encoder not in ("lstm_cell", "mlp"):
            problems.append("state_encoder must be 'lstm_cell' or 'mlp'")
        if self.loss.bc_scope not in ("window", "key_states"):
            problems.append("bc_scope must be 'window' or 'key_states'")
        # readings
        if self.model.target_encoder not in ("online", "stop_grad", "ema"):
            problems.append("target_encoder must be 'online', 'stop_grad' or 'ema'")
        if self.loss.target_reduction not in ("sum", "mean"):
            problems.append("target_reduction must be 'sum' or 'mean'")
        if not 0.0 <= self.model.target_ema_tau <= 1.0:
            problems.append("target_ema_tau must be in [0, 1]")
        if self.model.target_ema_every < 1:
            problems.append("target_ema_every must be >= 1")
        if self.loss.bc_loss not in ("nll", "mse"):
            problems.append("bc_loss must be 'nll' or 'mse'")
        if not self.data.obs_norm_min_std > 0.0:
            problems.append("obs_norm_min_std must be > 0")
        if self.relabel.use_relabel and not self.loss.use_contrastive:
            problems.append("loss.use_contrastive=False needs relabel.use_relabel=False "
                            "too: without L_contrastive the similarity f stays at its random init and "
                            "relabeling would follow it; the 'w/o sim' ablation is "
                            "fixed-length skills (set relabel.use_relabel=False)")
        problems += self._baseline_problems()
        if self.train.flat_params and not self.train.flat_optimizer:
            problems.append("train.flat_params needs train.flat_optimizer=True (Adam on the "
                            "flat vector)")
        if self.train.matmul_dtype not in ("float32", "bfloat16"):
            problems.append("matmul_dtype must be 'float32' or 'bfloat16'")
        if self.data.generator_backend not in (None,) + BACKENDS:
            problems.append(f"generator_backend must be None or one of {BACKENDS}")
        if any(d < 0 or d >= self.data.obs_dim for d in self.data.termination_dims):
            problems.append("termination_dims must index the observation")
        # lengths
        if self.loss.episode_negatives < 0:
            problems.append("episode_negatives must be >= 0 (0 = in-batch negatives only)")
        if self.loss.episode_negative_gap < 1:
            problems.append("episode_negative_gap must be >= 1 (k ~ U{1..gap} steps past the window)")
        if not self.loss.nce_temperature > 0:
            problems.append("nce_temperature must be > 0")
        if self.loss.similarity not in ("dot", "cosine"):
            problems.append("similarity must be 'dot' or 'cosine'")
        if self.relabel.relabel_probe < 1 or self.relabel.relabel_probe_horizon < 1:
            problems.append("relabel_probe and relabel_probe_horizon must be >= 1")
        if problems:
            raise ValueError("invalid Config: " + "; ".join(problems))

    def _baseline_problems(self) -> list[str]:
        choices = {"execution": ("target", "fixed"),
                   "kl_reduction": ("sum", "mean"), "prior_loss": ("kl", "nll"),
                   "optimizer": ("adam", "radam")}
        problems = [f"{name} must be one of {allowed}" for name, allowed in choices.items()
                    if getattr(getattr(self, GROUP_OF[name]), name) not in allowed]
        if self.train.grad_clip is not None and not self.train.grad_clip > 0:
            problems.append("grad_clip must be None or > 0")
        if self.loss.skill_sequence < 1:
            problems.append("skill_sequence must be >= 1")
        if not 0.0 < self.loss.target_rho <= 1.0:
            problems.append("target_rho must be in (0, 1]")
        r = self.relabel
        fixed = not r.use_relabel and r.delta_min == r.init_length
        encoder, sequence = self.model.skill_encoder, self.loss.skill_sequence
        needs = [what for what, on in (
            (f"model.skill_encoder={encoder!r}", encoder in ACTION_ENCODERS + ("none",)),
            (f"loss.skill_sequence={sequence}", sequence > 1)) if on]
        if needs and not fixed:
            problems.append(f"{' and '.join(needs)} need fixed-length skills: relabel."
                            "use_relabel=False and relabel.delta_min == relabel.init_length "
                            "(every window H steps)")
        if self.model.skill_encoder == "none" and self.loss.use_contrastive:
            problems.append("model.skill_encoder='none' (BC) has no skill to contrast: "
                            "loss.use_contrastive=False")
        return problems

    @property
    def chunk_steps(self) -> int:
        """Steps per jitted call: divides relabel_every and checkpoint_every, so relabels and
        checkpoints fall on chunk ends; never more than the run's steps."""
        import math
        t = self.train
        return min(math.gcd(t.scan_steps, self.relabel.relabel_every, t.checkpoint_every), t.steps)

    def leaves(self) -> dict:
        """{leaf field: value} over every group, and `method`: the flat form config.json
        had before the groups (leaf names are unique, so nothing is lost)."""
        out = {"method": self.method}
        for group in GROUPS:
            out.update(dataclasses.asdict(getattr(self, group)))
        return out

    def flat_json(self) -> str:
        """The flat form as JSON, the text `to_json` wrote before the groups: what config
        fingerprints hash, so a config's fingerprint did not change with the groups."""
        return json.dumps(self.leaves(), indent=2, sort_keys=True)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "Config":
        """A config.json (or a checkpoint's config), nested or in the flat form of files
        written before the groups; keys it does not know (a run's "seeds", "dataset")
        are skipped."""
        return cls.from_fields(nested_fields(json.loads(text)))

    @classmethod
    def from_fields(cls, fields: dict) -> "Config":
        """From {group: {field: value}} (and "method"), as `nested_fields` gives; lists
        become tuples."""
        tup = lambda v: tuple(v) if isinstance(v, list) else v
        groups = {g: GROUPS[g](**{k: tup(v) for k, v in fields.get(g, {}).items()})
                  for g in GROUPS}
        return cls(**groups, **({"method": fields["method"]} if "method" in fields else {}))

    def replace(self, overrides: dict | None = None, **groups) -> "Config":
        """This Config with `overrides` and `groups` (dotted "group.field" keys or a
        group's dict, as `dotted` reads them: `cfg.replace(train=dict(steps=5))`)
        applied; a flat name is a ValueError naming its new one."""
        over = dotted({**(overrides or {}), **groups})
        by_group = {g: {k.split(".", 1)[1]: v for k, v in over.items() if k.startswith(g + ".")}
                    for g in GROUPS}
        changed = {g: dataclasses.replace(getattr(self, g), **kw)
                   for g, kw in by_group.items() if kw}
        top = {k: v for k, v in over.items() if "." not in k}
        return dataclasses.replace(self, **changed, **top)


def dotted(overrides: dict) -> dict:
    """`overrides` as {"group.field": value} (and "method"): each key dotted already, or a
    group name whose value is a dict of its fields. A key of neither kind is a ValueError
    of one line: a flat name of before the groups names its new one ('hidden' is now
    'model.hidden'), anything else is unknown."""
    out = {}
    for key, value in overrides.items():
        if key in GROUPS and isinstance(value, dict):
            for name, v in value.items():
                out.update(dotted({f"{key}.{name}": v}))
            continue
        group, sep, name = key.partition(".")
        if key == "method" or sep and group in GROUPS and GROUP_OF.get(name) == group:
            out[key] = value
        elif key in GROUP_OF:
            raise ValueError(f"'{key}' is now '{GROUP_OF[key]}.{key}'")
        elif sep and name in GROUP_OF:
            raise ValueError(f"'{key}' is now '{GROUP_OF[name]}.{name}'")
        else:
            raise ValueError(f"unknown Config field {key!r}")
    return out


def nested_fields(raw: dict) -> dict:
    """A config.json's dict, nested or flat (files written before the groups), as
    {group: {field: value}} (and "method"); keys that are no field are dropped. The
    flat files' `target_stop_grad` bool is read as target_encoder "stop_grad"."""
    raw = dict(raw)
    out = {g: dict(raw[g]) for g in GROUPS if isinstance(raw.get(g), dict)}
    flat = {k: v for k, v in raw.items() if k in GROUP_OF}
    if raw.get("target_stop_grad", False) and "target_encoder" not in flat:
        flat["target_encoder"] = "stop_grad"     # the bool of older config.json files
    for key, value in flat.items():
        out.setdefault(GROUP_OF[key], {})[key] = value
    known = {g: {f.name for f in dataclasses.fields(GROUPS[g])} for g in GROUPS}
    out = {g: {k: v for k, v in kw.items() if k in known[g]} for g, kw in out.items()}
    return {**out, **({"method": raw["method"]} if "method" in raw else {})}


def flat_fields(raw: dict) -> dict:
    """A config.json's dict, nested or flat, as {leaf field: value}: the form two
    configs are compared in (a key lists as its leaf name, unique across groups)."""
    nested = nested_fields(raw)
    out = {"method": nested["method"]} if "method" in nested else {}
    for g in GROUPS:
        out.update(nested.get(g, {}))
    return out


def step_config(cfg: Config) -> Config:
    """`cfg` as the jitted programs take it (their static argument). The fields that only
    the host loop reads -- which seed to start from, how many steps, when to relabel /
    checkpoint, where the data comes from; the jitted step, chunk, relabel and length
    summary never look at them -- are set to fixed values, with steps = scan_steps =
    relabel_every = checkpoint_every = cfg.chunk_steps so the chunk length is kept. Two
    runs that differ only in the seed, the step count or the relabel / checkpoint cadence
    (at the same chunk length) then share one compiled train chunk."""
    c = cfg.chunk_steps
    return cfg.replace({"train": dict(seed=0, steps=c, scan_steps=c, checkpoint_every=c,
                                      keep_checkpoints=1),
                        "relabel": dict(relabel_every=c),
                        "data": dict(generator=None, generator_episodes=None,
                                     generator_backend=None)})


# One row per task in dcsl_jax/tasks.py (env, generator, dims, termination, batch, skill
# dim), as {group: {field: value}}; the values of the paper's table that are the same for
# every task are the defaults of Config above.
PRESETS: dict[str, dict] = {name: preset_fields(name) for name in TASKS}
DEFAULT_PRESET = DEFAULT_TASK


def check_override_types(overrides: dict) -> None:
    """`check_types` of dotted Config overrides ("group.field" -> value), each against
    its group's dataclass."""
    over = dotted(overrides)
    for group, cls in GROUPS.items():
        check_types(cls, {k.split(".", 1)[1]: v for k, v in over.items()
                          if k.startswith(group + ".")}, prefix=f"{group}.")
    check_types(Config, {k: v for k, v in over.items() if "." not in k})
