"""DCSL extraction under the shared runner: the Stage for one seed or a seed sweep, and
`extract`, the entry point behind `make extract` and the Python API.

The Stage's programs are dcsl/train.py's single-seed chunk, relabel and length summary, jitted
as they are (one seed) or vmapped over a leading seed axis (`sweep_programs`); the run
directory's per-seed artifacts are extraction/artifacts.py's.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from dcsl_jax import sharding
from dcsl_jax.config import Config, step_config
from dcsl_jax.data import generator_settings, load_dataset, resolve_dataset_path
from dcsl_jax.data.dataset import Dataset
from dcsl_jax.data.provenance import dataset_identity, dataset_record
from dcsl_jax.data.normalize import model_view
from dcsl_jax.extraction.artifacts import finish_one, format_summary, sweep_summary
from dcsl_jax.extraction.dcsl.relabel import make_probe, relabel_stats
from dcsl_jax.extraction.dcsl.relabel_log import RelabelLog
from dcsl_jax.extraction.dcsl.train import (TrainState, init_train_state, lengths_summary,
                                            relabel_state, train_chunk)
from dcsl_jax.runner import Stage, check_fresh, run, seed_row, seed_slice

RUN_FILES = ("skill_lengths.png", "training_curves.png", "skill_lengths.npy", "summary.txt",
             "relabels.jsonl", "skill_lengths_history.png", "lengths_along_trajectories.png")
SWEEP_FILES = ("summary.txt",)      # and seed_<s>/ per seed (make_stage)
SHARED_COLUMNS = ("step", "steps_per_s", "wall_s")   # metrics.csv columns without a seed axis


def seed_config(cfg: Config, k: int) -> Config:
    """The Config of seed k of a sweep that starts at cfg.seed (its single-seed run)."""
    return dataclasses.replace(cfg, seed=cfg.seed + k)


def run_json(cfg: Config, data: dict, seeds: int = 1, devices=None) -> str:
    """config.json of an extraction: its Config, the record of its dataset
    (`data.provenance.dataset_record`) under "dataset", and for a sweep `seeds` and
    `devices` (Config.from_json ignores these keys, so a sweep's file reads back as its
    first seed's Config)."""
    sweep = {"seeds": seeds, "devices": devices} if seeds > 1 else {}
    return json.dumps({**json.loads(cfg.to_json()), **sweep, "dataset": data},
                      indent=2, sort_keys=True)


def stage_files(cfg: Config, seeds: int) -> tuple[str, ...]:
    """What an extraction writes into its run directory besides the runner's files."""
    if seeds == 1:
        return RUN_FILES
    return SWEEP_FILES + tuple(f"seed_{cfg.seed + k}" for k in range(seeds))


def read_run_config(text: str) -> dict:
    """A saved config.json as the current Config writes it, for the resume check: fields the
    file lacks take their defaults (every switch's default is the behaviour without it),
    renamed ones are mapped (Config.from_json), a sweep's `seeds` / `devices` kept, and of
    the dataset record what identifies the data (`dataset_identity`: not its path). So a
    run directory whose config.json lacks a switch resumes instead of being refused."""
    raw = json.loads(text)
    data = {"dataset": dataset_identity(raw["dataset"])} if "dataset" in raw else {}
    return {**{k: raw[k] for k in ("seeds", "devices") if k in raw}, **data,
            **json.loads(Config.from_json(text).to_json())}


def sweep_mesh(seeds: int, devices=None):
    """The seed mesh of a sweep of `seeds` over `devices` (None: one device), or None when
    that is one device. Raises before anything runs when seeds < 1 or the seeds do not
    split evenly (sharding.check_even's message)."""
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"seeds must be an int >= 1, got {seeds!r}")
    if devices is None:
        return None
    mesh = sharding.seed_mesh(devices)
    sharding.check_even(seeds, mesh)
    return mesh if mesh.size > 1 else None


class SweepPrograms(NamedTuple):
    """The jitted programs of an extraction Stage of `seeds` seeds (sweep_programs)."""
    seeds: int
    mesh: Any                 # the seed mesh, None on one device
    data: Dataset             # the dataset as the programs take it (replicated on a mesh)
    init: Callable            # () -> the initial state
    target: Optional[Callable]  # () -> the checkpoint restore target (None: eval_shape)
    chunk: Callable           # (state, data, n) -> (state, metrics)
    relabel: Callable         # (state, data) -> state
    stats: Callable           # (lengths, data) -> length summary


def sweep_programs(cfg: Config, dataset: Dataset, seeds: int = 1, devices=None) -> SweepPrograms:
    """The Stage's programs: dcsl/train.py's `train_chunk`, `relabel_state` and
    `lengths_summary` with the static `step_config(cfg)` -- as they are for one seed, and
    for n seeds the same three functions vmapped over a leading seed axis
    (sharding.seed_vmap: one `jit(vmap(...))`, on a mesh `shard_map`ped), seed k keyed
    `PRNGKey(cfg.seed + k)`, the dataset shared (an argument, not a program constant).
    Raises on an uneven split of the seeds over `devices`."""
    mesh = sweep_mesh(seeds, devices)
    step_cfg = step_config(cfg)   # the programs' static cfg: no host-only field (config.py)
    chunk = lambda state, d, n: train_chunk(state, d, step_cfg, n)
    relabel = lambda state, d: relabel_state(state, d, step_cfg)
    stats = lambda lengths, d: lengths_summary(lengths, d, step_cfg)
    if seeds == 1:
        init = lambda: init_train_state(jax.random.PRNGKey(cfg.seed), cfg, dataset)
        return SweepPrograms(1, None, dataset, init, None, chunk, relabel, stats)
    data = sharding.replicate(dataset, mesh) if mesh is not None else dataset
    keys = jnp.stack([jax.random.PRNGKey(cfg.seed + k) for k in range(seeds)])
    init, target = sharding.seed_init(lambda key, d: init_train_state(key, cfg, d),
                                      keys, mesh, data)
    return SweepPrograms(
        seeds, mesh, data, init, target,
        sharding.seed_vmap(chunk, mesh, in_axes=(0, None, None)),
        sharding.seed_vmap(relabel, mesh, in_axes=(0, None)),
        sharding.seed_vmap(stats, mesh, in_axes=(0, None)))


def relabel_records(state, before, dataset: Dataset, probe, logs: list, cfg: Config) -> dict:
    """After a relabel (`before` -> state.lengths): relabel.relabel_stats of every seed on
    the fixed `probe`, on the states the model sees (normalised when cfg.obs_norm),
    recorded in that seed's log (relabel_log.RelabelLog); returns the metrics.csv scalars
    (runner.seed_row over the seeds)."""
    step = int(np.asarray(state.step).reshape(-1)[0])
    pick = (lambda x, k: x) if len(logs) == 1 else (lambda x, k: x[k])
    scalars = []
    for k, log in enumerate(logs):
        one = jax.tree_util.tree_map(lambda x: pick(x, k), state)
        view = model_view(dataset, one.obs_norm)
        stats = relabel_stats(one.params, view, pick(before, k), one.lengths, probe, cfg)
        scalars.append(log.record(step, stats, cfg))
    return seed_row({key: np.array([s[key] for s in scalars]) for key in scalars[0]})


def make_stage(cfg: Config, dataset: Dataset, seeds: int = 1, devices=None,
               programs: Optional[SweepPrograms] = None, run_dir=None,
               data_record: Optional[dict] = None) -> Stage:
    """Skill extraction as a runner Stage: chunks of cfg.chunk_steps updates, a relabel
    after every chunk that ends on a multiple of cfg.relabel_every, its statistics
    (relabel.relabel_stats on a fixed probe of starts) in relabels.jsonl of every seed's
    run directory (`run_dir` or `run_dir/seed_<s>`; kept in memory without a run_dir).

    seeds = 1: the state is one TrainState (a single run's files and numbers). seeds = n:
    seed k (k = 0..n-1) is the single-seed run with `seed = cfg.seed + k`; the state is a
    TrainState with a leading seed axis, advanced by one `jit(vmap(chunk))` over the one
    dataset on the device (each seed its own params, Adam state, lengths, PRNG stream;
    the relabel and the length summary vmapped the same way); metrics rows carry
    `<key>/s<k>` columns and the mean / std over seeds (runner.seed_row); checkpoints hold
    the seed axis. With `devices` ("all" or N, seeds a multiple) the seed axis is split
    over a device mesh (sharding.seed_vmap / seed_init: dataset replicated, a checkpoint
    restores into the current mesh, so `devices` may change on resume).

    Host work between chunks: the lengths only change at
    a relabel, so their summary (mean, percentiles over valid starts: a sort of all N
    lengths) is computed after a relabel and at a run's first chunk (start or resume) and
    reused in between. The cache is keyed by the step of the lengths' last change
    (0 or the last multiple of relabel_every), which fixes them for this stage's
    deterministic run, so it is never stale, even when the stage runs twice.

    `programs`: `sweep_programs(cfg, dataset, seeds, devices)` built already (of these
    same arguments), so a caller that also runs them directly (bench/) compiles once.
    `data_record`: the dataset's record for config.json (`dataset_record`; default: arrays in
    memory), which a resume must match.
    """
    progs = programs or sweep_programs(cfg, dataset, seeds, devices)
    seeds, mesh, data = progs.seeds, progs.mesh, progs.data
    count = lambda state: int(np.asarray(state.step).reshape(-1)[0])
    cache = {}
    seed_dirs = ([Path(run_dir)] if seeds == 1 else
                 [Path(run_dir) / f"seed_{cfg.seed + k}" for k in range(seeds)]) \
        if run_dir is not None else [None] * seeds
    logs = [RelabelLog(d / "relabels.jsonl" if d is not None else None) for d in seed_dirs]
    probe = make_probe(dataset, cfg)

    def lengths_row(state, step):
        changed = step // cfg.relabel_every * cfg.relabel_every if cfg.use_relabel else 0
        if cache.get("at") != changed:
            cache.update(at=changed, row=seed_row(progs.stats(state.lengths, data)))
        return cache["row"]

    def advance(state, n):
        for log in logs:
            log.start(count(state))
        state, metrics = progs.chunk(state, data, jnp.int32(n))
        step = count(state)
        row = seed_row(metrics)
        if cfg.use_relabel and step % cfg.relabel_every == 0:
            before = state.lengths
            state = progs.relabel(state, data)
            row.update(relabel_records(state, before, data, probe, logs, cfg))
        return state, {**row, **lengths_row(state, step)}

    def finish(state, rows, run_dir, first_chunk_s):
        if seeds == 1:
            return finish_one(cfg, state, dataset, rows, run_dir, first_chunk_s,
                              relabels=logs[0].records)
        host = jax.device_get(state)
        per_seed = []
        for k in range(seeds):
            seed_dir = run_dir / f"seed_{cfg.seed + k}" if run_dir else None
            if seed_dir:
                seed_dir.mkdir(exist_ok=True)
            per_seed.append(finish_one(
                seed_config(cfg, k), jax.tree_util.tree_map(lambda x: x[k], host), dataset,
                [seed_slice(r, k, SHARED_COLUMNS) for r in rows], seed_dir, first_chunk_s,
                sweep=(run_dir, k), relabels=logs[k].records))
        summary = sweep_summary(cfg, per_seed, mesh.size if mesh else 1, run_dir)
        if run_dir:
            (run_dir / "summary.txt").write_text(format_summary(summary) + "\n")
        return summary

    sweep = seeds > 1
    return Stage(name=f"extract {cfg.env}" + (f" x{seeds} seeds" if sweep else ""),
                 config_json=run_json(cfg, data_record or dataset_record(dataset), seeds, devices),
                 total=cfg.steps, chunk=cfg.chunk_steps, init=progs.init, advance=advance,
                 count=count, finish=finish, checkpoint_every=cfg.checkpoint_every,
                 keep_checkpoints=cfg.keep_checkpoints, unit="step", target=progs.target,
                 may_change=("steps", "devices") if sweep else ("steps",),
                 read_config=read_run_config, recorded=("dataset",),
                 run_files=stage_files(cfg, seeds),
                 postfix=lambda row: {"loss": f"{row['loss_total']:.3f}",
                                      "H": f"{row['H_mean']:.1f}"})


def extract(cfg: Config, run_dir=None, *, seeds: int = 1, devices=None,
            dataset: Optional[Dataset] = None, dataset_path=None, data_dir=None,
            resume: bool = False, progress: bool = True,
            on_chunk: Optional[Callable[[int, TrainState], None]] = None):
    """Run skill extraction for cfg.steps updates; returns (final TrainState, summary dict).

    The host side is the shared runner (dcsl_jax/runner.py). With `run_dir`, writes
    config.json, metrics.csv, Orbax checkpoints (async, keep last cfg.keep_checkpoints),
    skill_lengths.png/.npy, training_curves.png, summary.txt/.json; config.json records
    the dataset (data/provenance.py: its file or generator, and a content fingerprint).
    A fresh run needs an absent or empty run_dir. `resume=True` continues from the
    newest readable checkpoint in run_dir, on the same data (a dataset of another
    fingerprint is refused), and ends bit-identical to an uninterrupted run.
    `on_chunk(step, state)` is called after every chunk (tests use it to interrupt a
    run).

    `seeds` > 1: a sweep of seeds cfg.seed .. cfg.seed + seeds - 1 in one vmapped program
    (make_stage); the state has a leading seed axis; run_dir holds the sweep's
    config.json, metrics.csv (per-seed columns), checkpoints and summary, and
    `seed_<s>/` every seed's own config.json, metrics.csv, skill_lengths.png/.npy,
    training_curves.png, summary.txt/.json (`SkillSet.load(run_dir / "seed_<s>")`).
    `devices` ("all" or N) splits the seeds over local devices; an uneven split is
    refused before the dataset is loaded.
    """
    sweep_mesh(seeds, devices)     # fail before loading (or generating) the dataset
    if run_dir is not None and not resume:
        check_fresh(Path(run_dir), stage_files(cfg, seeds))   # before the data is read
    if dataset is None:
        file = resolve_dataset_path(dataset_path, cfg, data_dir, progress)
        dataset = load_dataset(file, cfg, progress=progress)
        record = dataset_record(dataset, file,
                                None if dataset_path else generator_settings(cfg))
    else:
        record = dataset_record(dataset)
    return run(make_stage(cfg, dataset, seeds, devices, run_dir=run_dir, data_record=record),
               run_dir,
               resume=resume, progress=progress, on_chunk=on_chunk)
