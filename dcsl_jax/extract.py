"""Skill extraction (Algorithm 1): train state, jitted train step, lax.scan chunks,
periodic relabel, and the host loop that logs, checkpoints and resumes.

The device side is pure: `train_step(state, dataset, cfg)` and
`train_chunk(state, dataset, cfg, num_active)` are jitted once per Config. The host loop
(`extract`) only moves metrics off the device once per chunk. Relabeling (every
cfg.relabel_every steps, after that step's update, as in Algorithm 1) and checkpoints fall
on chunk boundaries: cfg.chunk_steps divides both intervals. A final partial chunk runs
the same compiled scan with the surplus steps masked out (no recompile).
"""
from __future__ import annotations

import csv
import dataclasses
import functools
import json
import os
import time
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
from dcsl_jax.relabel import length_stats, relabel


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


@jax.jit
def lengths_summary(lengths, dataset: Dataset) -> dict:
    return length_stats(lengths, valid_starts(dataset, lengths))


# ====================================================================== host loop
RUN_FILES = ("config.json", "metrics.csv", "checkpoints", "skill_lengths.png",
             "training_curves.png", "skill_lengths.npy", "summary.txt")


class RunDirError(ValueError):
    """The run directory cannot be used as asked (nothing in it was changed)."""


def _prepare_run_dir(run_dir: Path, cfg: Config, resume: bool) -> None:
    config_file = run_dir / "config.json"
    if resume:
        if not config_file.exists():
            raise RunDirError(f"{run_dir}: nothing to resume (no config.json)")
        saved = Config.from_json(config_file.read_text())
        differs = [f.name for f in dataclasses.fields(Config)
                   if f.name != "steps" and getattr(saved, f.name) != getattr(cfg, f.name)]
        if differs:
            raise RunDirError(f"{run_dir}: saved config differs in {', '.join(differs)}; "
                              "resume with the same settings (only --steps may change)")
        return
    if run_dir.exists() and any((run_dir / name).exists() for name in RUN_FILES):
        raise RunDirError(f"{run_dir}: already holds a run; pass --resume to continue it "
                          "or choose another --run directory (nothing was overwritten)")
    run_dir.mkdir(parents=True, exist_ok=True)


def _write_json(path: Path, text: str) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


class MetricsLog:
    """metrics.csv: one row per chunk; on resume, rows past the restored step are dropped.
    With path None the rows are only kept in memory (for the summary)."""

    def __init__(self, path: Optional[Path], keep_until: Optional[int]):
        self.path = path
        self.rows: list[dict] = []
        if path is not None and keep_until is not None and path.exists():
            with path.open() as f:
                self.rows = [r for r in csv.DictReader(f) if int(float(r["step"])) <= keep_until]

    def append(self, row: dict) -> None:
        self.rows.append(row)
        if self.path is None:
            return
        fields = list(dict.fromkeys(k for r in self.rows for k in r))
        tmp = self.path.with_suffix(".csv.tmp")
        with tmp.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=fields)
            writer.writeheader()
            writer.writerows(self.rows)
        os.replace(tmp, self.path)


def _chunk_plan(start: int, total: int, cfg: Config) -> list[int]:
    """Active step counts of the chunks from `start` to `total`."""
    plan, s = [], start
    while s < total:
        n = min(cfg.chunk_steps, total - s)
        plan.append(n)
        s += n
    return plan


def extract(cfg: Config, run_dir=None, *, dataset: Optional[Dataset] = None,
            dataset_path=None, data_dir=None, resume: bool = False, progress: bool = True,
            on_chunk: Optional[Callable[[int, TrainState], None]] = None):
    """Run skill extraction for cfg.steps updates; returns (final TrainState, summary dict).

    With `run_dir`, writes config.json, metrics.csv, Orbax checkpoints (async, keep last
    cfg.keep_checkpoints), skill_lengths.png/.npy, training_curves.png and summary.txt.
    `resume=True` continues from the latest checkpoint in run_dir and ends bit-identical
    to an uninterrupted run. `on_chunk(step, state)` is called after every chunk
    (tests use it to interrupt a run).
    """
    from dcsl_jax import checkpoint as ckpt
    from dcsl_jax.data import load_dataset

    if dataset is None:
        dataset = load_dataset(dataset_path, cfg, data_dir=data_dir, progress=progress)
    run_dir = Path(run_dir) if run_dir is not None else None
    if run_dir is not None:
        _prepare_run_dir(run_dir, cfg, resume)
        _write_json(run_dir / "config.json", cfg.to_json())
    init = lambda: init_train_state(jax.random.PRNGKey(cfg.seed), cfg, dataset)
    mngr = ckpt.manager(run_dir / "checkpoints", cfg.keep_checkpoints) if run_dir else None
    state, start = None, 0
    if resume and mngr is not None and mngr.latest_step() is not None:
        state, _ = ckpt.restore(mngr, jax.eval_shape(init))
        start = int(state.step)
    if state is None:
        state = init()
    log = MetricsLog(run_dir / "metrics.csv" if run_dir else None, keep_until=start)

    def advance(state, n):
        state, metrics = train_chunk(state, dataset, cfg, jnp.int32(n))
        step = int(state.step)
        if cfg.use_relabel and step % cfg.relabel_every == 0:
            state = relabel_state(state, dataset, cfg)
        return state, step, metrics

    from tqdm.auto import tqdm
    bar = tqdm(total=cfg.steps, initial=start, disable=not progress, unit="step",
               desc=f"extract {cfg.env}", dynamic_ncols=True)
    t_start, compile_s, saved_step, step = time.perf_counter(), None, start, start
    try:
        for n in _chunk_plan(start, cfg.steps, cfg):
            t0 = time.perf_counter()
            state, step, metrics = advance(state, n)
            row = {k: float(v) for k, v in jax.device_get(metrics).items()}
            row.update({k: float(v) for k, v in
                        jax.device_get(lengths_summary(state.lengths, dataset)).items()})
            dt = time.perf_counter() - t0
            if compile_s is None:
                compile_s = dt
            row = {"step": step, **row, "steps_per_s": n / dt,
                   "wall_s": time.perf_counter() - t_start}
            log.append(row)
            if mngr and (step % cfg.checkpoint_every == 0 or step == cfg.steps):
                ckpt.save(mngr, step, state, cfg.to_json())
                saved_step = step
            bar.update(n)
            bar.set_postfix(loss=f"{row['loss_total']:.3f}", H=f"{row['H_mean']:.1f}")
            if on_chunk:
                on_chunk(step, state)
    except BaseException:
        # keep what was done: the last fully advanced state is checkpointed before leaving
        if mngr and step > saved_step:
            ckpt.save(mngr, step, state, cfg.to_json())
        raise
    finally:
        bar.close()
        if mngr:
            mngr.wait_until_finished()
            mngr.close()
    summary = _summarize(cfg, state, dataset, log.rows, compile_s, run_dir)
    if run_dir:
        _write_artifacts(run_dir, cfg, state, dataset, log.rows, summary)
    return state, summary


def _summarize(cfg, state, dataset, rows, compile_s, run_dir) -> dict:
    stats = {k: float(v) for k, v in jax.device_get(lengths_summary(state.lengths, dataset)).items()}
    last = rows[-1] if rows else {}
    timed = [float(r["steps_per_s"]) for r in rows[1:]] or [float(last.get("steps_per_s", 0))]
    return {"env": cfg.env, "steps": int(state.step), "dataset_size": int(dataset.size),
            "final": {k: float(last[k]) for k in ("loss_total", "loss_embedding",
                      "loss_contrastive", "loss_target", "bc_nll", "nce",
                      "contrastive_acc") if k in last},
            "lengths": stats, "steps_per_s": float(np.median(timed)) if timed else 0.0,
            "first_chunk_s": compile_s, "device": str(jax.devices()[0]),
            "run_dir": str(run_dir) if run_dir else None}


def _write_artifacts(run_dir: Path, cfg, state, dataset, rows, summary) -> None:
    from dcsl_jax.plots import plot_skill_lengths, plot_training_curves
    lengths = np.asarray(state.lengths)
    valid = np.asarray(valid_starts(dataset, state.lengths))
    np.save(run_dir / "skill_lengths.npy", lengths)
    plot_skill_lengths(lengths[valid], cfg, run_dir / "skill_lengths.png")
    plot_training_curves(rows, cfg, run_dir / "training_curves.png")
    text = format_summary(summary)
    (run_dir / "summary.txt").write_text(text + "\n")
    _write_json(run_dir / "summary.json", json.dumps(summary, indent=2))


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
