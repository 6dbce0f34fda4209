"""DCSL variants that share one program: configs that differ only in the skill-length rule
(relabel on / off, eps, delta_min; relabel.LengthRule) and in their seed are members of
one vmapped extraction, as the seeds of a sweep are (DCSL, DCSL w/o relabel and the eps
ablation: one program instead of seven).

Member k computes what its own single run computes: the same init, chunk, relabel and
length summary, with the rule read as data instead of from the static cfg (tested against
the single runs). Relabels fall on the shared schedule (relabel_every is not a rule field);
a member whose rule does not relabel keeps its lengths there.
"""
from __future__ import annotations

import json
from typing import Sequence

import jax
import jax.numpy as jnp

from dcsl_jax.config import Config
from dcsl_jax.data.dataset import Dataset
from dcsl_jax.extraction.dcsl.relabel import LengthRule, length_rule
from dcsl_jax.extraction.dcsl.train import make_extract

# leaf names (Config.leaves): relabel.use_relabel, relabel.eps, relabel.delta_min
RULE_FIELDS = ("use_relabel", "eps", "delta_min")   # read through the LengthRule
MEMBER_FIELDS = RULE_FIELDS + ("seed", "method")    # may differ between members (+ train.seed)


def program_differences(members: Sequence[Config]) -> list:
    """The Config fields outside MEMBER_FIELDS where a member differs from the first:
    [(field, [value per member])]; empty when one program serves them all."""
    dicts = [json.loads(m.flat_json()) for m in members]
    keys = sorted(set().union(*dicts) - set(MEMBER_FIELDS))
    return [(k, [d.get(k) for d in dicts]) for k in keys
            if any(d.get(k) != dicts[0].get(k) for d in dicts)]


def shared_config(members: Sequence[Config]) -> Config:
    """The static Config of the program that serves `members`: the first member that
    relabels (else the first), relabeling if any member does, so the relabels of the
    shared schedule run. A ValueError names the fields that keep members apart."""
    members = list(members)
    if not members:
        raise ValueError("a variant program needs at least one member")
    differ = program_differences(members)
    if differ:
        raise ValueError("these configs cannot share one extraction program; they differ in "
                         + "; ".join(f"{k} ({', '.join(map(repr, v))})" for k, v in differ)
                         + f" (only {', '.join(MEMBER_FIELDS)} may differ)")
    return next((m for m in members if m.relabel.use_relabel), members[0])


def member_rules(members: Sequence[Config]) -> LengthRule:
    """The members' length rules stacked on a leading member axis: leaves [M]."""
    rules = [length_rule(m) for m in members]
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *rules)


def member_keys(members: Sequence[Config]) -> jax.Array:
    """[M, 2]: member k keyed PRNGKey(its seed), as its single run is."""
    return jnp.stack([jax.random.PRNGKey(m.train.seed) for m in members])


def sweep_variants(members: Sequence[Config], dataset: Dataset):
    """The whole extraction of every member as one `jit(vmap(train))` (train.make_extract
    with the rule as data): (TrainState, metrics per chunk), leaves [M, ...]. One call, no
    checkpoints (under the runner: extraction/stage.py with `variants=`)."""
    cfg = shared_config(members)
    train = make_extract(cfg, dataset)
    return jax.jit(jax.vmap(train))(member_keys(members), member_rules(members))


__all__ = ["RULE_FIELDS", "MEMBER_FIELDS", "program_differences", "shared_config",
           "member_rules", "member_keys", "sweep_variants"]
