"""Orbax checkpoints of a stage: the whole train state pytree plus its Config as JSON.

Saves are asynchronous (training continues while the previous save is written); the
manager keeps the last `keep` steps. Restoring needs an abstract target (shapes/dtypes),
which the caller builds with `jax.eval_shape` of its own init, so a checkpoint from a
different config fails loudly instead of loading into the wrong shapes.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp


def manager(directory, keep: int = 3, async_save: bool = True) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                           enable_async_checkpointing=async_save)
    return ocp.CheckpointManager(Path(directory).absolute(), options=options)


def _without_empty(tree):
    """`tree` with its zero-size leaves left out (None): Orbax refuses to save them, and
    their shape and dtype, which the restore target holds, are all there is to them
    (e.g. an MJX model's empty `act` in a downstream state that carries env states)."""
    return jax.tree_util.tree_map(lambda x: None if x.size == 0 else x, tree)


def _with_empty(restored, abstract):
    """The restored tree with the zero-size leaves of `abstract` put back as zeros."""
    leaves, treedef = jax.tree_util.tree_flatten(abstract)
    kept = iter(jax.tree_util.tree_leaves(restored))
    full = [jnp.zeros(a.shape, a.dtype, device=getattr(a, "sharding", None))
            if a.size == 0 else next(kept) for a in leaves]
    return jax.tree_util.tree_unflatten(treedef, full)


def save(mngr: ocp.CheckpointManager, step: int, state, config_json: str) -> None:
    mngr.save(step, args=ocp.args.Composite(
        state=ocp.args.StandardSave(_without_empty(state)),
        config=ocp.args.JsonSave(json.loads(config_json))))


def restore(mngr: ocp.CheckpointManager, abstract_state, step: Optional[int] = None):
    """(state, config dict) at `step` (default: the latest)."""
    step = mngr.latest_step() if step is None else step
    if step is None:
        raise FileNotFoundError(f"{mngr.directory}: no checkpoint to restore")
    out = mngr.restore(step, args=ocp.args.Composite(
        state=ocp.args.StandardRestore(_without_empty(abstract_state)),
        config=ocp.args.JsonRestore()))
    return _with_empty(out.state, abstract_state), out.config


def load_stage(directory, init_fn, step: Optional[int] = None):
    """Restore a finished stage from `<run>/checkpoints`: init_fn() builds the target shapes."""
    mngr = manager(directory, async_save=False)
    try:
        return restore(mngr, jax.eval_shape(init_fn), step)
    finally:
        mngr.close()


def load_tree(directory, step: Optional[int] = None) -> dict:
    """The saved state at `step` (default: latest) as nested dicts of arrays, without a
    target: what a later stage needs when it only reads parts (e.g. the skills read
    `params` and never need the dataset-sized `lengths`)."""
    if not Path(directory).is_dir():
        raise FileNotFoundError(f"{directory}: no checkpoints folder")
    mngr = manager(directory, async_save=False)
    try:
        step = mngr.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"{mngr.directory}: no checkpoint to restore")
        out = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore()))
        return out.state
    finally:
        mngr.close()
