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
from jax.flatten_util import ravel_pytree

from dcsl_jax.config import Config
from dcsl_jax.data.dataset import (Dataset, initial_lengths, sample_batch, start_table,
                                   valid_starts)
from dcsl_jax.data.normalize import ObsNorm, dataset_obs_norm, model_view
from dcsl_jax.losses import state_encoder_params, total_loss
from dcsl_jax.model import init_params
from dcsl_jax.relabel import length_stats, relabel


class TrainState(struct.PyTreeNode):
    """Everything a run needs to continue bit-identically; what Orbax saves.

    The two optional parts are None (absent from the pytree, so the state and its
    checkpoints are exactly today's) unless their switch is on:
      target_params  cfg.target_encoder="ema": the EMA copy of the state encoder E's
                     variables (`losses.state_encoder_params` shape), L_target's target
      obs_norm       cfg.obs_norm: the dataset's per-dim mean / std (data/normalize.py);
                     saved as {"mean", "std"}, read by skills.SkillSet
    """
    params: dict
    opt_state: optax.OptState
    lengths: jax.Array       # [N] i32 skill length H_t per start
    step: jax.Array          # i32 number of updates done
    rng: jax.Array           # PRNG key (raw uint32[2])
    target_params: Optional[dict] = None
    obs_norm: Optional[ObsNorm] = None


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
    # The EMA target starts as a copy of E (SkiMo: copy_network(model_target, model)).
    target = state_encoder_params(params) if cfg.target_encoder == "ema" else None
    return TrainState(params=params, opt_state=make_optimizer(cfg).init(params),
                      lengths=initial_lengths(dataset, cfg), step=jnp.zeros((), jnp.int32),
                      rng=rng, target_params=target, obs_norm=dataset_obs_norm(dataset, cfg))


def ema_update(target: dict, params: dict, step: jax.Array, cfg: Config) -> dict:
    """After update number `step` (1-based): target <- tau target + (1 - tau) E when
    step % cfg.target_ema_every == 0, else unchanged. SkiMo's schedule and blend
    (skimo_agent.py: `_update_iter += 1; if _update_iter % target_update_freq == 0:
    soft_copy_network(target, model, tau)`; rolf/utils/pytorch.py: target = tau target +
    (1 - tau) source)."""
    tau, online = cfg.target_ema_tau, state_encoder_params(params)
    due = step % cfg.target_ema_every == 0
    return jax.tree_util.tree_map(
        lambda t, p: jnp.where(due, tau * t + (1.0 - tau) * p, t), target, online)


def _update(state: TrainState, dataset: Dataset, starts, num_starts, cfg: Config,
            unravel=None):
    """One update; `dataset` is the model's view (normalised when cfg.obs_norm). With
    `unravel` (cfg.flat_params, inside `_train_chunk`) state.params is the flat vector that
    `unravel` maps back to the parameter tree."""
    rng, rng_batch, rng_loss = jax.random.split(state.rng, 3)
    batch = sample_batch(rng_batch, dataset, state.lengths, starts, num_starts, cfg)
    loss = total_loss if unravel is None else lambda p, *a: total_loss(unravel(p), *a)
    grad_fn = jax.value_and_grad(loss, has_aux=True)
    (_, metrics), grads = grad_fn(state.params, batch, rng_loss, cfg, state.target_params)
    updates, opt_state = make_optimizer(cfg).update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics = {**metrics, "grad_norm": optax.global_norm(grads)}
    step = state.step + 1
    target = (None if state.target_params is None
              else ema_update(state.target_params,
                              params if unravel is None else unravel(params), step, cfg))
    return state.replace(params=params, opt_state=opt_state, step=step, rng=rng,
                         target_params=target), metrics


@functools.partial(jax.jit, static_argnames="cfg")
def train_step(state: TrainState, dataset: Dataset, cfg: Config):
    """One gradient step on a batch of valid skill windows: (state, metrics)."""
    data = model_view(dataset, state.obs_norm)
    return _update(state, data, *start_table(valid_starts(dataset, state.lengths)), cfg)


def _train_chunk(state: TrainState, dataset: Dataset, cfg: Config, num_active):
    starts, num_starts = start_table(valid_starts(dataset, state.lengths))
    dataset = model_view(dataset, state.obs_norm)     # once per chunk, not per step
    # cfg.flat_params: the scan carries the parameters as the one vector flattened Adam
    # already works on (same order, same Adam state), so no per-leaf op is left in a step
    unravel = None
    if cfg.flat_params:
        flat, unravel = ravel_pytree(state.params)
        state = state.replace(params=flat)

    def body(carry, i):
        new, metrics = _update(carry, dataset, starts, num_starts, cfg, unravel)
        active = i < num_active
        carry = jax.tree_util.tree_map(lambda a, b: jnp.where(active, a, b), new, carry)
        return carry, jax.tree_util.tree_map(lambda m: jnp.where(active, m, 0.0), metrics)

    state, metrics = jax.lax.scan(body, state, jnp.arange(cfg.chunk_steps),
                                  unroll=cfg.scan_unroll)
    if unravel is not None:
        state = state.replace(params=unravel(state.params))
    count = jnp.maximum(jnp.minimum(num_active, cfg.chunk_steps), 1).astype(jnp.float32)
    return state, jax.tree_util.tree_map(lambda m: jnp.sum(m, 0) / count, metrics)


train_chunk = jax.jit(_train_chunk, static_argnames="cfg")
train_chunk.__doc__ = """cfg.chunk_steps updates in one lax.scan; steps >= num_active are
masked out (state unchanged). Returns (state, metrics averaged over the active steps)."""


def _relabel(state: TrainState, dataset: Dataset, cfg: Config) -> TrainState:
    data = model_view(dataset, state.obs_norm)        # f sees the states the losses see
    return state.replace(lengths=relabel(state.params, data, state.lengths, cfg))


relabel_state = jax.jit(_relabel, static_argnames="cfg")
relabel_state.__doc__ = """The state with lengths relabeled by the current similarity
function (on normalised states when cfg.obs_norm)."""


@jax.jit
def lengths_summary(lengths, dataset: Dataset) -> dict:
    return length_stats(lengths, valid_starts(dataset, lengths))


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
            state = jax.lax.cond(again, lambda s: _relabel(s, dataset, cfg),
                                 lambda s: s, state)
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
             "training_curves.png", "skill_lengths.npy", "summary.txt")


def make_stage(cfg: Config, dataset: Dataset) -> "Stage":
    """Skill extraction as a runner Stage: chunks of cfg.chunk_steps updates, a relabel
    after every chunk that ends on a multiple of cfg.relabel_every."""
    from dcsl_jax.runner import Stage

    def advance(state, n):
        state, metrics = train_chunk(state, dataset, cfg, jnp.int32(n))
        if cfg.use_relabel and int(state.step) % cfg.relabel_every == 0:
            state = relabel_state(state, dataset, cfg)
        row = {k: float(v) for k, v in jax.device_get(metrics).items()}
        row.update({k: float(v) for k, v in
                    jax.device_get(lengths_summary(state.lengths, dataset)).items()})
        return state, row

    def finish(state, rows, run_dir, first_chunk_s):
        summary = _summarize(cfg, state, dataset, rows, first_chunk_s, run_dir)
        if run_dir:
            _write_artifacts(run_dir, cfg, state, dataset, rows, summary)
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
    return run(make_stage(cfg, dataset), run_dir, resume=resume, progress=progress,
               on_chunk=on_chunk)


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
