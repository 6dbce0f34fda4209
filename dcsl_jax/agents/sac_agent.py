"""SPiRL's skill-prior SAC (agents/sac.py) as an Agent over a flat replay of skills."""
from __future__ import annotations

import dataclasses

import jax

from dcsl_jax.agents import replay, sac
from dcsl_jax.agents.agent import Agent
from dcsl_jax.agents.skill_env import stateless
from dcsl_jax.extraction.skillset import SkillSet


def make_sac_agent(dcfg, skills: SkillSet) -> Agent:
    """The SAC agent of a DownstreamConfig `dcfg` (its `sac` settings, `buffer_capacity`);
    pi gets the prior head's architecture, so it can start as a copy of the prior."""
    c = skills.cfg
    scfg = dataclasses.replace(dcfg.sac, policy_hidden=c.hidden, policy_layers=c.mlp_layers,
                               log_std_min=c.log_std_min, log_std_max=c.log_std_max)
    prior_fn = lambda obs: jax.lax.stop_gradient(skills.prior(obs))
    prior_head = skills.params["params"]["skill_prior_head"]

    def policy(state, explore):
        if explore:
            return stateless(lambda obs, rng: sac.sample_skill(scfg, state.policy_params, obs, rng))
        return stateless(lambda obs, rng: sac.deterministic_skill(scfg, state.policy_params, obs))

    def update(state, buffer, rng):
        k_batch, k_update = jax.random.split(rng)
        return sac.update(scfg, state, replay.sample(buffer, k_batch, scfg.batch_size),
                          prior_fn, k_update)

    return Agent(
        init=lambda rng: sac.init_sac(rng, scfg, prior_head, skills.obs_dim, skills.skill_dim),
        policy=policy, policy_state=lambda num_envs: (), update=update,
        init_buffer=lambda: replay.init_buffer(dcfg.buffer_capacity, skills.obs_dim,
                                               skills.skill_dim),
        remember=replay.add, ready=lambda buffer: buffer.size >= scfg.batch_size)


__all__ = ["make_sac_agent"]
