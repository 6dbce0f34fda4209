"""Downstream RL with the extracted skills: one pure `make_train` for every skill-level
agent, evaluation on fixed seeded episodes, the prior-drawn and random-skill references,
and the runner Stage (seed sweeps are `jit(vmap(...))` of the same functions).

Budget (paper, table C.2: "Max Global Step (Downstream learning) 4,000"; figure caption:
"A single training step was conducted after rolling out one episode"). Decision: one
global step = one episode, so the budget is `episodes` = 4000 episodes per seed, and
`updates_per_episode` gradient updates follow each episode (default 1, the caption read
literally; SPiRL's one update per skill step is `updates_per_episode` ~ episode length /
mean skill length). With E batched envs an iteration rolls out E episodes at once and
then runs E * updates_per_episode updates, so the update-to-data ratio does not depend
on E. Updates start once the buffer holds a batch.

Evaluation: every `eval_every` episodes (a runner chunk), the greedy policy runs
`eval_episodes` episodes whose resets come from a FIXED key (`eval_seed`), the same for
every seed, every evaluation and the references; reported: success rate, timesteps to
complete (failures count the episode cap, as the paper's tables), return. References on
those same episodes: skills drawn from the learned prior p(z|s), and uniform random
skills z ~ U(-1, 1)^Z.
"""
from __future__ import annotations

import dataclasses
import json
from importlib import import_module
from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
from flax import struct

from dcsl_jax.agents import replay, skill_env
from dcsl_jax.agents.cem import CEMConfig
from dcsl_jax.agents.sac import SACConfig
from dcsl_jax.agents.skill_model import SkillModelConfig
from dcsl_jax.extraction.skillset import SkillSet
from dcsl_jax.tasks import get_task


@dataclass(frozen=True)
class DownstreamConfig:
    task: str = "pointmaze-medium"
    agent: str = "sac"                    # "sac" (SPiRL's skill-prior SAC) | "cem" (SkiMo's CEM)
    episodes: int = 4000                  # the paper's 4,000 global steps (module docstring)
    num_envs: int = 16                    # episodes rolled out at once
    updates_per_episode: int = 1          # gradient updates per collected episode
    eval_every: int = 400                 # episodes between evaluations (a runner chunk)
    eval_episodes: Optional[int] = None   # None: the task's
    eval_seed: int = 2025                 # fixes the evaluation episodes (all seeds/refs)
    max_skill_steps: Optional[int] = None  # None: delta_max of the extraction (30)
    episode_length: Optional[int] = None  # None: the task's time limit
    buffer_capacity: int = 1_000_000      # skill transitions (cem: // episode_skills episodes)
    backend: str = "mjx"
    seed: int = 0
    seeds: int = 1                        # > 1: a vmapped sweep of seeds seed..seed+n-1
    devices: Any = None                   # None: one device; "all" | int: seeds sharded
                                          # over that many local devices (sharding.py)
    checkpoint_every: Optional[int] = None  # episodes; None: every evaluation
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
        if self.updates_per_episode < 0:
            problems.append("updates_per_episode must be >= 0")
        if self.eval_every % self.num_envs:
            problems.append("eval_every must be a multiple of num_envs")
        if (self.checkpoint_every or self.eval_every) % self.eval_every:
            problems.append("checkpoint_every must be a multiple of eval_every")
        try:
            from dcsl_jax.sharding import check_devices
            check_devices(self.devices)
        except ValueError as err:
            problems.append(str(err))
        if problems:
            raise ValueError("invalid DownstreamConfig: " + "; ".join(problems))

    @classmethod
    def for_task(cls, task: str, sac: Optional[dict] = None, cem: Optional[dict] = None,
                 model: Optional[dict] = None, **overrides) -> "DownstreamConfig":
        """The task's downstream settings: SAC batch = the preset's downstream batch
        (table C.2: 256 AntMaze/Kitchen, 128 pick-place), target divergence from the task
        table (SPiRL: 1 mazes, 5 kitchen); `sac` / `cem` / `model` / `overrides` win.
        CEM and the skill model keep SkiMo's defaults."""
        t = get_task(task)
        sac_fields = {"batch_size": t.batch_size, "target_kl": t.target_kl, **(sac or {})}
        return cls(task=task, sac=SACConfig(**sac_fields), cem=CEMConfig(**(cem or {})),
                   model=SkillModelConfig(**(model or {})), **overrides)

    @property
    def num_eval(self) -> int:
        return self.eval_episodes or get_task(self.task).eval_episodes

    @property
    def steps_per_episode(self) -> int:
        return self.episode_length or get_task(self.task).max_steps

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "DownstreamConfig":
        raw = json.loads(text)
        for name, sub in SUB_CONFIGS.items():
            fields = {f.name for f in dataclasses.fields(sub)}
            raw[name] = sub(**{k: v for k, v in raw.get(name, {}).items() if k in fields})
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in raw.items() if k in known})


SUB_CONFIGS = {"sac": SACConfig, "cem": CEMConfig, "model": SkillModelConfig}


class Agent(NamedTuple):
    """A skill-level agent in the house pattern: pure functions of pytrees.

    policy(state, explore) is a skill_env Policy (obs, need, rng, policy_state) ->
    (z, policy_state); `explore` False is the greedy evaluation policy. An agent keeps its
    own kind of replay (`init_buffer`, `remember` of a rollout's [T, E] StepOut, `ready`)
    and `update(state, buffer, rng) -> (state, metrics)` samples from it: SAC a flat
    buffer of skill transitions, a model-based agent sequences of consecutive skills."""
    init: Callable[[jax.Array], Any]
    policy: Callable[[Any, bool], skill_env.Policy]
    policy_state: Callable[[int], Any]          # num_envs -> initial per-env acting state
    init_buffer: Callable[[], Any]
    remember: Callable[[Any, skill_env.StepOut], Any]
    ready: Callable[[Any], jax.Array]            # bool: enough data for an update
    update: Callable[[Any, Any, jax.Array], tuple]


def flat_replay(dcfg: DownstreamConfig, skills: SkillSet, batch_size: int) -> dict:
    """The Agent fields of a flat replay buffer of skill transitions (replay.py)."""
    return dict(
        init_buffer=lambda: replay.init_buffer(dcfg.buffer_capacity, skills.obs_dim,
                                               skills.skill_dim),
        remember=lambda buffer, out: replay.add(buffer, *skill_env.flatten(out)),
        ready=lambda buffer: buffer.size >= batch_size)


def make_sac_agent(dcfg: DownstreamConfig, skills: SkillSet) -> Agent:
    """SPiRL's skill-prior SAC (agents/sac.py); pi gets the prior head's architecture."""
    from dcsl_jax.agents import sac
    c = skills.cfg
    scfg = dataclasses.replace(dcfg.sac, policy_hidden=c.hidden, policy_layers=c.mlp_layers,
                               log_std_min=c.log_std_min, log_std_max=c.log_std_max)
    prior_fn = lambda obs: jax.lax.stop_gradient(skills.prior(obs))
    prior_head = skills.params["params"]["skill_prior_head"]

    def policy(state, explore):
        if explore:
            return skill_env.stateless(
                lambda obs, rng: sac.sample_skill(scfg, state.policy_params, obs, rng))
        return skill_env.stateless(
            lambda obs, rng: sac.deterministic_skill(scfg, state.policy_params, obs))

    def update(state, buffer, rng):
        k_batch, k_update = jax.random.split(rng)
        return sac.update(scfg, state, replay.sample(buffer, k_batch, scfg.batch_size),
                          prior_fn, k_update)

    return Agent(
        init=lambda rng: sac.init_sac(rng, scfg, prior_head, skills.obs_dim, skills.skill_dim),
        policy=policy, policy_state=lambda num_envs: (), update=update,
        **flat_replay(dcfg, skills, scfg.batch_size))


AGENTS: dict[str, Callable[[DownstreamConfig, SkillSet], Agent]] = {
    "sac": make_sac_agent,
    "cem": lambda d, s: import_module("dcsl_jax.agents.cem_agent").make_cem_agent(d, s)}


class TrainState(struct.PyTreeNode):
    """One seed's downstream state: what Orbax saves."""
    agent: Any
    buffer: Any
    rng: jax.Array
    episodes: jax.Array      # i32 episodes rolled out
    updates: jax.Array       # i32 gradient updates done


def prior_policy(skills: SkillSet) -> skill_env.Policy:
    """Reference: z ~ p(z | s), the learned skill prior."""
    def policy(obs, rng):
        mean, log_std = skills.prior(obs)
        return jnp.tanh(mean + jnp.exp(log_std) * jax.random.normal(rng, mean.shape))
    return skill_env.stateless(policy)


def random_policy(skills: SkillSet) -> skill_env.Policy:
    """Reference: z ~ U(-1, 1)^Z, uniform random skills."""
    return skill_env.stateless(lambda obs, rng: jax.random.uniform(
        rng, (obs.shape[0], skills.skill_dim), minval=-1.0, maxval=1.0))


def task_env(dcfg: DownstreamConfig):
    """The task's env at dcfg's backend and episode length."""
    return skill_env.make_task_env(dcfg.task, dcfg.backend, dcfg.steps_per_episode)


def make_evaluate(dcfg: DownstreamConfig, skills: SkillSet, env=None):
    """evaluate(policy) -> {success, timesteps, return, skills} means over the fixed
    evaluation episodes (resets and the policy's sampling keys from dcfg.eval_seed)."""
    env = env or task_env(dcfg)
    max_skill = dcfg.max_skill_steps or skills.max_skill_steps
    keys_reset, key_run = jax.random.split(jax.random.PRNGKey(dcfg.eval_seed))
    keys = jax.random.split(keys_reset, dcfg.num_eval)

    def evaluate(policy, policy_state=()):
        carry, _ = skill_env.rollout(env, skills, policy, keys, key_run,
                                     dcfg.steps_per_episode, max_skill, policy_state)
        return {k: jnp.mean(v) for k, v in
                skill_env.episode_stats(carry, dcfg.steps_per_episode).items()}
    return evaluate


def make_learn(dcfg: DownstreamConfig, agent: Agent):
    """(init(rng) -> TrainState, learn(state, out, rng, rng_upd) -> (state, metrics)):
    what follows a rollout of num_envs episodes (`out`: its [T, E] StepOut): remember
    them, then num_envs * updates_per_episode updates (kept only once the buffer is
    `ready`). Shared by make_train (MJX, all jitted) and host_train (plain MuJoCo)."""
    num_updates = dcfg.num_envs * dcfg.updates_per_episode

    def init(rng):
        rng_agent, rng = jax.random.split(rng)
        return TrainState(agent=agent.init(rng_agent), buffer=agent.init_buffer(), rng=rng,
                          episodes=jnp.zeros((), jnp.int32), updates=jnp.zeros((), jnp.int32))

    def learn(state: TrainState, out, rng, rng_upd):
        buffer = agent.remember(state.buffer, out)
        ready = agent.ready(buffer)

        def one_update(agent_state, k):
            new, metrics = agent.update(agent_state, buffer, k)
            keep = jax.tree_util.tree_map(lambda a, b: jnp.where(ready, a, b), new, agent_state)
            return keep, metrics
        agent_state, metrics = jax.lax.scan(one_update, state.agent,
                                            jax.random.split(rng_upd, num_updates))
        new = TrainState(agent=agent_state, buffer=buffer, rng=rng,
                         episodes=state.episodes + dcfg.num_envs,
                         updates=state.updates + jnp.where(ready, num_updates, 0))
        info = {k: jnp.mean(v) for k, v in metrics.items()}
        info["skill_transitions"] = jnp.sum(out.valid).astype(jnp.float32)
        return new, info
    return init, learn


def make_train(dcfg: DownstreamConfig, skills: SkillSet, env=None):
    """(init(rng) -> TrainState, chunk(state, n_active) -> (state, metrics),
    train(rng) -> (state, metrics [chunks])), all pure and jittable; `train` is what a
    seed sweep vmaps: `jax.jit(jax.vmap(train))(keys)`.

    A chunk = dcfg.eval_every episodes (eval_every / num_envs iterations of: roll out
    num_envs episodes, add their skill transitions, num_envs * updates_per_episode
    updates), then one evaluation of the greedy policy. Iterations past `n_active`
    episodes are masked out (a last partial chunk compiles nothing new).
    """
    env = env or task_env(dcfg)
    agent = AGENTS[dcfg.agent](dcfg, skills)
    evaluate = make_evaluate(dcfg, skills, env)
    max_skill = dcfg.max_skill_steps or skills.max_skill_steps
    steps = dcfg.steps_per_episode
    iters = dcfg.eval_every // dcfg.num_envs
    init, learn = make_learn(dcfg, agent)

    def iteration(state: TrainState):
        rng, rng_reset, rng_roll, rng_upd = jax.random.split(state.rng, 4)
        keys = jax.random.split(rng_reset, dcfg.num_envs)
        carry, out = skill_env.rollout(env, skills, agent.policy(state.agent, True), keys,
                                       rng_roll, steps, max_skill,
                                       agent.policy_state(dcfg.num_envs))
        new, info = learn(state, out, rng, rng_upd)
        info.update({f"train_{k}": jnp.mean(v) for k, v in
                     skill_env.episode_stats(carry, steps).items()})
        return new, info

    def chunk(state: TrainState, n_active):
        active = jnp.arange(iters) * dcfg.num_envs < n_active

        def body(s, a):   # a masked iteration leaves the state as it was (rng included)
            new, info = iteration(s)
            return jax.tree_util.tree_map(lambda x, y: jnp.where(a, x, y), new, s), info
        state, infos = jax.lax.scan(body, state, active)
        w = active.astype(jnp.float32)
        metrics = {k: jnp.sum(v * w) / jnp.maximum(jnp.sum(w), 1.0) for k, v in infos.items()}
        stats = evaluate(agent.policy(state.agent, False), agent.policy_state(dcfg.num_eval))
        metrics.update({f"eval_{k}": v for k, v in stats.items()})
        return state, metrics

    num_chunks = -(-dcfg.episodes // dcfg.eval_every)

    def train(rng):
        state = init(rng)
        ends = jnp.minimum((jnp.arange(num_chunks) + 1) * dcfg.eval_every, dcfg.episodes)
        n_active = ends - jnp.concatenate([jnp.zeros(1, ends.dtype), ends[:-1]])
        return jax.lax.scan(chunk, state, n_active)

    return init, chunk, train


__all__ = ["DownstreamConfig", "SUB_CONFIGS", "Agent", "AGENTS", "TrainState", "make_learn",
           "make_sac_agent", "make_train", "make_evaluate", "prior_policy", "random_policy"]
