"""Orbax checkpoints of a stage: the whole train state pytree plus its Config as JSON.

Saves are asynchronous (training continues while the previous save is written); the
manager keeps the last `keep` steps. Restoring needs an abstract target (shapes/dtypes),
which the caller builds with `jax.eval_shape` of its own init, so a checkpoint from a
different config fails loudly instead of loading into the wrong shapes. A checkpoint that
cannot be read (a truncated or missing file) is told apart from the others by
`restore_readable`, which falls back to the newest one that reads.
"""
from __future__ import annotations

import contextlib
import gc
import io
import json
import logging
import sys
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
        state=ocp.args.StandardRestore(on_this_host(_without_empty(abstract_state))),
        config=ocp.args.JsonRestore()))
    return _with_empty(out.state, abstract_state), out.config


def on_this_host(abstract):
    """`abstract` with every array leaf that names no sharding placed on this process's
    first device. Without a sharding Orbax restores onto the sharding the checkpoint was
    saved with, which fails with "Topology mismatch" wherever the saving host's devices
    are absent (a GPU's archive read on a CPU, a 2-device sweep read by one device)."""
    here = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])

    def place(leaf):
        if not hasattr(leaf, "shape") or not hasattr(leaf, "dtype"):
            return leaf
        sharding = getattr(leaf, "sharding", None)     # metadata carries no jax Sharding
        if not isinstance(sharding, jax.sharding.Sharding):
            sharding = here
        return jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=sharding)
    return jax.tree.map(place, abstract)


@contextlib.contextmanager
def _absl_quiet():
    """absl's warnings off while inside (the logger's level put back on leaving)."""
    logger = logging.getLogger("absl")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


@contextlib.contextmanager
def quiet():
    """While a read of a damaged checkpoint fails, Orbax / TensorStore print tracebacks
    from their worker threads and from the coroutines the failed read abandons (an
    "Event loop is closed" per array); inside this block they are dropped, and leaving
    it collects those coroutines first. Catch the failure inside the block: an exception
    still in flight keeps them alive. Reads still in flight when the block ends report
    the same "Event loop is closed" later, from TensorStore's threads: from then on the
    process drops that one report (`_drop_closed_loop_reports`)."""
    hook = sys.unraisablehook
    sys.unraisablehook = lambda unraisable: None
    try:
        with contextlib.redirect_stderr(io.StringIO()):
            try:
                yield
            finally:
                gc.collect()
    finally:
        sys.unraisablehook = _drop_closed_loop_reports(hook)


def _drop_closed_loop_reports(hook):
    """`hook` (a sys.unraisablehook) but for asyncio's "Event loop is closed", which
    only a callback to the loop of a finished read raises here."""
    if getattr(hook, "drops_closed_loop_reports", False):
        return hook

    def drop(unraisable):
        value = unraisable.exc_value
        if not (isinstance(value, RuntimeError) and str(value) == "Event loop is closed"):
            hook(unraisable)
    drop.drops_closed_loop_reports = True
    return drop


def read_failure(err: BaseException) -> str:
    """One short line for why a checkpoint did not read (TensorStore's messages run to
    thousands of characters of spec)."""
    text = (str(err).strip().splitlines() or [""])[0]
    for cut in (". See full TensorStore details", " [tensorstore_spec", " [source locations"):
        text = text.split(cut)[0]
    text = text if len(text) <= 160 else text[:157] + "..."
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


class UnreadableCheckpoints(ValueError):
    """No checkpoint of a folder can be read; `failures` maps step -> read_failure."""

    def __init__(self, directory, failures: dict):
        self.failures = failures
        listed = "; ".join(f"step {s}: {why}" for s, why in failures.items())
        super().__init__(f"{directory}: no checkpoint can be read ({listed})")


def restore_readable(mngr: ocp.CheckpointManager, abstract_state):
    """(state, step, skipped) from the newest checkpoint that reads, where `skipped`
    maps each newer step that did not to its read_failure. None for the state and step
    when there is no checkpoint; UnreadableCheckpoints when none reads."""
    failures = {}
    for step in sorted(mngr.all_steps(), reverse=True):
        with quiet():
            try:
                state, _ = restore(mngr, abstract_state, step)
            except Exception as err:    # any failed read: Orbax raises bare Exception
                failures[step] = read_failure(err)
        if step not in failures:
            return state, step, failures
    if failures:
        raise UnreadableCheckpoints(mngr.directory, failures)
    return None, None, failures


def saved_steps(directory) -> list[int]:
    """The steps checkpointed under `directory` (a stage's `checkpoints/`), ascending."""
    if not Path(directory).is_dir():
        return []
    mngr = manager(directory, async_save=False)
    try:
        return sorted(mngr.all_steps())
    finally:
        mngr.close()


def load_stage(directory, init_fn, step: Optional[int] = None):
    """Restore a finished stage from `<run>/checkpoints`: init_fn() builds the target shapes."""
    mngr = manager(directory, async_save=False)
    try:
        return restore(mngr, jax.eval_shape(init_fn), step)
    finally:
        mngr.close()


def load_tree(directory, step: Optional[int] = None) -> dict:
    """The saved state at `step` (default: latest) as nested dicts of arrays, shaped by
    the checkpoint's own metadata and placed on this host (`on_this_host`): what a later
    stage needs when it only reads parts (e.g. the skills read `params` and never need the
    dataset-sized `lengths`)."""
    if not Path(directory).is_dir():
        raise FileNotFoundError(f"{directory}: no checkpoints folder")
    mngr = manager(directory, async_save=False)
    try:
        step = mngr.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"{mngr.directory}: no checkpoint to restore")
        with _absl_quiet():     # "no _CHECKPOINT_METADATA" in an item folder: by design
            saved = ocp.StandardCheckpointer().metadata(
                Path(mngr.directory) / str(step) / "state").item_metadata
        saved = getattr(saved, "tree", saved)
        out = mngr.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(on_this_host(saved))))
        return out.state
    finally:
        mngr.close()
