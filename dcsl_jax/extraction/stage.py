"""DCSL extraction under the shared runner: the Stage for one seed, a seed sweep or DCSL
variants that share one program, and `extract`, the entry point behind `make extract` and
the Python API.

The Stage's programs are dcsl/train.py's single-seed chunk, relabel and length summary, jitted
as they are (one seed) or vmapped over a leading member axis (`sweep_programs`: a sweep's
seeds, or variants.py's members with their length rules as data); the run directory's
per-member artifacts are extraction/artifacts.py's.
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
from dcsl_jax.extraction.dcsl.variants import (MEMBER_FIELDS, member_keys, member_rules,
                                               shared_config)
from dcsl_jax.provenance import provenance
from dcsl_jax.runner import SEP, Stage, check_fresh, group_rows, run, seed_row, seed_slice

RUN_FILES = ("skill_lengths.png", "training_curves.png", "skill_lengths.npy", "summary.txt",
             "relabels.jsonl", "skill_lengths_history.png", "lengths_along_trajectories.png")
SWEEP_FILES = ("summary.txt",)      # and seed_<s>/ per seed, <name>/ per variant (make_stage)
SHARED_COLUMNS = ("step", "steps_per_s", "wall_s")   # metrics.csv columns without a seed axis


def seed_config(cfg: Config, k: int) -> Config:
    """The Config of seed k of a sweep that starts at cfg.train.seed (its single-seed run)."""
    return cfg.replace(train=dict(seed=cfg.train.seed + k))


class Members(NamedTuple):
    """Whom a Stage's program runs: one run (names ()), a sweep's seeds (names seed_<s>)
    or named variants (variants.py; names their folders and metrics prefixes)."""
    cfgs: tuple           # each member's own Config: what its single run would be
    names: tuple          # the members' folders in the run directory
    variants: bool        # metrics columns `<name>:<key>` (else a sweep's `<key>/s<k>`)


def stage_members(cfg: Config, seeds: int = 1, variants: Optional[dict] = None) -> Members:
    """The Stage's members: `variants` ({name: Config}, one program: variants.py), else
    `seeds` seeds from cfg.train.seed on. Raises when the variants cannot share a program or
    are given with seeds > 1 (a variant's seed is its Config's)."""
    if variants:
        if seeds != 1:
            raise ValueError("variants take their seeds from their configs: give seeds=1 "
                             "and one variant per (config, seed)")
        if len(variants) < 2:
            raise ValueError(f"variants need two members or more, got {list(variants)}: "
                             "run one config as extract(cfg, ...)")
        shared_config(list(variants.values()))     # raises on fields outside the rule
        return Members(tuple(variants.values()), tuple(variants), True)
    if seeds == 1:
        return Members((cfg,), (), False)
    return Members(tuple(seed_config(cfg, k) for k in range(seeds)),
                   tuple(f"seed_{cfg.train.seed + k}" for k in range(seeds)), False)


def run_json(cfg: Config, data: dict, seeds: int = 1, devices=None,
             members: Optional[Members] = None) -> str:
    """config.json of an extraction: its Config, the record of its dataset
    (`data.provenance.dataset_record`) under "dataset", for a sweep `seeds` and
    `devices`, and for variants `variants` (in member order, each its name, seed, method
    and rule fields: variants.MEMBER_FIELDS) and `devices`. Config.from_json ignores
    these keys, so a sweep's file reads back as its first seed's Config, a variants
    run's as the shared program's."""
    extra = {"seeds": seeds, "devices": devices} if seeds > 1 else {}
    if members is not None and members.variants:
        extra = {"variants": [{"name": n, **{k: m.leaves()[k] for k in MEMBER_FIELDS}}
                              for n, m in zip(members.names, members.cfgs)],
                 "devices": devices}
    return json.dumps({**json.loads(cfg.to_json()), **extra, "dataset": data},
                      indent=2, sort_keys=True)


def stage_files(cfg: Config, seeds: int, variants: Optional[dict] = None) -> tuple[str, ...]:
    """What an extraction writes into its run directory besides the runner's files."""
    names = stage_members(cfg, seeds, variants).names
    return SWEEP_FILES + names if names else RUN_FILES


def read_run_config(text: str) -> dict:
    """A saved config.json as the current Config's flat {field: value} (Config.leaves: the
    names the runner's `may_change` and its message use), for the resume check, whether
    the file is nested or flat (written before the groups): fields the
    file lacks take their defaults (every switch's default is the behaviour without it),
    renamed ones are mapped (Config.from_json), a sweep's `seeds` / `devices` kept, and of
    the dataset record what identifies the data (`dataset_identity`: not its path). So a
    run directory whose config.json lacks a switch resumes instead of being refused. A
    variants run's `variants` are compared as written."""
    raw = json.loads(text)
    data = {"dataset": dataset_identity(raw["dataset"])} if "dataset" in raw else {}
    return {**{k: raw[k] for k in ("seeds", "devices", "variants") if k in raw}, **data,
            **json.loads(Config.from_json(text).flat_json())}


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
    """The jitted programs of an extraction Stage of `seeds` members (sweep_programs)."""
    seeds: int                # the number of members (a sweep's seeds, or the variants)
    mesh: Any                 # the seed mesh, None on one device
    data: Dataset             # the dataset as the programs take it (replicated on a mesh)
    init: Callable            # () -> the initial state
    target: Optional[Callable]  # () -> the checkpoint restore target (None: eval_shape)
    chunk: Callable           # (state, data, n) -> (state, metrics)
    relabel: Callable         # (state, data) -> state
    stats: Callable           # (lengths, data) -> length summary


def sweep_programs(cfg: Config, dataset: Dataset, seeds: int = 1, devices=None,
                   variants: Optional[dict] = None) -> SweepPrograms:
    """The Stage's programs: dcsl/train.py's `train_chunk`, `relabel_state` and
    `lengths_summary` with the static `step_config(cfg)` -- as they are for one seed, and
    for n members the same three functions vmapped over a leading member axis
    (sharding.seed_vmap: one `jit(vmap(...))`, on a mesh `shard_map`ped), member k keyed
    `PRNGKey(its seed)` (a sweep's seed k: cfg.train.seed + k) with its length rule as data
    (relabel.LengthRule: what variants differ in), the dataset shared (an argument, not a
    program constant). With `variants` cfg is their shared_config. Raises on an uneven
    split of the members over `devices`."""
    members = stage_members(cfg, seeds, variants).cfgs
    mesh = sweep_mesh(len(members), devices)
    step_cfg = step_config(cfg)   # the programs' static cfg: no host-only field (config.py)
    chunk = lambda state, d, n: train_chunk(state, d, step_cfg, n)
    if len(members) == 1:
        init = lambda: init_train_state(jax.random.PRNGKey(cfg.train.seed), cfg, dataset)
        return SweepPrograms(1, None, dataset, init, None, chunk,
                             lambda state, d: relabel_state(state, d, step_cfg),
                             lambda lengths, d: lengths_summary(lengths, d, step_cfg))
    data = sharding.replicate(dataset, mesh) if mesh is not None else dataset
    keys, rules = member_keys(members), member_rules(members)
    init, target = sharding.seed_init(
        lambda key_rule, d: init_train_state(key_rule[0], cfg, d, key_rule[1]),
        (keys, rules), mesh, data)
    if mesh is not None and mesh.size > 1:
        rules = sharding.shard_seeds(rules, mesh)
    relabel = sharding.seed_vmap(lambda state, d, r: relabel_state(state, d, step_cfg, r),
                                 mesh, in_axes=(0, None, 0))
    stats = sharding.seed_vmap(lambda lengths, d, r: lengths_summary(lengths, d, step_cfg, r),
                               mesh, in_axes=(0, None, 0))
    return SweepPrograms(
        len(members), mesh, data, init, target,
        sharding.seed_vmap(chunk, mesh, in_axes=(0, None, None)),
        lambda state, d: relabel(state, d, rules), lambda lengths, d: stats(lengths, d, rules))


def member_row(per_member: list, members: Members) -> dict:
    """One metrics row from each member's scalars (None: nothing of that member): a
    single run's or a sweep's columns (runner.seed_row over the seeds), or for variants
    every member's under `<name>:` (the downstream population's convention)."""
    if not members.variants:
        return seed_row({k: np.array([m[k] for m in per_member]) for k in per_member[0]})
    return {f"{name}{SEP}{k}": v for name, m in zip(members.names, per_member) if m
            for k, v in seed_row(m).items()}


def stacked_row(metrics: dict, members: Members) -> dict:
    """member_row of a dict of member-stacked arrays (a chunk's metrics, a length
    summary): a sweep's seed_row of the arrays as they are, the variants' per member."""
    if not members.variants:
        return seed_row(metrics)
    host = jax.device_get(metrics)
    return member_row([{k: v[i] for k, v in host.items()} for i in range(len(members.cfgs))],
                      members)


def split_members(tree, count: int) -> list:
    """Member k's part of a member-stacked tree, for k < count (the tree itself for 1)."""
    if count == 1:
        return [tree]
    return [jax.tree_util.tree_map(lambda x: x[k], tree) for k in range(count)]


def relabel_records(state, before, dataset: Dataset, probes, logs: list,
                    members: Members) -> dict:
    """After a relabel (`before` -> state.lengths): relabel.relabel_stats of every member
    whose rule relabels, on its fixed probe, on the states the model sees (normalised when
    cfg.data.obs_norm), recorded in that member's log (relabel_log.RelabelLog); returns the
    metrics.csv scalars (member_row)."""
    step = int(np.asarray(state.step).reshape(-1)[0])
    count = len(members.cfgs)
    scalars = []
    for cfg, one, old, probe, log in zip(members.cfgs, split_members(state, count),
                                         split_members(before, count), probes, logs):
        if not cfg.relabel.use_relabel:
            scalars.append(None)
            continue
        view = model_view(dataset, one.obs_norm)
        stats = relabel_stats(one.params, view, old, one.lengths, probe, step_config(cfg))
        scalars.append(log.record(step, stats, cfg))
    return member_row(scalars, members)


def make_stage(cfg: Config, dataset: Dataset, seeds: int = 1, devices=None,
               programs: Optional[SweepPrograms] = None, run_dir=None,
               data_record: Optional[dict] = None, variants: Optional[dict] = None) -> Stage:
    """Skill extraction as a runner Stage: chunks of cfg.chunk_steps updates, a relabel
    after every chunk that ends on a multiple of cfg.relabel.relabel_every, its statistics
    (relabel.relabel_stats on a fixed probe of starts) in relabels.jsonl of every member's
    run directory (`run_dir`, `run_dir/seed_<s>` or `run_dir/<variant>`; kept in memory
    without a run_dir).

    seeds = 1: the state is one TrainState (a single run's files and numbers). seeds = n:
    seed k (k = 0..n-1) is the single-seed run with `seed = cfg.train.seed + k`; the state is a
    TrainState with a leading seed axis, advanced by one `jit(vmap(chunk))` over the one
    dataset on the device (each seed its own params, Adam state, lengths, PRNG stream;
    the relabel and the length summary vmapped the same way); metrics rows carry
    `<key>/s<k>` columns and the mean / std over seeds (runner.seed_row); checkpoints hold
    the seed axis. With `devices` ("all" or N, seeds a multiple) the seed axis is split
    over a device mesh (sharding.seed_vmap / seed_init: dataset replicated, a checkpoint
    restores into the current mesh, so `devices` may change on resume).

    `variants` ({name: Config}, cfg their variants.shared_config): the members are those
    configs, one program as a sweep's seeds are, each with its length rule as data; a
    member whose rule does not relabel keeps its lengths (and logs nothing) at the shared
    relabels; metrics columns are `<name>:<key>`, and `run_dir/<name>` holds each
    member's files as `seed_<s>` does a seed's (SkillSet.load reads it).

    Host work between chunks: the lengths only change at
    a relabel, so their summary (mean, percentiles over valid starts: a sort of all N
    lengths) is computed after a relabel and at a run's first chunk (start or resume) and
    reused in between. The cache is keyed by the step of the lengths' last change
    (0 or the last multiple of relabel_every), which fixes them for this stage's
    deterministic run, so it is never stale, even when the stage runs twice.

    `programs`: `sweep_programs(cfg, dataset, seeds, devices, variants)` built already (of
    these same arguments), so a caller that also runs them directly (bench/) compiles once.
    `data_record`: the dataset's record for config.json (`dataset_record`; default: arrays in
    memory), which a resume must match.
    """
    members = stage_members(cfg, seeds, variants)
    record = data_record or dataset_record(dataset)
    progs = programs or sweep_programs(cfg, dataset, seeds, devices, variants)
    size, mesh, data = progs.seeds, progs.mesh, progs.data
    count = lambda state: int(np.asarray(state.step).reshape(-1)[0])
    cache = {}
    dirs = ([Path(run_dir) / n for n in members.names] or [Path(run_dir)]) \
        if run_dir is not None else [None] * size
    logs = [RelabelLog(d / "relabels.jsonl" if d is not None else None) for d in dirs]
    probes = [make_probe(dataset, m) for m in members.cfgs]
    relabels = any(m.relabel.use_relabel for m in members.cfgs)

    def lengths_row(state, step):
        changed = step // cfg.relabel.relabel_every * cfg.relabel.relabel_every if relabels else 0
        if cache.get("at") != changed:
            cache.update(at=changed, row=stacked_row(progs.stats(state.lengths, data), members))
        return cache["row"]

    def advance(state, n):
        for log in logs:
            log.start(count(state))
        state, metrics = progs.chunk(state, data, jnp.int32(n))
        step = count(state)
        row = stacked_row(metrics, members)
        if relabels and step % cfg.relabel.relabel_every == 0:
            before = state.lengths
            state = progs.relabel(state, data)
            row.update(relabel_records(state, before, data, probes, logs, members))
        return state, {**row, **lengths_row(state, step)}

    def member_rows(rows, k):
        if members.variants:
            return group_rows(rows, members.names[k], True)
        return [seed_slice(r, k, SHARED_COLUMNS) for r in rows]

    def finish(state, rows, run_dir, first_chunk_s):
        if size == 1:
            return finish_one(cfg, state, dataset, rows, run_dir, first_chunk_s,
                              relabels=logs[0].records)
        per_member = []
        for k, one in enumerate(split_members(jax.device_get(state), size)):
            own_dir = run_dir / members.names[k] if run_dir else None
            if own_dir:
                own_dir.mkdir(exist_ok=True)
            per_member.append(finish_one(
                members.cfgs[k], one, dataset, member_rows(rows, k), own_dir, first_chunk_s,
                sweep=(run_dir, k), relabels=logs[k].records,
                provenance=provenance(**inputs({**json.loads(members.cfgs[k].to_json()),
                                                "dataset": record}))))
        if members.variants:
            summary = variants_summary(cfg, members, per_member, run_dir)
        else:
            summary = sweep_summary(cfg, per_member, mesh.size if mesh else 1, run_dir)
        if run_dir:
            (run_dir / "summary.txt").write_text(format_summary(summary) + "\n")
        return summary

    def inputs(config: dict) -> dict:
        """The provenance inputs (runner.Stage.inputs) of a run or member with this
        config.json: the config, and the dataset's fingerprint."""
        return {"configs": {"extract": config}, "dataset": record.get("fingerprint")}

    config_json = run_json(cfg, record, seeds, devices, members)
    first = f"{members.names[0]}{SEP}" if members.variants else ""
    label = (f" x{size} variants" if members.variants else f" x{size} seeds") if size > 1 else ""
    return Stage(name=f"extract {cfg.data.env}{label}",
                 config_json=config_json, inputs=inputs(json.loads(config_json)),
                 total=cfg.train.steps, chunk=cfg.chunk_steps, init=progs.init, advance=advance,
                 count=count, finish=finish, checkpoint_every=cfg.train.checkpoint_every,
                 keep_checkpoints=cfg.train.keep_checkpoints, unit="step", target=progs.target,
                 may_change=("steps", "devices") if size > 1 else ("steps",),
                 read_config=read_run_config, recorded=("dataset",),
                 run_files=stage_files(cfg, seeds, variants),
                 postfix=lambda row: {"loss": f"{row[first + 'loss_total']:.3f}",
                                      "H": f"{row[first + 'H_mean']:.1f}"})


def variants_summary(cfg: Config, members: Members, per_member: list, run_dir) -> dict:
    """A variants run's summary: each member's (as its own run's), by name."""
    return {"env": cfg.data.env, "variants": dict(zip(members.names, per_member)),
            "steps": per_member[0]["steps"], "device": per_member[0]["device"],
            "run_dir": str(run_dir) if run_dir else None}


def extract(cfg: Optional[Config], run_dir=None, *, seeds: int = 1, devices=None,
            dataset: Optional[Dataset] = None, dataset_path=None, data_dir=None,
            resume: bool = False, progress: bool = True,
            on_chunk: Optional[Callable[[int, TrainState], None]] = None,
            variants: Optional[dict] = None):
    """Run skill extraction for cfg.train.steps updates; returns (final TrainState, summary dict).

    The host side is the shared runner (dcsl_jax/runner.py). With `run_dir`, writes
    config.json, metrics.csv, Orbax checkpoints (async, keep last cfg.train.keep_checkpoints),
    skill_lengths.png/.npy, training_curves.png, summary.txt/.json; config.json records
    the dataset (data/provenance.py: its file or generator, and a content fingerprint).
    A fresh run needs an absent or empty run_dir. `resume=True` continues from the
    newest readable checkpoint in run_dir, on the same data (a dataset of another
    fingerprint is refused), and ends bit-identical to an uninterrupted run.
    `on_chunk(step, state)` is called after every chunk (tests use it to interrupt a
    run).

    `seeds` > 1: a sweep of seeds cfg.train.seed .. cfg.train.seed + seeds - 1 in one vmapped program
    (make_stage); the state has a leading seed axis; run_dir holds the sweep's
    config.json, metrics.csv (per-seed columns), checkpoints and summary, and
    `seed_<s>/` every seed's own config.json, metrics.csv, skill_lengths.png/.npy,
    training_curves.png, summary.txt/.json (`SkillSet.load(run_dir / "seed_<s>")`).
    `devices` ("all" or N) splits the seeds over local devices; an uneven split is
    refused before the dataset is loaded.

    `variants` ({name: Config}, cfg None): DCSL variants that share one program
    (extraction/dcsl/variants.py: configs that differ only in the length rule and the
    seed) as one vmapped run; `run_dir/<name>` holds each one's files
    (`SkillSet.load(run_dir / name)`), the state has a leading member axis in variants'
    order. Configs that cannot share a program are refused, naming the fields.
    """
    if variants:
        if cfg is not None:
            raise ValueError("extract(variants=...) takes cfg=None: the program's config "
                             "is the variants' shared_config")
        cfg = shared_config(list(variants.values()))
    members = stage_members(cfg, seeds, variants)
    sweep_mesh(len(members.cfgs), devices)   # fail before loading (or generating) the data
    if run_dir is not None and not resume:
        check_fresh(Path(run_dir), stage_files(cfg, seeds, variants))   # before the data
    if dataset is None:
        file = resolve_dataset_path(dataset_path, cfg, data_dir, progress)
        dataset = load_dataset(file, cfg, progress=progress)
        record = dataset_record(dataset, file,
                                None if dataset_path else generator_settings(cfg))
    else:
        record = dataset_record(dataset)
    return run(make_stage(cfg, dataset, seeds, devices, run_dir=run_dir, data_record=record,
                          variants=variants),
               run_dir,
               resume=resume, progress=progress, on_chunk=on_chunk)
