"""SPiRL's skill-prior SAC (agents/sac.py) as an Agent over a flat replay of skills."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from dcsl_jax.agents import optimism, replay, sac
from dcsl_jax.agents.agent import Agent
from dcsl_jax.agents.skill_env import discounted_return, first_skill, stateless
from dcsl_jax.data.normalize import normalize
from dcsl_jax.extraction.skillset import SkillSet
from dcsl_jax.tasks import get_task


def network_input(skills: SkillSet, obs):
    """What pi, Q and the prior take of a high-level observation [..., D (+ G)]: the
    skills' dims on the scale the prior was trained on (the extraction's observation
    normalisation, as SkillSet applies it; identity without), then the goal dims raw.
    So pi, a copy of the prior head, equals the prior at initialisation under every
    extraction switch."""
    d = skills.obs_dim
    s = normalize(obs[..., :d], skills.obs_norm)
    return s if obs.shape[-1] == d else jnp.concatenate([s, obs[..., d:]], axis=-1)


def make_sac_agent(dcfg, skills: SkillSet) -> Agent:
    """The SAC agent of a DownstreamConfig `dcfg` (its `sac` settings, `buffer_capacity`,
    the task's goal dims); pi gets the prior head's architecture, so it starts as a copy
    of the prior (plus zero weights on the goal dims), and the value bounds are the task's
    reward range over the longest skill executed (sac_bounds)."""
    c = skills.cfg
    scfg = dataclasses.replace(dcfg.sac, policy_hidden=c.model.hidden, policy_layers=c.model.mlp_layers,
                               log_std_min=c.model.log_std_min, log_std_max=c.model.log_std_max)
    scfg = dataclasses.replace(scfg, q_bounds=sac_bounds(dcfg, skills))
    goal_dim, obs_dim = len(dcfg.goal_dims), skills.obs_dim
    frozen = skills.replace(params=jax.lax.stop_gradient(skills.params))
    prior_fn = lambda x: frozen.model_prior(x[..., :obs_dim])   # x: network_input
    view = lambda obs: network_input(skills, obs)

    def policy(state, explore):
        if explore and scfg.explore_beta is not None:
            return stateless(lambda obs, rng: optimism.optimistic_skill(
                scfg, state.policy_params, state.q_params, view(obs), rng))
        if explore:
            return stateless(lambda obs, rng: sac.sample_skill(scfg, state.policy_params,
                                                               view(obs), rng))
        return stateless(lambda obs, rng: sac.deterministic_skill(scfg, state.policy_params,
                                                                  view(obs)))

    def update(state, buffer, rng):
        k_batch, k_update = jax.random.split(rng)
        batch = replay.sample(buffer, k_batch, scfg.batch_size)
        batch = batch.replace(obs=view(batch.obs), next_obs=view(batch.next_obs))
        return sac.update(scfg, state, batch, prior_fn, k_update)

    def readings(state, out):
        """Q's overestimation on a greedy rollout: the critics' (min, as the target
        takes) Q(s0, z0) of each episode's first skill against the discounted return
        the policy then earned, means over the episodes. Exact where the episode ended
        by termination; where it was truncated the return stops at the time limit while
        Q bootstraps past it, so there the difference is an upper bound. The return is
        the task's reward alone: the soft Q also carries -alpha KL(pi || p) of the later
        skills, which only lowers it, so a runaway upward still shows in full."""
        obs0, z0 = first_skill(out)
        q0 = jnp.min(sac.q_values(scfg, state.q_params, view(obs0), z0), axis=0)
        ret = scfg.reward_scale * discounted_return(out, scfg.gamma,
                                                    scfg.discount == "per_skill")
        return {"q0": jnp.mean(q0), "discounted_return": jnp.mean(ret),
                "q_overestimation": jnp.mean(q0 - ret)}

    return Agent(
        init=lambda rng: sac.init_sac(rng, scfg, skills.prior_head, obs_dim, skills.skill_dim,
                                      goal_dim),
        policy=policy, policy_state=lambda num_envs: (), update=update,
        init_buffer=lambda: replay.init_buffer(dcfg.buffer_capacity, obs_dim + goal_dim,
                                               skills.skill_dim),
        remember=replay.add, ready=lambda buffer: buffer.size >= scfg.batch_size,
        streams=True, readings=readings)


def sac_bounds(dcfg, skills: SkillSet) -> tuple[float, float]:
    """sac.value_bounds of dcfg's SAC on its task, for skills of at most the executed
    max_skill_steps (dcfg.max_skill_steps, else the skills' longest)."""
    steps = dcfg.max_skill_steps or skills.max_skill_steps
    return sac.value_bounds(dcfg.sac, get_task(dcfg.task).reward_range, steps)


__all__ = ["make_sac_agent", "network_input", "sac_bounds"]
