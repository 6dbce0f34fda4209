"""Learner health: a non-finite update never trains on, and one rule says whether a member
of a run is healthy.

The guard (`guarded_update`) runs inside the training loops (agents/train.py, stream.py):
an update whose new agent state or metrics are not all finite is dropped
(`jnp.where(ok, new, old)`, per member under vmap, so the other members of a population
go on bit for bit), and the member stops updating for good: `DownstreamState.halted`
records the episode count at which it broke (-1: never). It goes on collecting and
being evaluated with its last finite parameters, and every table counts it as a failure
with a mark.

The rule (`HealthRule`, `member_health`) reads the readings every evaluation row carries
(SAC's `critic_health`, agents/sac.py; `halted`): finite; max |Q| within the task's value
bound (sac.value_bounds: the reward range over the longest skill, over 1 - gamma); the TD
error under a stated fraction of Q's scale; and, on tasks whose episodes end at success,
Q's overestimation of the return the greedy policy then earned under a stated factor.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp

# metrics a chunk reduces by their largest value over its updates (the rest by the mean)
MAX_KEYS = ("q_abs_max",)


def all_finite(tree) -> jax.Array:
    """bool []: every floating leaf of `tree` is finite."""
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree)
              if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.bool_(True)


def tree_where(ok, new, old):
    return jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, old)


def guarded_update(update: Callable) -> Callable:
    """step(agent_state, buffer, rng, live) -> (agent_state, metrics, ok, broke) from an
    agent's `update`: the update is kept only where `live` (the buffer is ready and the
    member has not halted) and its result is finite (`ok`); `broke` marks a live update
    that came out non-finite, after which the caller halts the member."""
    def step(agent_state, buffer, rng, live):
        new, metrics = update(agent_state, buffer, rng)
        finite = all_finite(new) & all_finite(metrics)
        ok = live & finite
        return tree_where(ok, new, agent_state), metrics, ok, live & ~finite
    return step


def reduce_metrics(stacked: dict, weight) -> dict:
    """A chunk's metrics from its updates' ([U] leaves) and their weights ([U], 1 where
    the update was kept): the weighted mean, the largest kept value for MAX_KEYS; 0 where
    no update was kept."""
    w = weight.astype(jnp.float32)
    n = jnp.maximum(jnp.sum(w), 1.0)
    out = {}
    for k, v in stacked.items():
        if k in MAX_KEYS:
            kept = jnp.max(jnp.where(w > 0, v, -jnp.inf), initial=-jnp.inf)  # U may be 0
            out[k] = jnp.where(jnp.sum(w) > 0, kept, 0.0)
        else:
            out[k] = jnp.sum(jnp.where(w > 0, v, 0.0)) / n
    return out


def accumulate(acc: dict, metrics: dict, ok) -> dict:
    """A running (sum, or max for MAX_KEYS) of kept updates' metrics; finish with
    `finish_accumulated(acc, count)`."""
    out = {}
    for k, v in metrics.items():
        if k in MAX_KEYS:
            out[k] = jnp.where(ok, jnp.maximum(acc[k], v), acc[k])
        else:
            out[k] = acc[k] + jnp.where(ok, v, 0.0)
    return out


def finish_accumulated(acc: dict, count) -> dict:
    n = jnp.maximum(count.astype(jnp.float32), 1.0)
    return {k: (v if k in MAX_KEYS else v / n) for k, v in acc.items()}


def zero_accumulator(probe: dict) -> dict:
    return {k: jnp.zeros(s.shape, s.dtype) for k, s in probe.items()}


def halt(halted, broke, episodes):
    """The member's halting episode after a chunk of updates in which one `broke`."""
    return jnp.where((halted < 0) & broke, episodes, halted)


@dataclass(frozen=True)
class HealthRule:
    """When a member counts as healthy at an evaluation. Fixed before any study used it:

    - finite: no update came out non-finite (`halted` < 0);
    - |Q| <= q_bound_factor x the task's value bound (max |lo|, |hi| of sac.value_bounds);
      factor 1: an exact Q never leaves it;
    - td_rel <= td_rel_max: the critic's RMS TD error at most the RMS of its values
      (sac.critic_health; a fresh critic of zeros reads 1): above it the critic no
      longer fits its own target at all;
    - overestimation (mean Q(s0, z0) - mean discounted return on the evaluation episodes,
      tasks that end at success) <= overestimation_factor x (|return| + r_max): Q claims
      at most about double what the policy then earned."""
    q_bound_factor: float = 1.0
    td_rel_max: float = 1.0
    overestimation_factor: float = 1.0


HEALTH_RULE = HealthRule()


def member_health(row: dict, bound: float, r_max: float, rule: HealthRule = HEALTH_RULE,
                  suffix: str = "") -> dict:
    """{healthy, reasons} of one member at one evaluation row (metrics.csv's, keys
    `<key><suffix>`: "" for one seed, "/s<k>" for seed k of a sweep). Missing readings
    count against health only where they are needed: a row with no `q_abs_max` is
    judged on the rest."""
    get = lambda k: row.get(f"{k}{suffix}")
    reasons = []
    halted = get("halted")
    if halted is not None and float(halted) >= 0:
        reasons.append(f"non-finite update at episode {int(float(halted))}")
    for k in ("q_abs_max", "q", "q_target", "critic_loss", "alpha"):
        v = get(k)
        if v is not None and not math.isfinite(float(v)):
            reasons.append(f"{k} is not finite")
    q_max = get("q_abs_max")
    if q_max is not None and math.isfinite(float(q_max)) and \
            float(q_max) > rule.q_bound_factor * bound:
        reasons.append(f"max |Q| {float(q_max):.3g} > bound {rule.q_bound_factor * bound:.3g}")
    td = get("td_rel")
    if td is not None and math.isfinite(float(td)) and float(td) > rule.td_rel_max:
        reasons.append(f"TD error {float(td):.3g} of Q's scale > {rule.td_rel_max}")
    over, ret = get("eval_q_overestimation"), get("eval_discounted_return")
    if over is not None and ret is not None and math.isfinite(float(over)):
        limit = rule.overestimation_factor * (abs(float(ret)) + r_max)
        if float(over) > limit:
            reasons.append(f"Q overestimates the return by {float(over):.3g} > {limit:.3g}")
    return {"healthy": not reasons, "reasons": reasons}


def health_bound(bounds) -> float:
    """The |Q| bound of a (lo, hi) value interval."""
    lo, hi = bounds
    return max(abs(hi), abs(lo)) if math.isfinite(lo) else abs(hi)


def run_health(rows: list, seeds: int, bound: float, r_max: float,
               rule: HealthRule = HEALTH_RULE) -> dict:
    """Per seed of a run's (or a group's) metrics rows: healthy at every evaluation,
    the first unhealthy episode and its reasons."""
    out = []
    for k in range(seeds):
        suffix = f"/s{k}" if seeds > 1 else ""
        first: Optional[dict[str, Any]] = None
        for row in rows:
            h = member_health(row, bound, r_max, rule, suffix)
            if not h["healthy"] and first is None:
                first = {"episode": int(float(row.get("episode", -1))),
                         "reasons": h["reasons"]}
        out.append({"healthy": first is None, "first_unhealthy": first})
    return {"rule": rule.__dict__, "bound": bound, "per_seed": out,
            "healthy": all(s["healthy"] for s in out)}


__all__ = ["MAX_KEYS", "all_finite", "guarded_update", "reduce_metrics", "accumulate",
           "finish_accumulated", "zero_accumulator", "halt", "HealthRule", "HEALTH_RULE",
           "member_health", "health_bound", "run_health", "tree_where"]
