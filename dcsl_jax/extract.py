"""Skill extraction (Algorithm 1): train state, jitted train step, lax.scan chunks,
periodic relabel, and the Stage that the shared runner (dcsl_jax/runner.py) drives.

The device side is pure: `train_step(state, dataset, cfg)` and
`train_chunk(state, dataset, cfg, num_active)` are jitted once per Config. The host loop
(the runner) only moves metrics off the device once per chunk. Relabeling (every
cfg.relabel_every steps, after that step's update, as in Algorithm 1) and checkpoints fall
on chunk boundaries: cfg.chunk_steps divides both intervals. A final partial chunk runs
the same compiled scan with the surplus steps masked out (no recompile).
"""
from __future__ import annotations

import functools
from pathlib import Path
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from dcsl_jax.config import Config
from dcsl_jax.data.dataset import (Dataset, initial_lengths, sample_batch, start_table,
                                   valid_starts)
from dcsl_jax.losses import total_loss
from dcsl_jax.model import init_params
from dcsl_jax.relabel import length_stats, make_probe, relabel, relabel_stats


class TrainState(struct.PyTreeNode):
    """Everything a run needs to continue bit-identically; what Orbax saves."""
    params: dict
    opt_state: optax.OptState
    lengths: jax.Array       # [N] i32 skill length H_t per start
    step: jax.Array          # i32 number of updates done
    rng: jax.Array           # PRNG key (raw uint32[2])


def make_optimizer(cfg: Config) -> optax.GradientTransformation:
    """Adam(lr) as in the paper; with cfg.flat_optimizer the ~60 parameter leaves are
    updated as one flat vector (same arithmetic, far fewer GPU kernel launches)."""
    adam = optax.adam(cfg.lr)
    return optax.flatten(adam) if cfg.flat_optimizer else adam


def init_train_state(rng: jax.Array, cfg: Config, dataset: Dataset) -> TrainState:
    """Fresh parameters, Adam state, initial lengths H_t = cfg.init_length (where it fits)."""
    if dataset.obs_dim != cfg.obs_dim or dataset.action_dim != cfg.action_dim:
        raise ValueError(f"dataset has obs/action dims {dataset.obs_dim}/{dataset.action_dim}, "
                         f"config expects {cfg.obs_dim}/{cfg.action_dim}")
    rng_params, rng = jax.random.split(rng)
    params = init_params(rng_params, cfg)
    return TrainState(params=params, opt_state=make_optimizer(cfg).init(params),
                      lengths=initial_lengths(dataset, cfg), step=jnp.zeros((), jnp.int32),
                      rng=rng)


def _update(state: TrainState, dataset: Dataset, starts, num_starts, cfg: Config):
    rng, rng_batch, rng_loss = jax.random.split(state.rng, 3)
    batch = sample_batch(rng_batch, dataset, state.lengths, starts, num_starts, cfg)
    grad_fn = jax.value_and_grad(total_loss, has_aux=True)
    (_, metrics), grads = grad_fn(state.params, batch, rng_loss, cfg)
    updates, opt_state = make_optimizer(cfg).update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics = {**metrics, "grad_norm": optax.global_norm(grads)}
    return state.replace(params=params, opt_state=opt_state, step=state.step + 1,
                         rng=rng), metrics


@functools.partial(jax.jit, static_argnames="cfg")
def train_step(state: TrainState, dataset: Dataset, cfg: Config):
    """One gradient step on a batch of valid skill windows: (state, metrics)."""
    return _update(state, dataset, *start_table(valid_starts(dataset, state.lengths)), cfg)


def _train_chunk(state: TrainState, dataset: Dataset, cfg: Config, num_active):
    starts, num_starts = start_table(valid_starts(dataset, state.lengths))

    def body(carry, i):
        new, metrics = _update(carry, dataset, starts, num_starts, cfg)
        active = i < num_active
        carry = jax.tree_util.tree_map(lambda a, b: jnp.where(active, a, b), new, carry)
        return carry, jax.tree_util.tree_map(lambda m: jnp.where(active, m, 0.0), metrics)

    state, metrics = jax.lax.scan(body, state, jnp.arange(cfg.chunk_steps),
                                  unroll=cfg.scan_unroll)
    count = jnp.maximum(jnp.minimum(num_active, cfg.chunk_steps), 1).astype(jnp.float32)
    return state, jax.tree_util.tree_map(lambda m: jnp.sum(m, 0) / count, metrics)


train_chunk = jax.jit(_train_chunk, static_argnames="cfg")
train_chunk.__doc__ = """cfg.chunk_steps updates in one lax.scan; steps >= num_active are
masked out (state unchanged). Returns (state, metrics averaged over the active steps)."""


@functools.partial(jax.jit, static_argnames="cfg")
def relabel_state(state: TrainState, dataset: Dataset, cfg: Config) -> TrainState:
    """The state with lengths relabeled by the current similarity function."""
    return state.replace(lengths=relabel(state.params, dataset, state.lengths, cfg))


@functools.partial(jax.jit, static_argnames="cfg")
def lengths_summary(lengths, dataset: Dataset, cfg: Config) -> dict:
    return length_stats(lengths, valid_starts(dataset, lengths), cfg)


def make_extract(cfg: Config, dataset: Dataset):
    """The whole extraction as one pure function: `train(rng) -> (TrainState, metrics
    per chunk)`, cfg.steps updates in lax.scan chunks with the relabels of Algorithm 1.

    A seed sweep is `jax.jit(jax.vmap(train))(keys)`: one program, one dataset on the
    device, each seed its own params, optimizer state, lengths and PRNG stream. Relabels
    fall on the same chunks for every seed, so the relabel branch is chosen by the
    (unbatched) chunk schedule, not by the (batched) step counter: under vmap it stays a
    real branch. Equal to `extract(cfg, dataset=dataset)` with `cfg.seed` = the key's seed
    (tested)."""
    from dcsl_jax.runner import chunk_plan
    plan = np.array(chunk_plan(0, cfg.steps, cfg.chunk_steps, cfg.checkpoint_every), np.int32)
    relabel_after = cfg.use_relabel & (np.cumsum(plan) % cfg.relabel_every == 0)

    def train(rng):
        state = init_train_state(rng, cfg, dataset)

        def body(state, xs):
            n, again = xs
            state, metrics = _train_chunk(state, dataset, cfg, n)
            state = jax.lax.cond(again, lambda s: s.replace(
                lengths=relabel(s.params, dataset, s.lengths, cfg)), lambda s: s, state)
            return state, metrics
        return jax.lax.scan(body, state, (jnp.asarray(plan), jnp.asarray(relabel_after)))
    return train


def sweep_extract(cfg: Config, dataset: Dataset, keys: jax.Array, mesh=None):
    """A seed sweep of the whole extraction: `make_extract`'s train vmapped over `keys`
    [S, 2], returning (TrainState, metrics) with a leading seed axis. With a mesh of
    several devices (sharding.seed_mesh) the seeds are split over them (S must be a
    multiple of the device count) and the dataset is replicated: one copy per device,
    passed as an argument (not baked into the program as a constant). One call, no
    checkpoints (the runner-driven `make extract SEEDS=n` is another issue)."""
    from dcsl_jax import sharding
    sweep = sharding.seed_vmap(lambda key, data: make_extract(cfg, data)(key), mesh,
                               in_axes=(0, None))
    if mesh is not None and mesh.size > 1:
        sharding.check_even(keys.shape[0], mesh)
        keys, dataset = sharding.shard_seeds(keys, mesh), sharding.replicate(dataset, mesh)
    return sweep(keys, dataset)


# ====================================================================== the stage
RUN_FILES = ("config.json", "metrics.csv", "checkpoints", "skill_lengths.png",
             "training_curves.png", "skill_lengths.npy", "summary.txt", "relabels.jsonl",
             "skill_lengths_history.png", "lengths_along_trajectories.png")


def relabel_with_stats(state: TrainState, dataset: Dataset, cfg: Config, probe, log):
    """relabel_state plus its statistics (relabel.relabel_stats on `probe`) recorded in
    `log` (relabel_log.RelabelLog); returns (state, the metrics.csv scalars)."""
    before = state.lengths
    state = relabel_state(state, dataset, cfg)
    stats = relabel_stats(state.params, dataset, before, state.lengths, probe, cfg)
    return state, log.record(int(state.step), stats, cfg)


def make_stage(cfg: Config, dataset: Dataset, run_dir=None) -> "Stage":
    """Skill extraction as a runner Stage: chunks of cfg.chunk_steps updates, a relabel
    after every chunk that ends on a multiple of cfg.relabel_every, its statistics in
    <run_dir>/relabels.jsonl (kept in memory without a run_dir)."""
    from dcsl_jax.relabel_log import RelabelLog
    from dcsl_jax.runner import Stage

    log = RelabelLog(Path(run_dir) / "relabels.jsonl" if run_dir is not None else None)
    probe = make_probe(dataset, cfg)

    def advance(state, n):
        log.start(int(state.step))
        state, metrics = train_chunk(state, dataset, cfg, jnp.int32(n))
        row = {k: float(v) for k, v in jax.device_get(metrics).items()}
        if cfg.use_relabel and int(state.step) % cfg.relabel_every == 0:
            state, stats = relabel_with_stats(state, dataset, cfg, probe, log)
            row.update(stats)
        row.update({k: float(v) for k, v in
                    jax.device_get(lengths_summary(state.lengths, dataset, cfg)).items()})
        return state, row

    def finish(state, rows, run_dir, first_chunk_s):
        summary = _summarize(cfg, state, dataset, rows, first_chunk_s, run_dir)
        if run_dir:
            _write_artifacts(run_dir, cfg, state, dataset, rows, summary, log.records)
        return summary

    return Stage(name=f"extract {cfg.env}", config_json=cfg.to_json(), total=cfg.steps,
                 chunk=cfg.chunk_steps,
                 init=lambda: init_train_state(jax.random.PRNGKey(cfg.seed), cfg, dataset),
                 advance=advance, count=lambda state: int(state.step), finish=finish,
                 checkpoint_every=cfg.checkpoint_every, keep_checkpoints=cfg.keep_checkpoints,
                 unit="step", may_change=("steps",), run_files=RUN_FILES,
                 postfix=lambda row: {"loss": f"{row['loss_total']:.3f}",
                                      "H": f"{row['H_mean']:.1f}"})


def extract(cfg: Config, run_dir=None, *, dataset: Optional[Dataset] = None,
            dataset_path=None, data_dir=None, resume: bool = False, progress: bool = True,
            on_chunk: Optional[Callable[[int, TrainState], None]] = None):
    """Run skill extraction for cfg.steps updates; returns (final TrainState, summary dict).

    The host side is the shared runner (dcsl_jax/runner.py). With `run_dir`, writes
    config.json, metrics.csv, Orbax checkpoints (async, keep last cfg.keep_checkpoints),
    skill_lengths.png/.npy, training_curves.png, summary.txt/.json. `resume=True`
    continues from the latest checkpoint in run_dir and ends bit-identical to an
    uninterrupted run. `on_chunk(step, state)` is called after every chunk (tests use it
    to interrupt a run).
    """
    from dcsl_jax.data import load_dataset
    from dcsl_jax.runner import run

    if dataset is None:
        dataset = load_dataset(dataset_path, cfg, data_dir=data_dir, progress=progress)
    return run(make_stage(cfg, dataset, run_dir), run_dir, resume=resume, progress=progress,
               on_chunk=on_chunk)


def _summarize(cfg, state, dataset, rows, compile_s, run_dir) -> dict:
    stats = {k: float(v) for k, v in
             jax.device_get(lengths_summary(state.lengths, dataset, cfg)).items()}
    last = rows[-1] if rows else {}
    timed = [float(r["steps_per_s"]) for r in rows[1:]] or [float(last.get("steps_per_s", 0))]
    return {"env": cfg.env, "steps": int(state.step), "dataset_size": int(dataset.size),
            "final": {k: float(last[k]) for k in ("loss_total", "loss_embedding",
                      "loss_contrastive", "loss_target", "bc_nll", "nce",
                      "contrastive_acc") if k in last},
            "lengths": stats, "steps_per_s": float(np.median(timed)) if timed else 0.0,
            "first_chunk_s": compile_s, "device": str(jax.devices()[0]),
            "run_dir": str(run_dir) if run_dir else None}


def _write_artifacts(run_dir: Path, cfg, state, dataset, rows, summary, relabels) -> None:
    from dcsl_jax.plots import (plot_lengths_along_trajectories, plot_length_history,
                                plot_skill_lengths, plot_training_curves)
    lengths = np.asarray(state.lengths)
    valid = np.asarray(valid_starts(dataset, state.lengths))
    np.save(run_dir / "skill_lengths.npy", lengths)
    plot_skill_lengths(lengths[valid], cfg, run_dir / "skill_lengths.png")
    plot_training_curves(rows, cfg, run_dir / "training_curves.png")
    plot_length_history(relabels, cfg, run_dir / "skill_lengths_history.png")
    plot_lengths_along_trajectories(np.asarray(dataset.observations),
                                    np.asarray(dataset.episode_end), lengths, valid, cfg,
                                    run_dir / "lengths_along_trajectories.png")
    (run_dir / "summary.txt").write_text(format_summary(summary) + "\n")


def format_summary(summary: dict) -> str:
    L = summary["lengths"]
    lines = [f"DCSL skill extraction — {summary['env']}  ({summary['device']})",
             f"  steps {summary['steps']}, dataset {summary['dataset_size']} transitions, "
             f"{summary['steps_per_s']:.0f} steps/s (first chunk incl. compile "
             f"{(summary['first_chunk_s'] or 0):.1f} s)",
             "  final losses: " + ", ".join(f"{k} {v:.4f}" for k, v in summary["final"].items()),
             f"  skill length H over {int(L['valid_starts'])} valid starts: mean {L['H_mean']:.2f}, "
             f"p5 {L['H_p5']:.0f}, median {L['H_p50']:.0f}, p95 {L['H_p95']:.0f}, "
             f"range [{L['H_min']:.0f}, {L['H_max']:.0f}]"]
    if summary.get("run_dir"):
        lines.append(f"  run directory: {summary['run_dir']} (config.json, metrics.csv, "
                     "checkpoints/, skill_lengths.png, training_curves.png, summary.txt)")
    return "\n".join(lines)
