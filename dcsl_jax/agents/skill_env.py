"""Variable-length skill execution in batched envs (paper section 4.3, appendix B.2).

The high-level action is a skill z in (-1, 1)^Z. A skill runs the frozen decoder
pi(a | s, z) from the state s0 where it was chosen until the predicted target state
s_hat = O(T(E(s0), z)) is reached on the preset's termination dims
(||s_hat[dims] - s[dims]||_2 < threshold), or `max_skill_steps` low-level steps have passed
(default delta_max = 30; the paper says only "a certain number of timesteps"), or the
episode ends. The skill transition is (s0, z, summed reward, end observation, terminal,
duration).

Batched over E envs, the loop runs per LOW-level step: every env carries (z, s0, s_hat,
steps in skill, summed reward). Where an env's skill ends, `jnp.where` writes that env's
skill transition (valid mask) and the policy's fresh z is taken at its next step; no
`lax.cond` on per-env predicates (under vmap it would run both branches anyway). Shapes
are static, so a rollout is one `lax.scan` (MJX) -- or, for the plain-MuJoCo backend
(the reference the MJX path is tested against), the same step function in a Python loop.

Episodes are synchronous: a rollout resets all E envs and runs exactly the task's
episode length; an env whose episode ended (terminated) stops producing transitions (its
`alive` flag) while the others finish. Time-limit truncation is not termination: the
last skill of a truncated episode is written with terminal = 0 (the critic bootstraps).
Decision: synchronous episodes over auto-reset -- every rollout is one whole episode per
env (what the evaluation needs anyway), and no per-step reset runs under vmap.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dcsl_jax.agents.replay import SkillTransition
from dcsl_jax.envs.core import Env
from dcsl_jax.envs.wrappers import EpisodeWrapper, SuccessTermination, batched
from dcsl_jax.skills import SkillSet
from dcsl_jax.tasks import get_task

# policy(obs [E, D], need [E] bool, rng, policy_state) -> (z [E, Z], policy_state):
# `need` marks the envs whose skill ended (a planner plans only for those); the
# policy_state is the agent's per-env acting state (CEM's warm-start means; () for SAC).
Policy = Callable[[jax.Array, jax.Array, jax.Array, Any], tuple[jax.Array, Any]]


def stateless(fn: Callable[[jax.Array, jax.Array], jax.Array]) -> Policy:
    """A Policy from `fn(obs, rng) -> z` (SAC, the references)."""
    return lambda obs, need, rng, pstate: (fn(obs, rng), pstate)


def make_task_env(task_name: str, backend: str = "mjx", episode_length: int | None = None,
                  **env_kwargs) -> Env:
    """The task's env for downstream RL and evaluation (unbatched): the task's
    downstream kwargs (e.g. PointMaze's fixed cells; `env_kwargs` override them), success
    ends the episode, and the time limit (`episode_length`, default the task's)."""
    from dcsl_jax.envs import make_env
    task = get_task(task_name)
    env = make_env(task.env, backend=backend, **{**task.downstream_env_kwargs, **env_kwargs})
    return EpisodeWrapper(SuccessTermination(env), episode_length or task.max_steps)


class SkillCarry(struct.PyTreeNode):
    """Per-env skill-execution state of a batch (leaves [E, ...])."""
    env_state: object
    z: jax.Array          # [E, Z] current skill
    s0: jax.Array         # [E, D] observation where it started
    target: jax.Array     # [E, D] its predicted target state
    steps: jax.Array      # [E] i32 low-level steps of the current skill
    ret: jax.Array        # [E] f32 reward summed over the current skill
    need: jax.Array       # [E] bool: take a new skill at the next step
    alive: jax.Array      # [E] bool: the episode has not ended
    episode_return: jax.Array   # [E] f32
    success_step: jax.Array     # [E] i32 first low-level step with success (-1: none yet)
    num_skills: jax.Array       # [E] i32 skills started this episode
    t: jax.Array                # [] i32 low-level step of the episode
    policy_state: Any = ()      # the policy's per-env acting state


class StepOut(NamedTuple):
    transition: SkillTransition   # [E]: the skill transition of envs whose skill ended
    valid: jax.Array              # [E] bool


def start(env: Env, skills: SkillSet, keys, policy_state=()) -> SkillCarry:
    """Reset E envs (one key each); every env takes a new skill at its first step."""
    state = batched(env).reset(keys)
    return initial_carry(skills, state.obs.shape[0], policy_state).replace(env_state=state)


def initial_carry(skills: SkillSet, e: int, policy_state=()) -> SkillCarry:
    """The carry of E envs at an episode's start (env_state None: the caller's)."""
    zeros = lambda *shape: jnp.zeros((e,) + shape, jnp.float32)
    return SkillCarry(env_state=None, z=zeros(skills.skill_dim), s0=zeros(skills.obs_dim),
                      target=zeros(skills.obs_dim), steps=jnp.zeros(e, jnp.int32),
                      ret=zeros(), need=jnp.ones(e, bool), alive=jnp.ones(e, bool),
                      episode_return=zeros(), success_step=jnp.full(e, -1, jnp.int32),
                      num_skills=jnp.zeros(e, jnp.int32), t=jnp.zeros((), jnp.int32),
                      policy_state=policy_state)


def choose(skills: SkillSet, policy: Policy, carry: SkillCarry, env_obs, rng):
    """The half of a step before the env: new skills where the last one ended, and the
    decoder's actions. Returns (carry, action); `carry.need` keeps the step's old value
    (`advance` reads it)."""
    rng_policy, rng_act = jax.random.split(rng)
    obs = skills.observe(jnp.asarray(env_obs))
    need = carry.need
    fresh, policy_state = policy(obs, need & carry.alive, rng_policy, carry.policy_state)
    pick = lambda new, old: jnp.where(need[:, None], new, old)
    z = pick(fresh, carry.z)
    carry = carry.replace(z=z, s0=pick(obs, carry.s0),
                          target=pick(skills.target(obs, fresh), carry.target),
                          steps=jnp.where(need, 0, carry.steps) + 1,
                          ret=jnp.where(need, 0.0, carry.ret), policy_state=policy_state)
    return carry, skills.act(obs, z, rng_act)


def advance(skills: SkillSet, max_skill_steps: int, carry: SkillCarry, env_obs, reward,
            done, truncated, success) -> tuple[SkillCarry, StepOut]:
    """The half of a step after the env (its [E] results): where each skill ended, its
    transition, and the episode bookkeeping."""
    reward = jnp.asarray(reward, jnp.float32)
    done = jnp.asarray(done) > 0
    truncated = jnp.asarray(truncated) > 0
    next_obs = skills.observe(jnp.asarray(env_obs))
    ret = carry.ret + reward
    ended = skills.reached(carry.target, next_obs) | (carry.steps >= max_skill_steps) | done
    transition = SkillTransition(obs=carry.s0, z=carry.z, reward=ret, next_obs=next_obs,
                                 terminal=(done & ~truncated).astype(jnp.float32),
                                 duration=carry.steps.astype(jnp.float32))
    out = StepOut(transition, ended & carry.alive)
    first = (jnp.asarray(success) > 0) & carry.alive & (carry.success_step < 0)
    carry = carry.replace(
        ret=ret, need=ended, alive=carry.alive & ~done,
        episode_return=carry.episode_return + jnp.where(carry.alive, reward, 0.0),
        success_step=jnp.where(first, carry.t + 1, carry.success_step),
        num_skills=carry.num_skills + (carry.need & carry.alive), t=carry.t + 1)
    return carry, out


def step(env: Env, skills: SkillSet, policy: Policy, carry: SkillCarry, rng,
         max_skill_steps: int) -> tuple[SkillCarry, StepOut]:
    """One low-level step of every env (choosing new skills where the last one ended)."""
    carry, action = choose(skills, policy, carry, carry.env_state.obs, rng)
    nxt = batched(env).step(carry.env_state, _host_if_needed(env, action))
    carry, out = advance(skills, max_skill_steps, carry, nxt.obs, nxt.reward, nxt.done,
                         nxt.info["truncation"], nxt.info["success"])
    return carry.replace(env_state=nxt), out


def _host_if_needed(env: Env, action):
    return action if env.backend == "mjx" else np.asarray(action)


def rollout(env: Env, skills: SkillSet, policy: Policy, keys, rng, num_steps: int,
            max_skill_steps: int, policy_state=()) -> tuple[SkillCarry, StepOut]:
    """One synchronous episode of E = len(keys) envs, `num_steps` low-level steps.

    Returns the final carry (episode statistics) and the per-step outputs stacked
    [num_steps, E]. MJX: one lax.scan (jit it from outside). Plain MuJoCo: a Python loop
    over the same step function.
    """
    carry = start(env, skills, keys, policy_state)
    step_keys = jax.random.split(rng, num_steps)
    body = lambda c, k: step(env, skills, policy, c, k, max_skill_steps)
    if env.backend == "mjx":
        return jax.lax.scan(body, carry, step_keys)
    outs = []
    for k in step_keys:
        carry, out = body(carry, k)
        outs.append(out)
    return carry, jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *outs)


def episode_stats(carry: SkillCarry, num_steps: int) -> dict:
    """Per-env episode results [E]: success (reached at any step), timesteps to complete
    (failures count the episode cap, as the paper's tables), return, skills used."""
    success = carry.success_step >= 0
    return {"success": success.astype(jnp.float32),
            "timesteps": jnp.where(success, carry.success_step, num_steps).astype(jnp.float32),
            "return": carry.episode_return,
            "skills": carry.num_skills.astype(jnp.float32)}


def flatten(out: StepOut) -> tuple[SkillTransition, jax.Array]:
    """[T, E] step outputs -> [T * E] rows in time-major order, and their valid mask."""
    flat = lambda x: x.reshape((-1,) + x.shape[2:])
    return jax.tree_util.tree_map(flat, out.transition), flat(out.valid)


__all__ = ["Policy", "stateless", "SkillCarry", "StepOut", "make_task_env", "start",
           "initial_carry", "choose", "advance", "step", "rollout",
           "episode_stats", "flatten"]
