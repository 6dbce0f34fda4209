"""Variable-length skill execution in a batch of envs (paper section 4.3, appendix B.2).

The high-level action is a skill z; the frozen decoder pi(a | s, z) acts from the state s0
where z was chosen until the predicted target s_hat = O(T(E(s0), z)) is reached on the
preset's termination dims, `max_skill_steps` low-level steps have passed, or the episode
ends. Per low-level step every env carries its skill's state and `jnp.where` writes the
skill transition of the envs whose skill ended (never a per-env `lax.cond`). One rollout
function serves both env batches (agents/env_batch.py): a `lax.scan` for MJX, the same
two jitted half-steps around host env steps for plain MuJoCo.
"""
from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dcsl_jax.agents.env_batch import EnvBatch
from dcsl_jax.extraction.skillset import SkillSet

# policy(obs [E, D], need [E] bool, rng, policy_state) -> (z [E, Z], policy_state):
# `need` marks the envs whose skill ended (a planner plans only for those); the
# policy_state is the agent's per-env acting state (CEM's warm-start means; () for SAC).
Policy = Callable[[jax.Array, jax.Array, jax.Array, Any], tuple[jax.Array, Any]]


def stateless(fn: Callable[[jax.Array, jax.Array], jax.Array]) -> Policy:
    """A Policy from `fn(obs, rng) -> z` (SAC, the references)."""
    return lambda obs, need, rng, pstate: (fn(obs, rng), pstate)


class SkillTransition(struct.PyTreeNode):
    """One executed skill (a high-level transition); leaves [..., ...] of any batch."""
    obs: jax.Array        # [..., D] observation where the skill started (skill-obs space)
    z: jax.Array          # [..., Z] the skill, in (-1, 1)
    reward: jax.Array     # [...] summed low-level reward over the skill
    next_obs: jax.Array   # [..., D] observation where the skill ended
    terminal: jax.Array   # [...] 1.0 = true MDP termination (no bootstrap); truncation is 0
    duration: jax.Array   # [...] low-level steps the skill ran (>= 1)


class StepOut(NamedTuple):
    """A rollout's output: leaves [T, E] (time, env); `valid` where a skill ended."""
    transition: SkillTransition
    valid: jax.Array


class SkillCarry(struct.PyTreeNode):
    """Per-env skill-execution state of a batch (leaves [E, ...])."""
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
    # [E] fraction of the env's subtasks completed at its last live step (kitchen:
    # info["completed"] over the info["task_*"] flags); None where the env has none
    subtasks: Optional[jax.Array] = None
    num_subtasks: int = struct.field(pytree_node=False, default=0)


def initial_carry(skills: SkillSet, e: int, policy_state=(), info=None) -> SkillCarry:
    """The carry of E envs at an episode's start; `info` (the reset's) says whether the
    env reports subtasks."""
    zeros = lambda *shape: jnp.zeros((e,) + shape, jnp.float32)
    flags = sum(k.startswith("task_") for k in (info or {}))
    track = info is not None and "completed" in info and flags > 0
    return SkillCarry(z=zeros(skills.skill_dim), s0=zeros(skills.obs_dim),
                      target=zeros(skills.obs_dim), steps=jnp.zeros(e, jnp.int32),
                      ret=zeros(), need=jnp.ones(e, bool), alive=jnp.ones(e, bool),
                      episode_return=zeros(), success_step=jnp.full(e, -1, jnp.int32),
                      num_skills=jnp.zeros(e, jnp.int32), t=jnp.zeros((), jnp.int32),
                      policy_state=policy_state, subtasks=zeros() if track else None,
                      num_subtasks=flags if track else 0)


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


def step_results(state) -> dict:
    """What `advance` reads of an env batch's step: obs, reward, done, truncation,
    success (and completed subtasks where the env reports them)."""
    info = state.info
    out = dict(env_obs=state.obs, reward=state.reward, done=state.done,
               truncated=info["truncation"], success=info["success"])
    if "completed" in info:
        out["completed"] = info["completed"]
    return out


def advance(skills: SkillSet, max_skill_steps: int, carry: SkillCarry, env_obs, reward,
            done, truncated, success, completed=None) -> tuple[SkillCarry, StepOut]:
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
    subtasks = carry.subtasks
    if subtasks is not None:
        done_now = jnp.asarray(completed, jnp.float32) / carry.num_subtasks
        subtasks = jnp.where(carry.alive, done_now, subtasks)
    carry = carry.replace(
        ret=ret, need=ended, alive=carry.alive & ~done,
        episode_return=carry.episode_return + jnp.where(carry.alive, reward, 0.0),
        success_step=jnp.where(first, carry.t + 1, carry.success_step),
        num_skills=carry.num_skills + (carry.need & carry.alive), t=carry.t + 1,
        subtasks=subtasks)
    return carry, out


@functools.partial(jax.jit, static_argnums=(1,))
def _advance_jit(skills, max_skill_steps, carry, results):
    """`advance` compiled once for every host rollout of the same skills and shapes."""
    return advance(skills, max_skill_steps, carry, **results)


def make_rollout(envs: EnvBatch, skills: SkillSet, make_policy: Callable[[Any], Policy],
                 num_steps: int, max_skill_steps: int):
    """rollout(params, keys, rng, policy_state=()) -> (final SkillCarry, StepOut [T, E]):
    one synchronous episode of E = len(keys) envs, `num_steps` low-level steps, acting
    with the Policy `make_policy(params)`; step keys `split(rng, num_steps)`.

    MJX (`envs.host` False): a pure function (one `lax.scan`; jit it from outside).
    Plain MuJoCo: a Python loop over the same two half-steps, each jitted (the policy's
    half once per `make_policy`), with only the env step on the host."""
    if not envs.host:
        def rollout(params, keys, rng, policy_state=()):
            state = envs.reset(keys)
            carry = initial_carry(skills, len(keys), policy_state, state.info)
            policy = make_policy(params)

            def body(c, k):
                env_state, carry = c
                carry, action = choose(skills, policy, carry, env_state.obs, k)
                nxt = envs.step(env_state, action)
                carry, out = advance(skills, max_skill_steps, carry, **step_results(nxt))
                return (nxt, carry), out
            (_, carry), out = jax.lax.scan(body, (state, carry),
                                           jax.random.split(rng, num_steps))
            return carry, out
        return rollout

    choose_jit = jax.jit(lambda params, c, o, k: choose(skills, make_policy(params), c, o, k))

    def host_rollout(params, keys, rng, policy_state=()):
        state = envs.reset(keys)
        carry = initial_carry(skills, len(keys), policy_state, state.info)
        outs = []
        for k in jax.random.split(rng, num_steps):
            carry, action = choose_jit(params, carry, state.obs, k)
            state = envs.step(state, np.asarray(action))
            results = {key: np.asarray(v) for key, v in step_results(state).items()}
            carry, out = _advance_jit(skills, max_skill_steps, carry, results)
            outs.append(out)
        return carry, jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *outs)
    return host_rollout


def rollout(envs: EnvBatch, skills: SkillSet, policy: Policy, keys, rng, num_steps: int,
            max_skill_steps: int, policy_state=()) -> tuple[SkillCarry, StepOut]:
    """One episode of `policy` (no parameters): `make_rollout` run once."""
    return make_rollout(envs, skills, lambda _: policy, num_steps, max_skill_steps)(
        (), keys, rng, policy_state)


def episode_stats(carry: SkillCarry, num_steps: int) -> dict:
    """Per-env episode results [E]: success (reached at any step), timesteps to complete
    (failures count the episode cap, as the paper's tables), return, skills used, and
    the subtask fraction where the env reports subtasks."""
    success = carry.success_step >= 0
    stats = {"success": success.astype(jnp.float32),
             "timesteps": jnp.where(success, carry.success_step, num_steps).astype(jnp.float32),
             "return": carry.episode_return,
             "skills": carry.num_skills.astype(jnp.float32)}
    if carry.subtasks is not None:
        stats["subtasks"] = carry.subtasks
    return stats


__all__ = ["Policy", "stateless", "SkillTransition", "StepOut", "SkillCarry",
           "initial_carry", "choose", "step_results", "advance", "make_rollout", "rollout",
           "episode_stats"]
