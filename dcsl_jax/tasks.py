"""The task table: what every preset is, in one place.

`ENVS` says what each simulator env is (module, class, default kwargs, episode length,
whether it runs under MJX; `envs.make_env` reads it, and every episode length lives only
here); `TASKS` what each preset is: its env, offline generator, observation layout, the
paper's per-environment hyperparameters (appendix C.1/C.2: batch size, skill dimension,
termination dims and threshold) and its downstream settings (target KL,
evaluation episodes). `config.PRESETS`, `data.generate.GENERATORS` and the downstream
envs (`agents.env_batch.make_task_env`) derive from these two. A leaf (it imports nothing
from the package), so every layer may read it.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

# Backends are spelled one way everywhere:
BACKENDS = ("mujoco", "mjx")   # plain MuJoCo (C, CPU; the reference) | MuJoCo XLA (batched)


@dataclass(frozen=True)
class EnvSpec:
    """A simulator env: ``getattr(import_module(module), attr)(backend=..., **kwargs)``."""
    module: str
    attr: str
    kwargs: dict = field(default_factory=dict)
    episode_length: int = 1000   # the data source's time limit
    mjx: bool = True             # runs under MJX (False: plain MuJoCo only)


ENVS: dict[str, EnvSpec] = {
    # D4RL antmaze-*-diverse-v2: max_episode_steps 1000
    "antmaze-medium": EnvSpec("dcsl_jax.envs.antmaze", "AntMaze", {"maze": "medium"}, 1000),
    "antmaze-large": EnvSpec("dcsl_jax.envs.antmaze", "AntMaze", {"maze": "large"}, 1000),
    # gymnasium-robotics PointMaze_{Medium,Large}-v3: 600 / 800
    "pointmaze-medium": EnvSpec("dcsl_jax.envs.pointmaze", "PointMaze", {"maze": "medium"}, 600),
    "pointmaze-large": EnvSpec("dcsl_jax.envs.pointmaze", "PointMaze", {"maze": "large"}, 800),
    # Meta-World v3 (the paper's data: 200-step episodes)
    "pickplace": EnvSpec("dcsl_jax.envs.metaworld", "MetaWorld", {"task": "pick-place-v3"}, 200),
    "peginsert": EnvSpec("dcsl_jax.envs.metaworld", "MetaWorld",
                         {"task": "peg-insert-side-v3"}, 200),
    # gymnasium-robotics FrankaKitchen-v1 (plain MuJoCo only); SPiRL / SkiMo: 280 steps
    # (mujoco-mjx 3.3.0 cannot load its model: plain MuJoCo only)
    "kitchen": EnvSpec("dcsl_jax.envs.kitchen", "Kitchen", {}, 280, mjx=False),
}


@dataclass(frozen=True)
class Task:
    """One preset. ``generator`` = (module, function, kwargs) of its offline generator, or
    None (bring your own file). ``downstream_env_kwargs`` are added to the env's kwargs for
    downstream RL and evaluation (e.g. PointMaze's fixed start and goal cells)."""
    env: str
    obs_dim: int
    action_dim: int
    batch_size: int
    skill_dim: int
    termination_dims: tuple[int, ...]
    termination_threshold: float
    generator: tuple[str, str, dict] | None
    obs_slice: int | None = None
    minari_obs_keys: tuple[str, ...] = ("observation",)
    episode_length: int | None = None       # None: the env's (ENVS)
    downstream_env_kwargs: dict = field(default_factory=dict)
    target_kl: float = 1.0                  # SAC's target KL, SPiRL's (mazes 1, kitchen 5)
    eval_episodes: int = 32
    downstream_reward: str = "sparse: 1 at the goal"   # what the env's reward is (docs)
    # [r_min, r_max] of one low-level step's downstream reward: the learner's value bound
    # (agents/sac.py value_bounds) and its health rule (agents/health.py) follow from it
    reward_range: tuple[float, float] = (0.0, 1.0)
    # Downstream episodes end at the first success (sparse-reward tasks: D4RL AntMaze's
    # eval semantics) or run to the time limit (dense-reward tasks, whose reward would
    # otherwise pay more for hovering near the goal than for reaching it); either way
    # the first success step is the task's "timesteps to complete".
    terminate_on_success: bool = True
    # env observation dims the high-level policy and critic see beside the skills' view:
    # what the task varies per episode that the skills' obs_slice leaves out
    goal_dims: tuple[int, ...] = ()
    # the agents' per-task settings read from the references (agents.config
    # DownstreamConfig.for_task): SACConfig fields (SPiRL's hrl configs), CEMConfig and
    # SkillModelConfig fields (SkiMo's skimo_<env>.yaml over config/algo/skimo.yaml).
    # Meta-World has neither reference's config: the agents' defaults.
    downstream_sac: dict = field(default_factory=dict)
    downstream_cem: dict = field(default_factory=dict)
    downstream_model: dict = field(default_factory=dict)
    num_subtasks: int = 0                   # subtasks the env reports (kitchen 4), 0: none

    @property
    def max_steps(self) -> int:
        return self.episode_length or ENVS[self.env].episode_length


# Termination dims (appendix C.1). AntMaze: the paper says "14 dimensions" but names x, y,
# torso z, the quaternion (4) and one hip angle per leg (4) = 11; we follow the named list
# (D4RL obs: qpos = x y z qw qx qy qz hip1 ankle1 hip2 ankle2 hip3 ankle3 hip4 ankle4).
# Kitchen: "9 joint positions and velocities (18)", but obs[:30] holds no velocities; we
# take obs[:18] (robot qpos + the first object qpos), the first 18 dims of the kept state.
# Pick-place: hand xyz + gripper opening = metaworld obs[0:4].
_ANT_TERMINATION = (0, 1, 2, 3, 4, 5, 6, 7, 9, 11, 13)

_POINT = dict(obs_dim=4, action_dim=2, batch_size=256, skill_dim=5, termination_dims=(0, 1),
              termination_threshold=0.1)
_ANT = dict(obs_dim=29, action_dim=8, batch_size=256, skill_dim=5,
            termination_dims=_ANT_TERMINATION, termination_threshold=0.5,
            minari_obs_keys=("achieved_goal", "observation"))
# Meta-World: dense reward up to ~10 per step, so episodes run their 200 steps (the first
# success step is recorded), and each MT1 reset draws its own goal: obs[36:39]
_META = dict(obs_dim=18, action_dim=4, obs_slice=18, batch_size=128, skill_dim=2,
             termination_dims=(0, 1, 2, 3), termination_threshold=0.02,
             downstream_reward="metaworld's v3 reward; success = metaworld's",
             reward_range=(0.0, 10.0),   # envs/metaworld.py: 10 at the goal, below elsewhere
             terminate_on_success=False, goal_dims=(36, 37, 38))


# Pick-place RP's SAC temperature held at 3.0 (SACConfig.fixed_alpha): Meta-World's dense
# reward summed over a skill (~3 per executed skill for the prior on our RP skills) drives
# KL(pi || prior) over target_kl and the tuned alpha away with it (docs/results.md, "Why
# SPiRL-SAC collapses"). alpha = the prior's reward per skill balances reward against
# alpha * KL; chosen by the decision rule in docs/results.md ("Pick-place RP: which
# change"), where it was the only variant above today's tuned alpha on every seed. ME and
# MR were not tested, so they keep the tuned alpha.
_PICKPLACE_RP_SAC = {"fixed_alpha": 3.0}
# Meta-World's SAC critic: LayerNorm after every hidden Dense (RLPD) and the target clipped
# to the task's value bound. With SPiRL's unnormalised critic the dense reward (up to 10 a
# step over 30-step skills: values near 1e4) runs Q past the bound in every pick-place RP
# method, under sync and stream collection alike; these switches kept every seed inside it
# (the learner study, docs/results.md). Measured on pick-place RP only; the other
# Meta-World tasks share its reward scale. The mazes keep SPiRL's critic: with these
# switches SPiRL-SAC on pointmaze-large learned on 2 seeds of 5 instead of 5, and the
# README's SAC demo on none of 2 (docs/results.md, the learner study).
_META_SAC = {"critic_norm": "layer", "clip_q_target": True}

_KITCHEN_MINARI_KEYS = ("observation[0:9]", "observation[18:39]", "observation[9:18]",
                        "observation[39:59]")


def _gen(module: str, **kwargs) -> tuple[str, str, dict]:
    return (f"dcsl_jax.data.generate.{module}", "generate", kwargs)


# PointMaze downstream: a fixed start and goal cell (row, col of gymnasium-robotics' map,
# D4RL maze2d-style fixed evaluation target; our choice) with the env's U(-0.25, 0.25)
# noise, so a policy that sees no goal can learn it, as in AntMaze's fixed G cell.
_POINT_GOALS = {"medium": {"start_cell": (1, 1), "goal_cell": (6, 6)},
                "large": {"start_cell": (1, 1), "goal_cell": (7, 10)}}

# SkiMo's maze settings (config/skimo_maze.yaml: warm_up_step, horizon_step, std_step,
# min_std; target_divergence, our model.target_kl) for both maze families: its maze is
# SPiRL's point-mass maze, and it has no AntMaze config. SPiRL's maze SAC is SACConfig's
# default.
_SKIMO_MAZE = dict(
    downstream_cem={"warmup_steps": 50_000, "horizon_steps": 1_000_000,
                    "min_std_steps": 1_000_000, "min_std_end": 0.01},
    downstream_model={"target_kl": 3.0})

TASKS: dict[str, Task] = {
    **{f"pointmaze-{m}": Task(env=f"pointmaze-{m}", generator=_gen("pointmaze", maze=m),
                              downstream_env_kwargs=_POINT_GOALS[m], **_POINT,
                              **_SKIMO_MAZE)
       for m in ("medium", "large")},
    # D4RL's evaluation goal: the G cell + v2 noise, sparse reward, success within 0.5 m
    **{f"antmaze-{m}": Task(env=f"antmaze-{m}", generator=_gen("antmaze", maze=m), **_ANT,
                            **_SKIMO_MAZE)
       for m in ("medium", "large")},
    # Minari kitchen: dict observations mapped to D4RL's layout (= envs.kitchen.MINARI_OBS_KEYS,
    # tested equal there; written out here so this table imports no simulator).
    # Downstream: kitchen-mixed-v0's subtask order (D4RL KitchenBase ENFORCE_TASK_ORDER,
    # envs/kitchen.py; False: any order); SPiRL's kitchen critic (hrl/kitchen/base_conf.py
    # hl_critic_params n_layers=5: input + 5 + head = 7 Dense); SkiMo's skimo_kitchen.yaml
    # (target_divergence, our model.target_kl, 5 with fixed_alpha 0.5; min_std 0.01).
    "kitchen": Task(env="kitchen", generator=_gen("kitchen"), obs_dim=30, action_dim=9,
                    obs_slice=30, batch_size=256, skill_dim=5,
                    termination_dims=tuple(range(18)), termination_threshold=0.1,
                    target_kl=5.0, minari_obs_keys=_KITCHEN_MINARI_KEYS,
                    downstream_env_kwargs={"enforce_task_order": True},
                    downstream_reward="subtasks newly completed, in kitchen-mixed's order",
                    reward_range=(0.0, 4.0),   # at most every subtask in one step
                    downstream_sac={"critic_layers": 7},
                    downstream_cem={"min_std_end": 0.01},
                    downstream_model={"target_kl": 5.0, "fixed_alpha": 0.5},
                    num_subtasks=4),
    **{f"{short}-{q}": Task(env=short, generator=_gen("metaworld", task=task, quality=q),
                            downstream_sac={**_META_SAC, **(_PICKPLACE_RP_SAC if (short, q)
                                                           == ("pickplace", "rp") else {})},
                            **_META)
       for short, task in (("pickplace", "pick-place-v3"), ("peginsert", "peg-insert-side-v3"))
       for q in ("me", "mr", "rp")},
}
DEFAULT_TASK = "pointmaze-medium"

# Config fields each task sets, as "group.field" (config.PRESETS derives from these).
PRESET_FIELDS = ("data.obs_dim", "data.action_dim", "data.obs_slice", "train.batch_size",
                 "model.skill_dim", "data.termination_dims", "data.termination_threshold",
                 "data.minari_obs_keys")


def get_task(name: str) -> Task:
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; known: {', '.join(sorted(TASKS))}") from None


def preset_fields(name: str) -> dict[str, Any]:
    """The Config fields of task `name` as {group: {field: value}} (what
    `presets.get_config(name)` starts from)."""
    task = get_task(name)
    fields: dict[str, dict] = {"data": {"env": name}}
    for path in PRESET_FIELDS:
        group, leaf = path.split(".")
        fields.setdefault(group, {})[leaf] = getattr(task, leaf)
    fields["data"]["generator"] = name if task.generator is not None else None
    return fields


def generators() -> dict[str, tuple[str, str, dict]]:
    """generator name (= task name) -> (module, function, kwargs)."""
    return {name: t.generator for name, t in TASKS.items() if t.generator is not None}


def check_backend(backend: str) -> str:
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; expected one of {BACKENDS}")
    return backend


__all__ = ["BACKENDS", "ENVS", "EnvSpec", "TASKS", "Task", "DEFAULT_TASK", "get_task",
           "preset_fields", "generators", "check_backend", "PRESET_FIELDS"]
