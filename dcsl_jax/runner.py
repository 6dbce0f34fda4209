"""The one host loop every stage runs under: run directory, config.json, metrics CSV,
Orbax checkpoints with exact resume, tqdm progress, checkpoint on Ctrl-C, summary.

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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

import jax
import numpy as np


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
    stage maps an older file onto the current fields with it); default json.loads.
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
    run_files: tuple[str, ...] = ("config.json", "metrics.csv", "checkpoints", "summary.json")
    target: Optional[Callable[[], Any]] = None
    read_config: Callable[[str], dict] = json.loads


def prepare_run_dir(run_dir: Path, stage: Stage, resume: bool) -> None:
    """Never overwrite a run; on resume, the saved config must match (but `may_change`)."""
    config_file = run_dir / "config.json"
    if resume:
        if not config_file.exists():
            raise RunDirError(f"{run_dir}: nothing to resume (no config.json)")
        saved = stage.read_config(config_file.read_text())
        now = stage.read_config(stage.config_json)
        differs = sorted(k for k in set(saved) | set(now)
                         if k not in stage.may_change and saved.get(k) != now.get(k))
        if differs:
            allowed = ", ".join(f"--{k}" for k in stage.may_change) or "nothing"
            raise RunDirError(f"{run_dir}: saved config differs in {', '.join(differs)}; "
                              f"resume with the same settings (only {allowed} may change)")
        return
    if run_dir.exists() and any((run_dir / name).exists() for name in stage.run_files):
        raise RunDirError(f"{run_dir}: already holds a run; pass --resume to continue it "
                          "or choose another --run directory (nothing was overwritten)")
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
    memory, not an empty string."""

    def __init__(self, path: Optional[Path], keep_until: Optional[int], key: str):
        self.path, self.key = path, key
        self.rows: list[dict] = []
        if path is not None and keep_until is not None and path.exists():
            with path.open() as f:
                self.rows = [{k: v for k, v in r.items() if v != ""}
                             for r in csv.DictReader(f) if int(float(r[key])) <= keep_until]

    def append(self, row: dict) -> None:
        self.rows.append(row)
        if self.path is not None:
            write_csv(self.path, self.rows)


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
    one seed `<key>_std` and per-seed columns `<key>/s<k>` (k = position in the sweep).
    A single value (no seed axis) gives just `<key>`."""
    row = {}
    for key, values in jax.device_get(metrics).items():
        values = np.atleast_1d(np.asarray(values, np.float64))
        row[key] = float(values.mean())
        if values.size > 1:
            row[f"{key}_std"] = float(values.std())
            row.update({f"{key}/s{k}": float(v) for k, v in enumerate(values)})
    return row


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
        on_chunk: Optional[Callable[[int, Any], None]] = None):
    """Run `stage` to its total; returns (final state, summary dict).

    With `run_dir`: config.json, metrics.csv (one row per chunk), Orbax checkpoints every
    `checkpoint_every` units and at the end (async, keep the last few), summary.json; an
    exception or Ctrl-C first checkpoints the last completed chunk. A fresh run that
    fails before any chunk completes (a compile error, a bad setting found inside jit)
    leaves nothing behind that would block a retry: its config.json, metrics.csv and
    empty checkpoints folder are removed. `resume=True` restores the latest checkpoint
    and continues. `on_chunk(count, state)` runs after every chunk (tests interrupt runs
    with it).
    """
    run_dir = Path(run_dir) if run_dir is not None else None
    created = run_dir is not None and not run_dir.exists()
    if run_dir is not None:
        prepare_run_dir(run_dir, stage, resume)
    try:
        return _run(stage, run_dir, resume, progress, on_chunk)
    except BaseException:
        if run_dir is not None and not resume:
            _remove_if_nothing_saved(run_dir, created)
        raise


def _remove_if_nothing_saved(run_dir: Path, created: bool) -> None:
    """Undo a fresh run directory whose run saved no checkpoint."""
    checkpoints = run_dir / "checkpoints"
    if checkpoints.exists() and any(c.name.isdigit() for c in checkpoints.iterdir()):
        return
    shutil.rmtree(checkpoints, ignore_errors=True)
    for name in ("config.json", "metrics.csv"):
        (run_dir / name).unlink(missing_ok=True)
    if created and not any(run_dir.iterdir()):
        run_dir.rmdir()


def _run(stage: Stage, run_dir: Optional[Path], resume: bool, progress: bool, on_chunk):
    from tqdm.auto import tqdm

    from dcsl_jax import checkpoint as ckpt   # here: importing Orbax costs ~2 s

    if run_dir is not None:
        write_atomic(run_dir / "config.json", stage.config_json)
    mngr = ckpt.manager(run_dir / "checkpoints", stage.keep_checkpoints) if run_dir else None
    state, start = None, 0
    if resume and mngr is not None and mngr.latest_step() is not None:
        target = stage.target() if stage.target else jax.eval_shape(stage.init)
        state, _ = ckpt.restore(mngr, target)
        start = stage.count(state)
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
        if mngr:
            mngr.wait_until_finished()
            mngr.close()
    summary = stage.finish(state, log.rows, run_dir, first_chunk_s)
    if run_dir:
        write_atomic(run_dir / "summary.json", json.dumps(summary, indent=2))
    return state, summary


__all__ = ["Stage", "RunDirError", "MetricsLog", "run", "chunk_plan", "prepare_run_dir",
           "write_atomic", "write_csv", "seed_row", "seed_slice"]
