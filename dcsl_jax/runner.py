"""The one host loop every stage runs under: run directory, config.json, metrics CSV (and
the same rows as TensorBoard event files), Orbax checkpoints with exact resume, tqdm progress, checkpoint on Ctrl-C, summary.

A stage (skill extraction, SAC, CEM, a seed sweep of any of them) hands the runner a
:class:`Stage`: how to build its state, how to advance it by one jitted chunk, and how to
summarise it at the end. Everything on the device stays pure (`lax.scan` chunks, PRNG keys
in the state); the runner only moves one metrics row per chunk to the host, saves, and
draws the bar. Counting is in the stage's own unit (`steps` for extraction, `episodes`
for downstream RL); chunks never cross a checkpoint boundary, and a run resumed from a
checkpoint replays exactly the chunks it would have run, so it ends bit-identical.
"""
from __future__ import annotations

import csv
import json
import os
import shutil
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

import jax
import numpy as np

from dcsl_jax.events import SEP, TB_DIR, Events, tb_column, tb_place


class RunDirError(ValueError):
    """The run directory cannot be used as asked (nothing in it was changed)."""


@dataclass
class Stage:
    """What the runner needs of a stage.

    advance(state, n) runs one chunk of `n` active units (n <= chunk; a last partial
    chunk masks the rest, so nothing recompiles) and returns (state, {name: float}).
    finish(state, rows, run_dir, first_chunk_s) writes the stage's own artifacts and
    returns its summary dict (also written as summary.json). `may_change` lists the
    config.json keys a resume may change (e.g. the budget). `target()`, if given, is
    the abstract state a checkpoint restores into (ShapeDtypeStructs with shardings, for
    a sharded sweep); default `jax.eval_shape(init)` (which carries no shardings).
    `read_config(text)` reads a config.json into the dict the resume check compares (a
    stage maps an older file onto the current fields with it, and leaves out what may
    differ without changing the run, e.g. where its dataset lies); default json.loads.
    `recorded` lists the config.json keys that record the run's inputs (the dataset's
    fingerprint, the skills'), `run_files` the files the stage writes besides the
    runner's (RUNNER_FILES), which the fresh-run guard names when it finds one.
    `inputs` are the keyword arguments of dcsl_jax/provenance.provenance (the configs,
    the dataset's and the skills' fingerprints) for the "provenance" block the runner
    adds to the summary with the code and the machine; default: config.json as the
    only config.
    """
    name: str
    config_json: str
    total: int
    chunk: int
    init: Callable[[], Any]
    advance: Callable[[Any, int], tuple[Any, dict]]
    count: Callable[[Any], int]
    finish: Callable[[Any, list, Optional[Path], Optional[float]], dict]
    checkpoint_every: int
    keep_checkpoints: int = 3
    unit: str = "step"
    may_change: tuple[str, ...] = ("steps",)
    postfix: Callable[[dict], dict] = field(default=lambda row: {})
    run_files: tuple[str, ...] = ()
    target: Optional[Callable[[], Any]] = None
    read_config: Callable[[str], dict] = json.loads
    recorded: tuple[str, ...] = ()
    inputs: Optional[dict] = None


# what the runner itself writes into a run directory (a stage's own files: Stage.run_files)
RUNNER_FILES = ("config.json", "metrics.csv", "checkpoints", "summary.json",
                "checkpoints_unreadable", "tb")


def check_fresh(run_dir: Path, run_files=(), keep=()) -> None:
    """A fresh run starts in a folder that is absent or empty, so that it overwrites
    nothing it did not write; `keep` names entries the same command put there first (a
    downstream run's `extract/`). Raises RunDirError naming what is in the way."""
    if not run_dir.exists():
        return
    if not run_dir.is_dir():
        raise RunDirError(f"{run_dir}: is a file, not a run directory")
    if (run_dir / "config.json").exists():
        raise RunDirError(f"{run_dir}: already holds a run; pass --resume to continue it "
                          "or choose another --run directory (nothing was overwritten)")
    found = sorted(p.name for p in run_dir.iterdir() if p.name not in keep)
    if found:
        ours = [name for name in found if name in RUNNER_FILES + tuple(run_files)]
        name = (ours or found)[0]
        what = "which this run would overwrite" if ours else "which this run did not write"
        more = f" (and {len(found) - 1} more)" if len(found) > 1 else ""
        raise RunDirError(f"{run_dir}: holds {name}{more}, {what}; a run starts in an empty "
                          "folder: choose another --run directory (nothing was changed)")


def prepare_run_dir(run_dir: Path, stage: Stage, resume: bool, keep=()) -> None:
    """Never overwrite a run or a user's file (check_fresh); on resume, the saved config
    must match, but for `may_change`. A `recorded` key (the run's inputs: its dataset,
    its skills) that the saved file lacks predates that record: it is not compared, and a
    warning says so."""
    config_file = run_dir / "config.json"
    if resume:
        if not config_file.exists():
            raise RunDirError(f"{run_dir}: nothing to resume (no config.json)")
        saved = stage.read_config(config_file.read_text())
        now = stage.read_config(stage.config_json)
        unrecorded = sorted(k for k in stage.recorded if k not in saved)
        if unrecorded:
            warnings.warn(f"{config_file} predates the record of its {', '.join(unrecorded)}: "
                          "resuming without checking that they are the same", stacklevel=4)
        differs = sorted(k for k in set(saved) | set(now)
                         if k not in stage.may_change and k not in unrecorded
                         and saved.get(k) != now.get(k))
        if differs:
            allowed = ", ".join(f"--{k}" for k in stage.may_change) or "nothing"
            raise RunDirError(f"{run_dir}: saved config differs in {', '.join(differs)}; "
                              f"resume with the same settings and inputs (only {allowed} "
                              "may change)")
        return
    check_fresh(run_dir, stage.run_files, keep)
    run_dir.mkdir(parents=True, exist_ok=True)


def write_atomic(path: Path, text: str) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


class MetricsLog:
    """metrics.csv: one row per chunk; on resume, rows past the restored count are dropped.
    With path None the rows are only kept in memory (for the summary).

    Rows read back hold only the cells that were written: a column that only some chunks
    report (e.g. the relabel statistics) is absent from the others' rows, as it was in
    memory, not an empty string.

    The same rows go to TensorBoard event files in `tb/` beside the CSV (:class:`Events`).
    The first append rewrites them from the kept rows, as it rewrites the CSV, so a resumed
    run's events hold every step once; reading a log without appending changes nothing."""

    def __init__(self, path: Optional[Path], keep_until: Optional[int], key: str):
        self.path, self.key = path, key
        self.rows: list[dict] = []
        if path is not None and keep_until is not None and path.exists():
            with path.open() as f:
                self.rows = [{k: v for k, v in r.items() if v != ""}
                             for r in csv.DictReader(f) if int(float(r[key])) <= keep_until]
        self.events = Events(path.parent / TB_DIR, key) if path is not None else None
        self._events_rewritten = False

    def append(self, row: dict) -> None:
        self.rows.append(row)
        if self.path is not None:
            write_csv(self.path, self.rows)
            if self._events_rewritten:
                self.events.write([row])
            else:
                self.events.rewrite(self.rows)
                self._events_rewritten = True

    def close(self) -> None:
        if self.events is not None:
            self.events.close()


def write_csv(path: Path, rows: list[dict]) -> None:
    """rows as a CSV (header: every key in first-seen order), replaced atomically."""
    fields = list(dict.fromkeys(k for r in rows for k in r))
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


def chunk_plan(start: int, total: int, chunk: int, boundary: int) -> list[int]:
    """Active unit counts of the chunks from `start` to `total`; no chunk crosses a
    multiple of `boundary` (checkpoints), so a resumed run replays the same chunks."""
    plan, s = [], start
    while s < total:
        n = min(chunk, total - s, boundary - s % boundary)
        plan.append(n)
        s += n
    return plan


def seed_row(metrics: dict) -> dict:
    """One metrics row of a seed sweep: `<key>` the mean over seeds, and with more than
    one seed `<key>_std` (the sample std, ddof 1) and per-seed columns `<key>/s<k>`
    (k = position in the sweep).
    A single value (no seed axis) gives just `<key>`."""
    row = {}
    for key, values in jax.device_get(metrics).items():
        values = np.atleast_1d(np.asarray(values, np.float64))
        row[key] = float(values.mean())
        if values.size > 1:
            row[f"{key}_std"] = float(values.std(ddof=1))      # the sample std over seeds
            row.update({f"{key}/s{k}": float(v) for k, v in enumerate(values)})
    return row




def group_rows(rows: list, name: str, several: bool) -> list:
    """The metrics rows of group `name` under its columns' plain names, from rows whose
    groups' columns are `<name>:<key>` (shared columns without a group, e.g. the count and
    the wall clock, kept); `several` False: the rows are one group's already."""
    if not several:
        return rows
    prefix = f"{name}{SEP}"
    return [{(k[len(prefix):] if k.startswith(prefix) else k): v for k, v in r.items()
             if k.startswith(prefix) or SEP not in k} for r in rows]


def seed_slice(row: dict, k: int, shared: tuple[str, ...] = ()) -> dict:
    """Seed k's own row out of a `seed_row` (a metrics.csv row, values maybe strings):
    its `<key>/s<k>` columns under their plain names, plus the `shared` columns (those
    without a seed axis, e.g. the count and the wall clock)."""
    out = {}
    for key, value in row.items():
        name, sep, index = key.rpartition("/s")
        if key in shared:
            out[key] = value
        elif sep and index == str(k):
            out[name] = float(value)
    return out


def run(stage: Stage, run_dir=None, *, resume: bool = False, progress: bool = True,
        on_chunk: Optional[Callable[[int, Any], None]] = None, keep: tuple[str, ...] = ()):
    """Run `stage` to its total; returns (final state, summary dict).

    With `run_dir`: config.json, metrics.csv (one row per chunk), Orbax checkpoints every
    `checkpoint_every` units and at the end (async, keep the last few), summary.json; an
    exception or Ctrl-C first checkpoints the last completed chunk. A fresh run goes into
    an absent or empty folder (`keep`: entries the same command put there before, left
    alone), and one that fails before any checkpoint (a compile error, a bad setting
    found inside jit) removes what it wrote, so nothing blocks a retry. `resume=True`
    restores the newest checkpoint that reads (a damaged newer one is moved to
    `checkpoints_unreadable/` with a warning) and continues; a total below the restored
    count is refused before anything is written. `on_chunk(count, state)` runs after
    every chunk (tests interrupt runs with it).
    """
    run_dir = Path(run_dir) if run_dir is not None else None
    created = run_dir is not None and not run_dir.exists()
    if run_dir is not None:
        prepare_run_dir(run_dir, stage, resume, keep)
    found = set(os.listdir(run_dir)) if run_dir is not None else set()
    try:
        return _run(stage, run_dir, resume, progress, on_chunk)
    except BaseException:
        if run_dir is not None and not resume:
            _remove_if_nothing_saved(run_dir, created, found)
        raise


def _remove_if_nothing_saved(run_dir: Path, created: bool, found: set) -> None:
    """Undo a fresh run whose run saved no checkpoint: remove every entry of run_dir that
    was not there before it started (`found`)."""
    checkpoints = run_dir / "checkpoints"
    if checkpoints.exists() and any(c.name.isdigit() for c in checkpoints.iterdir()):
        return
    for path in run_dir.iterdir():
        if path.name not in found:
            if path.is_dir():
                shutil.rmtree(path)
            else:
                path.unlink()
    if created and not any(run_dir.iterdir()):
        run_dir.rmdir()


def _restore(stage: Stage, run_dir: Path):
    """(state, count, skipped) of the newest checkpoint of run_dir that reads, or (None,
    0, {}) when there is none; `skipped` maps the newer steps that did not read to why."""
    from dcsl_jax import checkpoint as ckpt
    folder = run_dir / "checkpoints"
    if not folder.is_dir():
        return None, 0, {}
    target = stage.target() if stage.target else jax.eval_shape(stage.init)
    mngr = ckpt.manager(folder, stage.keep_checkpoints, async_save=False)
    try:
        state, step, skipped = ckpt.restore_readable(mngr, target)
    except ckpt.UnreadableCheckpoints as err:
        raise RunDirError(f"{err}; nothing was changed") from None
    finally:
        mngr.close()
    if state is None:
        return None, 0, {}
    if stage.target is None:
        # a stage without a restore target builds its state uncommitted to a device;
        # Orbax's restore is committed, and jit keys on that: one more compile per resume
        state = jax.tree_util.tree_map(lambda x: jax.numpy.asarray(np.asarray(x)), state)
    return state, stage.count(state), skipped


def _set_aside(run_dir: Path, skipped: dict, unit: str, count: int) -> None:
    """Move the checkpoints that did not read to `checkpoints_unreadable/` (kept for the
    user, and out of the way of the run saving those steps again); one warning."""
    folder, aside = run_dir / "checkpoints", run_dir / "checkpoints_unreadable"
    aside.mkdir(exist_ok=True)
    for step in skipped:
        dest = aside / str(step)
        while dest.exists():
            dest = dest.with_name(dest.name + "_")
        shutil.move(str(folder / str(step)), dest)
    listed = "; ".join(f"{folder / str(s)} ({why})" for s, why in skipped.items())
    warnings.warn(f"cannot read {listed}; resuming from {unit} {count} instead (moved to "
                  f"{aside})", stacklevel=5)


def _run(stage: Stage, run_dir: Optional[Path], resume: bool, progress: bool, on_chunk):
    from tqdm.auto import tqdm

    from dcsl_jax import checkpoint as ckpt   # here: importing Orbax costs ~2 s
    from dcsl_jax.provenance import code_version, provenance

    code_version()       # the code as this run starts (read once per process)
    state, start, skipped = (_restore(stage, run_dir) if resume and run_dir is not None
                             else (None, 0, {}))
    if start > stage.total:
        raise RunDirError(f"{run_dir}: the run is at {stage.unit} {start}, past the "
                          f"{stage.total} asked for; resume with --{stage.unit}s {start} or "
                          "more (nothing was changed)")
    if skipped:
        _set_aside(run_dir, skipped, stage.unit, start)
    if run_dir is not None:
        write_atomic(run_dir / "config.json", stage.config_json)
    mngr = ckpt.manager(run_dir / "checkpoints", stage.keep_checkpoints) if run_dir else None
    if state is None:
        state = stage.init()
    key = stage.unit
    log = MetricsLog(run_dir / "metrics.csv" if run_dir else None, keep_until=start, key=key)
    bar = tqdm(total=stage.total, initial=start, disable=not progress, unit=stage.unit,
               desc=stage.name, dynamic_ncols=True)
    t_start, first_chunk_s, saved, count = time.perf_counter(), None, start, start
    try:
        for n in chunk_plan(start, stage.total, stage.chunk, stage.checkpoint_every):
            t0 = time.perf_counter()
            state, metrics = stage.advance(state, n)
            count = stage.count(state)
            dt = time.perf_counter() - t0
            first_chunk_s = dt if first_chunk_s is None else first_chunk_s
            row = {key: count, **metrics, f"{stage.unit}s_per_s": n / dt,
                   "wall_s": time.perf_counter() - t_start}
            log.append(row)
            if mngr and (count % stage.checkpoint_every == 0 or count == stage.total):
                ckpt.save(mngr, count, state, stage.config_json)
                saved = count
            bar.update(n)
            bar.set_postfix(stage.postfix(row))
            if on_chunk:
                on_chunk(count, state)
    except BaseException:
        # keep what was done: the last fully advanced state is checkpointed before leaving
        if mngr and count > saved:
            ckpt.save(mngr, count, state, stage.config_json)
        raise
    finally:
        bar.close()
        log.close()
        if mngr:
            mngr.wait_until_finished()
            mngr.close()
    summary = stage.finish(state, log.rows, run_dir, first_chunk_s)
    inputs = stage.inputs or {"configs": {"run": json.loads(stage.config_json)}}
    summary = {**summary, "provenance": provenance(**inputs)}
    if run_dir:
        write_atomic(run_dir / "summary.json", json.dumps(summary, indent=2))
    return state, summary


__all__ = ["Stage", "RunDirError", "MetricsLog", "run", "chunk_plan", "prepare_run_dir",
           "check_fresh", "RUNNER_FILES", "write_atomic", "write_csv", "seed_row",
           "seed_slice", "group_rows", "SEP", "TB_DIR", "Events", "tb_place", "tb_column"]
