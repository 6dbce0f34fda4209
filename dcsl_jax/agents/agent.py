"""The interface every skill-level agent implements: pure functions of pytrees."""
from __future__ import annotations

from typing import Any, Callable, NamedTuple, Optional

import jax

from dcsl_jax.agents.skill_env import Policy, StepOut


class Agent(NamedTuple):
    """A skill-level agent in the house pattern.

    policy(state, explore) is a skill_env Policy (obs, need, rng, policy_state) ->
    (z, policy_state); `explore` False is the greedy evaluation policy. An agent keeps its
    own kind of replay (`init_buffer`, `remember` of a rollout's [T, E] StepOut, `ready`)
    and `update(state, buffer, rng) -> (state, metrics)` samples from it: SAC a flat
    buffer of skill transitions, a model-based agent sequences of consecutive skills."""
    init: Callable[[jax.Array], Any]
    policy: Callable[[Any, bool], Policy]
    policy_state: Callable[[int], Any]          # num_envs -> initial per-env acting state
    init_buffer: Callable[[], Any]
    remember: Callable[[Any, StepOut], Any]
    ready: Callable[[Any], jax.Array]            # bool: enough data for an update
    update: Callable[[Any, Any, jax.Array], tuple]
    # `remember` takes chunks of streaming collection (partial episodes), not only whole
    # synchronous episodes (agents/stream.py)
    streams: bool = False
    # readings(state, out) -> {name: []} of the agent's own estimates on a greedy
    # evaluation rollout (SAC: Q(s0, z0) against the discounted return earned); None: none
    readings: Optional[Callable[[Any, StepOut], dict]] = None


__all__ = ["Agent"]
