"""Variable-length skill execution in a batch of envs (paper section 4.3, appendix B.2).

The high-level action is a skill z; the frozen decoder pi(a | s, z) acts from the state s0
where z was chosen until the predicted target s_hat = O(T(E(s0), z)) is reached on the
preset's termination dims, its `max_skill_steps` low-level steps have passed, or the
episode ends. Per low-level step every env carries its skill's state and `jnp.where`
writes the skill transition of the envs whose skill ended (never a per-env `lax.cond`). One rollout
body serves both env batches through their `scan` and `piece` (agents/env_batch.py): a
`lax.scan` for MJX, the same two jitted half-steps around host env steps for plain MuJoCo.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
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
    """One executed skill (a high-level transition); leaves [..., ...] of any batch. The
    observations are the high-level view: the skills' dims, then the task's goal dims."""
    obs: jax.Array        # [..., D (+ G)] observation where the skill started
    z: jax.Array          # [..., Z] the skill, in (-1, 1)
    reward: jax.Array     # [...] summed low-level reward over the skill
    next_obs: jax.Array   # [..., D (+ G)] observation where the skill ended
    terminal: jax.Array   # [...] 1.0 = true MDP termination (no bootstrap); truncation is 0
    duration: jax.Array   # [...] low-level steps the skill ran (>= 1)


# why a skill ended: its predicted target was reached, it ran its max_skill_steps, or the
# episode ended (checked in this order of precedence: episode end, target, cap). "cap" is
# the max_skill_steps reason's name in the metrics (ended_cap, eval_ended_cap), which
# committed results and scripts read
END_REASONS = ("target", "cap", "episode_end")


class StepOut(NamedTuple):
    """A rollout's output: leaves [T, E] (time, env); `valid` where a skill ended, and
    there `reason` indexes END_REASONS."""
    transition: SkillTransition
    valid: jax.Array
    reason: Optional[jax.Array] = None


class SkillCarry(struct.PyTreeNode):
    """Per-env skill-execution state of a batch (leaves [E, ...])."""
    z: jax.Array          # [E, Z] current skill
    s0: jax.Array         # [E, D (+ G)] high-level observation where it started
    target: jax.Array     # [E, D] its predicted target state
    steps: jax.Array      # [E] i32 low-level steps of the current skill
    ret: jax.Array        # [E] f32 reward summed over the current skill
    need: jax.Array       # [E] bool: take a new skill at the next step
    alive: jax.Array      # [E] bool: the episode has not ended
    episode_return: jax.Array   # [E] f32
    success_step: jax.Array     # [E] i32 first low-level step with success (-1: none yet)
    num_skills: jax.Array       # [E] i32 skills started this episode
    t: jax.Array                # [E] i32 low-level step of the episode
    policy_state: Any = ()      # the policy's per-env acting state
    # [E] fraction of the env's subtasks completed at its last live step (kitchen:
    # info["completed"] over the info["task_*"] flags); None where the env has none
    subtasks: Optional[jax.Array] = None
    num_subtasks: int = struct.field(pytree_node=False, default=0)
    # env observation dims the high-level policy sees beside the skills' (a task's goal)
    goal_dims: tuple = struct.field(pytree_node=False, default=())


def high_level_obs(skills: SkillSet, env_obs, goal_dims: tuple = ()):
    """(the skills' view of the env observation, the high-level view). The high-level
    policy and critic see the skills' dims and the task's goal dims (Meta-World: the goal
    at obs[36:39], drawn per episode, which the skills' 18 dims leave out); the skills
    keep their own view."""
    env_obs = jnp.asarray(env_obs)
    obs = skills.observe(env_obs)
    if not goal_dims:
        return obs, obs
    return obs, jnp.concatenate([obs, env_obs[..., jnp.asarray(goal_dims)]], axis=-1)


def initial_carry(skills: SkillSet, e: int, policy_state=(), info=None,
                  goal_dims: tuple = ()) -> SkillCarry:
    """The carry of E envs at an episode's start; `info` (the reset's) says whether the
    env reports subtasks; `goal_dims` the env observation dims the policy sees too."""
    zeros = lambda *shape: jnp.zeros((e,) + shape, jnp.float32)
    flags = sum(k.startswith("task_") for k in (info or {}))
    track = info is not None and "completed" in info and flags > 0
    return SkillCarry(z=zeros(skills.skill_dim), s0=zeros(skills.obs_dim + len(goal_dims)),
                      target=zeros(skills.obs_dim), steps=jnp.zeros(e, jnp.int32),
                      ret=zeros(), need=jnp.ones(e, bool), alive=jnp.ones(e, bool),
                      episode_return=zeros(), success_step=jnp.full(e, -1, jnp.int32),
                      num_skills=jnp.zeros(e, jnp.int32), t=jnp.zeros(e, jnp.int32),
                      policy_state=policy_state, subtasks=zeros() if track else None,
                      num_subtasks=flags if track else 0, goal_dims=tuple(goal_dims))


def choose(skills: SkillSet, policy: Policy, carry: SkillCarry, env_obs, rng):
    """The half of a step before the env: new skills where the last one ended, and the
    decoder's actions. Returns (carry, action); `carry.need` keeps the step's old value
    (`advance` reads it)."""
    rng_policy, rng_act = jax.random.split(rng)
    obs, view = high_level_obs(skills, env_obs, carry.goal_dims)
    need = carry.need
    fresh, policy_state = policy(view, need & carry.alive, rng_policy, carry.policy_state)
    pick = lambda new, old: jnp.where(need[:, None], new, old)
    z = pick(fresh, carry.z)
    carry = carry.replace(z=z, s0=pick(view, carry.s0),
                          target=pick(skills.skill_target(obs, fresh), carry.target),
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


def max_skill_steps_of(skills: SkillSet, max_skill_steps: Optional[int]):
    """The most low-level steps a skill runs: `max_skill_steps` where given (one for every
    member), else the skills' own (`SkillSet.rule.max_skill_steps`: data, per member of a stack)."""
    return skills.rule.max_skill_steps if max_skill_steps is None else max_skill_steps


def advance(skills: SkillSet, max_skill_steps: Optional[int], carry: SkillCarry, env_obs,
            reward, done, truncated, success, completed=None) -> tuple[SkillCarry, StepOut]:
    """The half of a step after the env (its [E] results): where each skill ended, its
    transition, and the episode bookkeeping. A skill ends at its target, after its
    max_skill_steps (`max_skill_steps_of`) or at the episode's end."""
    reward = jnp.asarray(reward, jnp.float32)
    done = jnp.asarray(done) > 0
    truncated = jnp.asarray(truncated) > 0
    next_obs, next_view = high_level_obs(skills, env_obs, carry.goal_dims)
    ret = carry.ret + reward
    reached = skills.reached(carry.target, next_obs)
    ended = reached | (carry.steps >= max_skill_steps_of(skills, max_skill_steps)) | done
    transition = SkillTransition(obs=carry.s0, z=carry.z, reward=ret, next_obs=next_view,
                                 terminal=(done & ~truncated).astype(jnp.float32),
                                 duration=carry.steps.astype(jnp.float32))
    reason = jnp.where(done, 2, jnp.where(reached, 0, 1)).astype(jnp.int32)
    out = StepOut(transition, ended & carry.alive, reason)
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


def _advance_piece(skills, max_skill_steps, carry, results):
    """`advance` over a step's results dict (one function for every rollout, so a host
    batch's jitted piece is compiled once per skills and shapes)."""
    return advance(skills, max_skill_steps, carry, **results)


def scan_steps(envs: EnvBatch, skills: SkillSet, policy: Policy, max_skill_steps: Optional[int],
               env_state, carry: SkillCarry, keys, choose_fn=None):
    """len(keys) low-level steps of the env batch from (env_state, carry) through
    `envs.scan` (one `lax.scan` on MJX; on the host a loop whose two half-steps are the
    batch's jitted pieces): (env_state, carry, StepOut [len(keys), E]). `choose_fn(carry,
    obs, key)` replaces `choose` with `policy` (a piece built once per policy)."""
    pick = choose_fn or envs.piece(lambda c, o, k: choose(skills, policy, c, o, k))
    finish = envs.piece(_advance_piece, static_argnums=(1,))

    def body(c, k):
        env_state, carry = c
        carry, action = pick(carry, env_state.obs, k)
        nxt = envs.step(env_state, action)
        carry, out = finish(skills, max_skill_steps, carry, step_results(nxt))
        return (nxt, carry), out
    (env_state, carry), out, _ = envs.scan(body, (env_state, carry), keys)
    return env_state, carry, out


def make_rollout(envs: EnvBatch, skills: SkillSet, make_policy: Callable[[Any], Policy],
                 num_steps: int, max_skill_steps: Optional[int], goal_dims: tuple = ()):
    """rollout(params, keys, rng, policy_state=()) -> (final SkillCarry, StepOut [T, E]):
    one synchronous episode of E = len(keys) envs, `num_steps` low-level steps, acting
    with the Policy `make_policy(params)` on the high-level view (`goal_dims`:
    `high_level_obs`); step keys `split(rng, num_steps)`.

    On MJX a pure function (one `lax.scan`; jit it from outside); on the host a Python
    loop over the same two half-steps, each jitted (the policy's half once per
    `make_policy`), with only the env step on the host (`scan_steps`)."""
    choose_fn = envs.piece(lambda params, c, o, k: choose(skills, make_policy(params), c, o, k))

    def rollout(params, keys, rng, policy_state=()):
        state = envs.reset(keys)
        carry = initial_carry(skills, len(keys), policy_state, state.info, goal_dims)
        _, carry, out = scan_steps(envs, skills, None, max_skill_steps, state, carry,
                                   jax.random.split(rng, num_steps),
                                   lambda c, o, k: choose_fn(params, c, o, k))
        return carry, out
    return rollout


def rollout(envs: EnvBatch, skills: SkillSet, policy: Policy, keys, rng, num_steps: int,
            max_skill_steps: Optional[int] = None, policy_state=(),
            goal_dims: tuple = ()) -> tuple[SkillCarry, StepOut]:
    """One episode of `policy` (no parameters): `make_rollout` run once."""
    return make_rollout(envs, skills, lambda _: policy, num_steps, max_skill_steps,
                        goal_dims)((), keys, rng, policy_state)


def episode_stats(carry: SkillCarry, num_steps: int) -> dict:
    """Per-env episode results [E]: success (reached at any step), timesteps to complete
    (failures count the episode's length, as the paper's tables), return, skills used, and
    the subtask fraction where the env reports subtasks."""
    success = carry.success_step >= 0
    stats = {"success": success.astype(jnp.float32),
             "timesteps": jnp.where(success, carry.success_step, num_steps).astype(jnp.float32),
             "return": carry.episode_return,
             "skills": carry.num_skills.astype(jnp.float32)}
    if carry.subtasks is not None:
        stats["subtasks"] = carry.subtasks
    return stats


def skill_end_stats(out: StepOut) -> dict:
    """Over a rollout's ended skills: the fraction that ended for each of END_REASONS
    (`ended_<reason>`) and their mean duration (`skill_duration`)."""
    valid = out.valid.astype(jnp.float32)
    n = jnp.maximum(jnp.sum(valid), 1.0)
    stats = {f"ended_{name}": jnp.sum(valid * (out.reason == k)) / n
             for k, name in enumerate(END_REASONS)}
    stats["skill_duration"] = jnp.sum(valid * out.transition.duration) / n
    return stats


def first_skill(out: StepOut):
    """Per env of a rollout [T, E], the episode's first executed skill: (obs [E, ...],
    z [E, Z]) where it started."""
    first = jnp.argmax(out.valid, axis=0)
    take = lambda x: jnp.take_along_axis(
        x, first.reshape((1, -1) + (1,) * (x.ndim - 2)), axis=0)[0]
    return take(out.transition.obs), take(out.transition.z)


def discounted_return(out: StepOut, gamma: float, per_skill: bool) -> jax.Array:
    """[E] the discounted return each env earned over its rollout's executed skills, in
    the critic's units: skill k (0-based) of an episode weighted gamma**k ("per_skill"),
    or gamma**(steps before it) (by duration)."""
    valid = out.valid.astype(jnp.float32)
    if per_skill:
        before = jnp.cumsum(valid, axis=0) - valid
    else:
        steps = valid * out.transition.duration
        before = jnp.cumsum(steps, axis=0) - steps
    return jnp.sum(valid * gamma ** before * out.transition.reward, axis=0)


def duration_histogram(out: StepOut, max_steps: int) -> jax.Array:
    """[len(END_REASONS), max_steps + 1] i32 counts of the ended skills by reason and
    duration (a duration past max_steps, e.g. under a larger max_skill_steps, is counted
    in the last bin)."""
    duration = jnp.clip(out.transition.duration.astype(jnp.int32), 0, max_steps)
    flat = (out.reason * (max_steps + 1) + duration).reshape(-1)
    counts = jnp.zeros(len(END_REASONS) * (max_steps + 1), jnp.int32)
    counts = counts.at[flat].add(out.valid.reshape(-1).astype(jnp.int32))
    return counts.reshape(len(END_REASONS), max_steps + 1)


__all__ = ["Policy", "stateless", "SkillTransition", "StepOut", "SkillCarry",
           "END_REASONS", "high_level_obs", "max_skill_steps_of", "initial_carry",
           "skill_end_stats",
           "duration_histogram", "first_skill", "discounted_return", "choose", "step_results", "advance", "scan_steps",
           "make_rollout", "rollout",
           "episode_stats"]
