"""Downstream RL settings: `DownstreamConfig` (budget, envs, evaluation, the agents'
sub-configs) and the agent registry `AGENTS`.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any, Callable, Optional

from dcsl_jax.agents.agent import Agent
from dcsl_jax.agents.cem import CEMConfig
from dcsl_jax.agents.cem_agent import make_cem_agent
from dcsl_jax.agents.sac import SACConfig
from dcsl_jax.agents.sac_agent import make_sac_agent
from dcsl_jax.agents.skill_model.networks import SkillModelConfig
from dcsl_jax.overrides import check_types
from dcsl_jax.sharding import check_devices
from dcsl_jax.tasks import get_task

# agent name -> make_agent(dcfg, skills) -> Agent
AGENTS: dict[str, Callable[..., Agent]] = {"sac": make_sac_agent, "cem": make_cem_agent}
# agents that fine-tune the skills' E and T as a latent model (CEM): a population of them
# keeps every member's own E and T, so its members must share their architecture
LATENT_AGENTS = frozenset({"cem"})



@dataclass(frozen=True)
class DownstreamConfig:
    """The budget (paper, table C.2: "Max Global Step (Downstream learning) 4,000"; figure
    caption: "A single training step was conducted after rolling out one episode"): one
    global step = one episode, so the budget is `episodes` = 4000 episodes per seed, and
    `updates_per_episode` gradient updates follow each episode. Default 22: SPiRL's one
    update per skill transition (the downstream learners the paper reuses, §4.3) at
    PointMaze's measured rate (600-step episodes / 27.5 steps per executed skill), and
    the only value measured to learn on every seed there (docs/results.md, "Downstream
    protocol": 1 update per episode -- the caption read literally -- 0/5 seeds, 10 --
    SkiMo's `train_iter` per training step, clvrai/skimo config/algo/skimo.yaml -- 2/5,
    22 -- 5/5). A fixed count stands in for a per-transition rule: AntMaze's 1000-step
    episodes would earn more, pick-place's 200 fewer.
    With E batched envs an iteration rolls out E episodes at
    once and then runs E * updates_per_episode updates, so the update-to-data ratio does
    not depend on E. Updates count once the agent's buffer is `ready` (SAC: it holds a
    batch; CEM: it holds a skill)."""
    task: str = "pointmaze-medium"
    agent: str = "sac"                    # "sac" (SPiRL's skill-prior SAC) | "cem" (SkiMo's CEM)
    episodes: int = 4000                  # the paper's 4,000 global steps (class docstring)
    num_envs: int = 16                    # episodes rolled out at once
    updates_per_episode: int = 22         # gradient updates per episode (docstring)
    eval_every: int = 400                 # episodes between evaluations (a runner chunk)
    eval_episodes: Optional[int] = None   # None: the task's
    eval_seed: int = 2025                 # fixes the evaluation episodes (all seeds/refs)
    # the evaluation episodes of every study that picks a setting (experiments/
    # learner_study.py, protocol_study.py run with eval_seed = select_seed), so that no
    # choice reads the episodes the reported tables use (eval_seed); a run never reads it
    select_seed: int = 777
    max_skill_steps: Optional[int] = None  # None: the skills' own (delta_max 30 for target-
                                           # ended skills, H for fixed-length ones); an int:
                                           # every skill's
    # None: the skills' own target threshold (the task's, appendix C.1: pick-place 0.02 on
    # hand xyz + gripper); a float: every target-ended skill's (agents/train.py
    # executed_skills; fixed-length skills have no target)
    termination_threshold: Optional[float] = None
    episode_length: Optional[int] = None  # None: the task's time limit
    buffer_capacity: int = 1_000_000      # skill transitions (cem: // episode_skills episodes)
    backend: str = "mjx"
    seed: int = 0
    seeds: int = 1                        # > 1: a vmapped sweep of seeds seed..seed+n-1
    devices: Any = None                   # None: one device; "all" | int: seeds sharded
                                          # over that many local devices (sharding.py)
    checkpoint_every: Optional[int] = None  # episodes; None: every evaluation
    observe_goal: bool = True             # pi and Q see the task's goal dims (Task.goal_dims)
    # "sync": each iteration rolls out num_envs whole episodes, then their updates;
    # "stream": envs run episodes back to back and updates follow completed episodes
    # (agents/stream.py; MJX envs and agents that stream, i.e. SAC: make_train refuses
    # other envs and agents)
    collect: str = "sync"
    stream_steps: int = 50                # low-level steps per streaming collection chunk
    stream_stagger: bool = True           # env e starts its first episode e / E episodes late
    sac: SACConfig = field(default_factory=SACConfig)
    cem: CEMConfig = field(default_factory=CEMConfig)               # agent "cem": planning
    model: SkillModelConfig = field(default_factory=SkillModelConfig)  # agent "cem": model

    def __post_init__(self):
        problems = []
        if self.agent not in AGENTS:
            problems.append(f"agent must be one of {tuple(AGENTS)}")
        get_task(self.task)
        for name in ("episodes", "num_envs", "eval_every", "buffer_capacity", "seeds"):
            if getattr(self, name) <= 0:
                problems.append(f"{name} must be > 0")
        if self.termination_threshold is not None and self.termination_threshold <= 0:
            problems.append("termination_threshold must be > 0 (or None)")
        if self.updates_per_episode < 0:
            problems.append("updates_per_episode must be >= 0")
        if self.collect not in ("sync", "stream"):
            problems.append("collect must be 'sync' or 'stream'")
        if self.stream_steps <= 0:
            problems.append("stream_steps must be > 0")
        if self.checkpoint_every is not None and self.checkpoint_every <= 0:
            problems.append("checkpoint_every must be > 0 (or None: every evaluation)")
        counts_ok = min(self.num_envs, self.eval_every, self.episodes) > 0  # else reported
        # sync iterations roll out num_envs whole episodes each: a count between multiples
        # would run past itself (episodes 100 over 16 envs: 112)
        if counts_ok and self.collect == "sync" and self.eval_every % self.num_envs:
            problems.append("eval_every must be a multiple of num_envs")
        if counts_ok and self.collect == "sync" and self.episodes % self.num_envs:
            problems.append(f"episodes must be a multiple of num_envs with collect=sync "
                            f"({self.episodes} over {self.num_envs} envs would roll out "
                            f"{-(-self.episodes // self.num_envs) * self.num_envs})")
        if counts_ok and (self.checkpoint_every or self.eval_every) % self.eval_every:
            problems.append("checkpoint_every must be a multiple of eval_every")
        try:
            check_devices(self.devices)
        except ValueError as err:
            problems.append(str(err))
        if problems:
            raise ValueError("invalid DownstreamConfig: " + "; ".join(problems))

    @classmethod
    def for_task(cls, task: str, sac: Optional[dict] = None, cem: Optional[dict] = None,
                 model: Optional[dict] = None, **overrides) -> "DownstreamConfig":
        """The task's downstream settings, from the task table: the SAC and skill-model
        batch = the preset's batch (table C.2's "Batch Size (Downstream learning)" row,
        equal to its extraction row: 256 AntMaze / Kitchen, 128 pick-place), SAC's target
        KL (`Task.target_kl`, SPiRL: 1 mazes, 5 kitchen), and the task's reference
        settings of each agent (`Task.downstream_sac` / `downstream_cem` /
        `downstream_model`: SPiRL's kitchen critic, SkiMo's maze / kitchen values); the
        sub-configs' own defaults (SkiMo's config/algo/skimo.yaml, SPiRL's maze) fill
        the rest. `sac` / `cem` / `model` / `overrides` win."""
        t = get_task(task)
        batch = {"batch_size": t.batch_size}
        sac_fields = {**batch, "target_kl": t.target_kl, **t.downstream_sac, **(sac or {})}
        model_fields = {**batch, **t.downstream_model, **(model or {})}
        return cls(task=task, sac=SACConfig(**sac_fields),
                   cem=CEMConfig(**{**t.downstream_cem, **(cem or {})}),
                   model=SkillModelConfig(**model_fields), **overrides)

    @property
    def num_eval(self) -> int:
        return self.eval_episodes or get_task(self.task).eval_episodes

    @property
    def steps_per_episode(self) -> int:
        return self.episode_length or get_task(self.task).max_steps

    @property
    def goal_dims(self) -> tuple[int, ...]:
        """The env observation dims pi and Q see beside the skills' view."""
        return tuple(get_task(self.task).goal_dims) if self.observe_goal else ()

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "DownstreamConfig":
        """A config.json, also one written before a rename (`upgrade_config`)."""
        raw = upgrade_config(json.loads(text))
        for name, sub in SUB_CONFIGS.items():
            fields = {f.name for f in dataclasses.fields(sub)}
            raw[name] = sub(**{k: v for k, v in raw.get(name, {}).items() if k in fields})
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in raw.items() if k in known})


SUB_CONFIGS = {"sac": SACConfig, "cem": CEMConfig, "model": SkillModelConfig}

# Settings given a new name (docs/glossary.md): `--set` refuses the old one naming the new,
# and a config.json written before the rename loads with its value under the new name.
RENAMED = {"model.alpha_init": "model.init_alpha",              # SACConfig's name
           "model.target_divergence": "model.target_kl",        # SACConfig's name
           "model.tau": "model.target_ema_tau",                 # the extraction Config's
           "model.target_update_every": "model.target_ema_every"}
# values given a new name: (setting, old value) -> new value
RENAMED_VALUES = {("model.discount", "skill"): "per_skill"}     # SACConfig.discount's


def upgrade_config(raw: dict) -> dict:
    """A DownstreamConfig's JSON dict (a config.json, a result file's stored config) with
    the settings and values named before a rename (RENAMED, RENAMED_VALUES) under their
    current names; a value stored under both names keeps the current one. `raw` is left
    unchanged."""
    out = {k: dict(v) if k in SUB_CONFIGS and isinstance(v, dict) else v
           for k, v in raw.items()}
    for old, new in RENAMED.items():
        (sub, field), (new_sub, new_field) = old.split("."), new.split(".")
        if field in out.get(sub, {}):
            out[new_sub].setdefault(new_field, out[sub].pop(field))
    for (key, old_value), new_value in RENAMED_VALUES.items():
        sub, field = key.split(".")
        if out.get(sub, {}).get(field) == old_value:
            out[sub][field] = new_value
    return out


def check_renamed(overrides: dict) -> None:
    """Raise ValueError, one line naming the new name, for a setting or value renamed."""
    for key, value in overrides.items():
        if key in RENAMED:
            raise ValueError(f"{key!r} is now {RENAMED[key]!r}")
        if isinstance(value, str) and (key, value) in RENAMED_VALUES:
            raise ValueError(f"{key}={value!r} is now {key}={RENAMED_VALUES[key, value]!r}")


def learner_label(dcfg) -> str:
    """The learner a table row ran, in words: its updates per episode (the update-to-data
    ratio) and, for SAC, its temperature rule (`sac.fixed_alpha`, else tuned towards
    `sac.target_kl`) and its critic (`sac.critic_norm`, `sac.clip_q_target`,
    `sac.critic_head_scale`; an unnormalised, unclipped critic at Xavier init is SPiRL's
    and goes unnamed; a result file without critic_head_scale ran it at 1). `dcfg`: a
    DownstreamConfig or its JSON dict (a result file's)."""
    raw = dataclasses.asdict(dcfg) if dataclasses.is_dataclass(dcfg) else dcfg
    label = f"{raw['updates_per_episode']} updates/episode"
    if raw.get("agent", "sac") != "sac":
        return label
    sac = raw.get("sac", {})
    alpha = (f"α fixed at {sac['fixed_alpha']:g}" if sac.get("fixed_alpha") is not None
             else f"α tuned to target_kl {sac.get('target_kl', SACConfig.target_kl):g}")
    critic = ["LayerNorm critic"] if sac.get("critic_norm", "none") != "none" else []
    critic += ["target clipped to the value bound"] if sac.get("clip_q_target") else []
    head = sac.get("critic_head_scale", 1.0)
    critic += ([] if head == 1.0 else ["zero critic head"] if head == 0.0
               else [f"critic head at {head:g} × Xavier"])
    return ", ".join([label, alpha, *critic])

def downstream_config(task: str, overrides: dict):
    """DownstreamConfig for `task` with `overrides` (`sac.<field>`, `cem.<field>`,
    `model.<field>` for the SAC, CEM planner and skill-model settings)."""
    top = {f.name for f in dataclasses.fields(DownstreamConfig)} - set(SUB_CONFIGS)
    sub_fields = {name: {f.name for f in dataclasses.fields(c)} for name, c in SUB_CONFIGS.items()}
    check_renamed(overrides)
    flat, subs = {}, {name: {} for name in SUB_CONFIGS}
    for key, value in overrides.items():
        prefix, _, field = key.partition(".")
        if field and field in sub_fields.get(prefix, ()):
            subs[prefix][field] = value
        elif key in top:
            flat[key] = value
        else:
            raise ValueError(f"unknown downstream setting {key!r}")
    check_types(DownstreamConfig, flat)
    for name, sub in SUB_CONFIGS.items():
        check_types(sub, subs[name], prefix=f"{name}.")
    return DownstreamConfig.for_task(task, **subs, **flat)


__all__ = ["DownstreamConfig", "SUB_CONFIGS", "AGENTS", "LATENT_AGENTS", "learner_label",
           "RENAMED", "RENAMED_VALUES", "upgrade_config", "check_renamed"]
