"""The model-based downstream agent: SkiMo's CEM planning over DCSL skills, as an `Agent`.

Pieces: skill_model/ learns E, T (from the extraction), R, twin Q and pi(z|h) from
windows of consecutive skills (seq_replay.py); cem.py plans skill sequences with them.
This file wires them into an Agent (`AGENTS["cem"]`, agents/config.py): how it acts is
`make_policy`'s docstring, when it learns (SkiMo's warm-up, distillation, burst) and how
the buffer's counters reach the policy `make_cem_agent`'s.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

from dcsl_jax.agents import seq_replay
from dcsl_jax.agents.cem import min_std_schedule, plan, plan_where, planning_horizon
from dcsl_jax.agents.agent import Agent
from dcsl_jax.agents.skill_model import networks as model_nets
from dcsl_jax.agents.skill_model import train as model_train
from dcsl_jax.data.normalize import normalize
from dcsl_jax.extraction.skillset import SkillSet


class CEMAgentState(struct.PyTreeNode):
    model: model_train.SkillModelState
    episodes: jax.Array     # i32 episodes collected before the last update
    env_steps: jax.Array    # i32 env steps (stored skills' durations) likewise


def warmup_episodes(dcfg) -> int:
    """Episodes acted with the prior before planning: CEMConfig.warmup_episodes, or SkiMo's
    `warm_up_step` env steps (CEMConfig.warmup_steps) in whole episodes."""
    w = dcfg.cem.warmup_episodes
    return math.ceil(dcfg.cem.warmup_steps / dcfg.steps_per_episode) if w is None else w


def warmup_burst(dcfg) -> int:
    """Extra updates at the end of the warm-up: CEMConfig.warmup_burst, or SkiMo's count
    at our update ratio. rolf's trainer (rolf/trainer.py) collects `warm_up_step` env
    steps without updating; SkiMo's first `update` after it (skimo_agent.py
    SkiMoAgent.update, `warm_up_training` once) adds warm_up_step * train_iter //
    train_every updates -- the updates the warm-up's data would have earned at SkiMo's
    ratio of train_iter per train_every env steps. Ours earns updates_per_episode per
    episode, so the burst is warmup_episodes * updates_per_episode."""
    b = dcfg.cem.warmup_burst
    return warmup_episodes(dcfg) * dcfg.updates_per_episode if b is None else b


def make_policy(dcfg, skills: SkillSet):
    """policy(state, explore) -> skill_env Policy; per low-level step of E envs:

      * h = E(s) with the model's (fine-tuned) encoder, on the model's input scale (the
        extraction's observation normalisation, as SkillSet applies it); the planner's
        state is [h, g] with the task's goal g (skill_model.networks.planning_fns), so R and Q
        score a plan for the episode's goal.
      * Only envs whose skill just ended (`need`) get a skill. Default: the needing envs
        are gathered M at a time (`cem.plan_where`, jnp.nonzero(size=M), M =
        CEMConfig.plan_chunk or max(1, E // 8)), planned with vmap and scattered back, in a
        `lax.while_loop` that runs ceil(#need / M) times (zero when no env needs a skill)
        -- so a step costs what its requests cost, not E plans. `CEMConfig.plan_all`
        plans all E envs every step and keeps the needing ones (the naive form;
        bench/cem_speed.py measures both). Env e always plans with key e, so both give
        the same skills (tested).
      * The per-env acting state is each env's last plan mean [E, K, Z] (CEM's warm
        start); `policy_state(E)` is zeros, which is what a rollout starts every episode
        with.
      * Horizon ramp 1 -> K and the std floor (cem.planning_horizon / min_std_schedule)
        run on the env-step counter (SkiMo's schedules use its global env step).
      * Warm-up (SkiMo's rollout, skimo_rollout.py: while step < warm_up_step the meta
        agent acts with `warmup=True`, i.e. its pi sampled instead of the planner, and
        that pi is the pretrained prior's copy): while fewer than `warmup_episodes`
        episodes were collected, exploring acts with z sampled from DCSL's prior p(z|s)
        (SkillSet.prior, the skill the prior-drawn reference draws). The gate is a
        jnp.where on the scalar counter, and the warm-up also empties the planning
        loop's request set, so no planning runs then. pi acts only through the planner
        (its proposals, its value at the horizon's end).
      * explore=False (evaluation): the plan without exploration noise. SkiMo's
        evaluation (`plan(is_train=False)`) still draws the executed elite from the
        softmax weights and only drops the std[0] noise; we follow it (cem.plan
        explore=False). Evaluation always plans (also during warm-up): the planner is
        the agent being evaluated.
    """
    ccfg, mcfg = dcfg.cem, dcfg.model
    warmup = warmup_episodes(dcfg)

    def policy(state: CEMAgentState, explore: bool):
        enc, score_fn, policy_fn = model_nets.planning_fns(mcfg, state.model, ccfg.horizon,
                                                            ccfg.score)
        horizon = planning_horizon(ccfg, state.env_steps)
        min_std = min_std_schedule(ccfg, state.env_steps)
        warm = (state.episodes < warmup) if explore else jnp.zeros((), bool)

        def act(obs, need, rng, prev_mean):
            num_envs = obs.shape[0]
            h = enc(*model_input(skills, obs))
            k_prior, k_plan = jax.random.split(rng)
            mean, log_std = skills.prior(obs[..., :skills.obs_dim])
            z_prior = (model_nets.sample_skill(mean, log_std, k_prior) if explore
                       else jnp.tanh(mean))
            keys = jax.random.split(k_plan, num_envs)
            request = need & ~warm
            if ccfg.plan_all:
                plan_one = lambda h_e, key, m_e: plan(ccfg, score_fn, policy_fn, h_e, key, m_e,
                                                      horizon, min_std, explore)
                z_all, mean_all = jax.vmap(plan_one)(h, keys, prev_mean)
                z = jnp.where(request[:, None], z_all, z_prior)
                return z, jnp.where(request[:, None, None], mean_all, prev_mean)
            size = ccfg.plan_chunk or max(1, num_envs // 8)

            def body(carry):
                z, means, left = carry
                z, means, planned = plan_where(ccfg, score_fn, policy_fn, h, keys, means, z,
                                               left, size, horizon, min_std, explore)
                return z, means, left & ~planned
            z, means, _ = jax.lax.while_loop(lambda c: jnp.any(c[2]), body,
                                             (z_prior, prev_mean, request))
            return z, means
        return act
    return policy


def model_input(skills: SkillSet, obs):
    """High-level observations [..., D (+ G)] -> (s, g): the skills' dims on SkillSet's
    normalised scale, which E reads (the latent model is the extraction's E over the
    skills' view), and the task's goal dims raw (as SAC's pi and Q take them), which R and
    Q read; g is [..., 0] for a task without a goal."""
    d = skills.obs_dim
    return normalize(obs[..., :d], skills.obs_norm), obs[..., d:]


def make_cem_agent(dcfg, skills: SkillSet) -> Agent:
    """SkiMo-style CEM agent over `skills`; registered as AGENTS["cem"].

    make_train (agents/train.py) changes the agent state only through `update`, and the
    policy sees only the agent state, so `update` copies the buffer's episode and env-step
    counts into it: a rollout's policy sees the counts of everything collected before it.

    When it learns, as SkiMo's trainer (rolf/trainer.py, skimo_agent.py):
      * no update while the rollouts are the warm-up's (rolf collects `warm_up_step` env
        steps before its first update): `update` learns only where the rollout just
        stored was planned, i.e. the episodes before it (the buffer's count less the
        rollout's num_envs, what that rollout's policy saw) are past the warm-up; before
        that it only copies the counts.
      * its first learning call, before anything else: `distill_steps` actor-only
        distillation steps on the buffer (skill_model.train.distill; SkiMo's pi is the prior's
        copy from the start, so these stand in for its pretraining and come out of no
        update budget), then `warmup_burst` extra updates (SkiMo's burst after the
        warm-up), then the call's own update.
    Both counts are traced (lax.fori_loop -> while_loop), so a call outside that moment
    runs neither. The metrics `model_updates` / `distill_steps` count what a call ran;
    `state.model.step` counts every model update (make_train's `updates` counts calls).
    """
    ccfg, mcfg = dcfg.cem, dcfg.model
    warmup, burst = warmup_episodes(dcfg), warmup_burst(dcfg)
    ecfg = skills.cfg
    max_skills = mcfg.episode_skills or max(1, dcfg.steps_per_episode // 2)
    capacity = max(1, dcfg.buffer_capacity // max_skills)     # episodes
    frozen = skills.replace(params=jax.lax.stop_gradient(skills.params))
    # the prior on the model's input scale (the batch is normalised before the update)
    prior_fn = frozen.model_prior

    def init(rng):
        model = model_train.init_skill_model(rng, mcfg, ecfg, skills.latent_params(),
                                             skills.obs_dim,
                                             skills.skill_dim, len(dcfg.goal_dims))
        zero = jnp.zeros((), jnp.int32)
        return CEMAgentState(model=model, episodes=zero, env_steps=zero)

    def batch_fn(buffer, key):
        batch = seq_replay.sample(buffer, key, mcfg.batch_size, mcfg.horizon)
        obs, goal = model_input(skills, batch["obs"])
        return {**batch, "obs": obs, "goal": goal}

    def one_update(model, buffer, key):
        k_batch, k_update = jax.random.split(key)
        return model_train.update(mcfg, model, batch_fn(buffer, k_batch), prior_fn, k_update)

    def update(state: CEMAgentState, buffer: seq_replay.SeqBuffer, rng):
        learning = buffer.episodes - dcfg.num_envs >= warmup
        first = learning & (state.model.step == 0)
        k_distill, k_burst, k_update = jax.random.split(rng, 3)
        n_distill = jnp.where(first, mcfg.distill_steps, 0)
        model, _ = model_train.distill(mcfg, state.model, lambda k: batch_fn(buffer, k),
                                       prior_fn, k_distill, n_distill)
        n_burst = jnp.where(first, burst, 0)
        model = jax.lax.fori_loop(
            0, n_burst, lambda i, m: one_update(m, buffer, jax.random.fold_in(k_burst, i))[0],
            model)
        new, metrics = one_update(model, buffer, k_update)
        model = jax.tree.map(lambda n, o: jnp.where(learning, n, o), new, model)
        metrics = {**metrics,
                   "model_updates": jnp.where(learning, 1 + n_burst, 0).astype(jnp.float32),
                   "distill_steps": n_distill.astype(jnp.float32),
                   "plan_horizon": planning_horizon(ccfg, buffer.env_steps).astype(jnp.float32),
                   "skills_dropped": buffer.dropped.astype(jnp.float32)}
        return CEMAgentState(model=model, episodes=buffer.episodes,
                             env_steps=buffer.env_steps), metrics

    return Agent(
        init=init, policy=make_policy(dcfg, skills),
        policy_state=lambda num_envs: jnp.zeros((num_envs, ccfg.horizon, skills.skill_dim)),
        init_buffer=lambda: seq_replay.init_buffer(capacity, max_skills,
                                                   skills.obs_dim + len(dcfg.goal_dims),
                                                   skills.skill_dim),
        remember=seq_replay.add,
        ready=seq_replay.has_data, update=update)


__all__ = ["CEMAgentState", "make_cem_agent", "make_policy", "model_input",
           "warmup_episodes", "warmup_burst"]
