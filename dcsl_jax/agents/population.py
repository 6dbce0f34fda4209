"""A population of downstream members -- several methods' skills x seeds -- laid out as one
program's batch: a paper row (DCSL, its ablations, SPiRL, SkiMo on one task, 5 seeds each)
is one `jit(vmap(chunk))` over its members, sharing one env batch program, exactly as a seed
sweep of one method is.

Member m * S + k is group (method) m with seed k, keyed `PRNGKey(dcfg.seed + k)` like seed
k of that method's own sweep; its skills are group m's, stacked (`skillset.stack`: the
execution rule is data, so methods that execute differently share the program). A sweep
of one method is the population of one group, so member k of a row computes what that
method's own run computes (tested bit for bit on the CPU). The metrics row of a chunk
keeps a single group's columns as a sweep writes them (`<key>`, `<key>/s<k>`) and
prefixes every column of a group of several with `<group>:`.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dcsl_jax.extraction.skillset import SkillSet, member, stack
from dcsl_jax.runner import SEP, seed_row


class Population(NamedTuple):
    names: tuple          # the groups, in member order ("" for a single method)
    seeds: int
    keys: jax.Array       # [M * S, 2] PRNG keys of the members
    skills: SkillSet      # stacked, leaves [M * S, ...]
    groups: SkillSet      # one stacked entry per group, leaves [M, ...] (references)


def make_population(groups: dict, seed: int, seeds: int, latent: bool = False) -> Population:
    """The members of `groups` ({name: SkillSet}) x `seeds` seeds from `seed` on; `latent`:
    every member keeps its own E and T (an agent that fine-tunes them, LATENT_AGENTS)."""
    names = tuple(groups)
    sets = [groups[n] for n in names]
    keys = jnp.stack([jax.random.PRNGKey(seed + k) for _ in names for k in range(seeds)])
    return Population(names=names, seeds=seeds, keys=keys,
                      skills=stack([s for s in sets for _ in range(seeds)], latent),
                      groups=stack(sets, latent))


def group_slice(tree, pop: Population, m: int):
    """Group m's members (leaves [S, ...]) of a member-stacked tree."""
    s = pop.seeds
    return jax.tree_util.tree_map(lambda x: x[m * s:(m + 1) * s], tree)


def group_skills(pop: Population, m: int) -> SkillSet:
    """Group m's skill set, as stacked (one member)."""
    return member(pop.groups, m)


def metrics_row(metrics: dict, pop: Population) -> dict:
    """One chunk's metrics row: runner.seed_row per group, prefixed `<group>:` when the
    population has several groups."""
    if len(pop.names) == 1:
        return seed_row(metrics)
    row = {}
    for m, name in enumerate(pop.names):
        row.update({f"{name}{SEP}{k}": v
                    for k, v in seed_row(group_slice(metrics, pop, m)).items()})
    return row


__all__ = ["Population", "make_population", "group_slice", "group_skills", "metrics_row"]
