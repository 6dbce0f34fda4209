"""Extraction seed sweeps under the runner (issue #14): seed-steps/s for 1, 4, 5, 8, 32
seeds, and where the time goes.

    python bench/extract_sweep_speed.py [--preset antmaze-large] [--seeds 1,4,5,8,32]
        [--what chunk,relabel,summary,stage,run] [--chunk 1000] [--n 1000000] [--quick]

Every number is of `extract.sweep_programs(cfg, dataset, seeds)`, the programs the
runner's extraction Stage runs (seeds = 1: today's single-seed `train_chunk` /
`relabel_state`; n: their `jit(vmap(...))`), on synthetic data of the preset's dims
(bench/extract_speed.py `synthetic`). --what:

  chunk    one jitted lax.scan of --chunk updates of every seed (device only)
  relabel  one relabel of every seed's lengths (device only)
  summary  the length summary of every seed (sort of all N lengths) + its move to the
           host: what the stage did after every chunk before the cache (now: only after
           a relabel and at a run's start)
  stage    Stage.advance on a chunk without relabel (chunk + metrics to the host + the
           cached summary): `host_ms` = advance - chunk is the per-chunk host work
  run      a whole runner run (`--steps` steps, a relabel every `--relabel-every`, no run
           directory, compiled programs: the stage's second run), wall seconds

Per-seed vs shared work: for every `what` a least-squares line t(n) = fixed + n x per_seed
over the seed counts (`fits` in the JSON): `fixed` is what a call costs whatever the seed
count (launches, host), `per_seed` what each more seed adds. Goals (issue #14, checked on
`run` and `chunk`): 5 seeds <= 1.5x one seed's wall time; 32 seeds >= 10x the seed-steps/s
of one. The JSON goes to $OUT or bench/results/ (bench/common.py write_results).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax
import jax.numpy as jnp
import numpy as np

from common import timed, write_results
from common import synthetic
from dcsl_jax.presets import get_config
from dcsl_jax.extraction.stage import make_stage, sweep_programs
from dcsl_jax.runner import run

# --quick: the tests' network sizes, so the CPU smoke compiles in seconds
TINY_NETS = {"model.hidden": 32, "model.rep_hidden": 16, "model.state_latent": 16, "train.batch_size": 16, "model.skill_dim": 3, "relabel.delta_max": 12, "relabel.relabel_chunk": 4096}


def measure(what: str, cfg, progs, stage, repeats: int) -> dict:
    seeds, state = progs.seeds, progs.init()
    n = jnp.int32(cfg.chunk_steps)
    if what == "chunk":
        first, t, _ = timed(lambda s: progs.chunk(s, progs.data, n), state, repeats=repeats)
        return {"first_call_s": first, "call_s": t,
                "seed_steps_per_s": seeds * cfg.chunk_steps / t}
    if what == "relabel":
        first, t, _ = timed(lambda s: progs.relabel(s, progs.data), state, repeats=repeats)
        return {"first_call_s": first, "call_s": t}
    if what == "summary":
        first, t, _ = timed(lambda s: jax.device_get(progs.stats(s.lengths, progs.data)),
                            state, repeats=repeats)
        return {"first_call_s": first, "call_s": t}
    if what == "stage":
        # the first chunk from the start ends off the relabel grid (relabel_every >
        # chunk): advance = chunk + host work; repeated from the same state
        state = stage.init()
        stage.advance(state, cfg.chunk_steps)                              # compile, cache
        chunk_t = timed(lambda s: progs.chunk(s, progs.data, n), state, repeats=repeats)[1]
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            stage.advance(state, cfg.chunk_steps)
            times.append(time.perf_counter() - t0)
        t = float(np.median(times))
        return {"call_s": t, "chunk_s": chunk_t, "host_ms": 1e3 * (t - chunk_t),
                "seed_steps_per_s": seeds * cfg.chunk_steps / t}
    if what == "run":
        t0 = time.perf_counter()
        run(stage, None, progress=False)                                   # compiles
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        run(stage, None, progress=False)
        t = time.perf_counter() - t0
        return {"first_call_s": first, "call_s": t, "seed_steps_per_s": seeds * cfg.train.steps / t}
    raise SystemExit(f"unknown --what {what!r}")


def fit(rows: list[dict]) -> dict:
    """t(n) = fixed + n * per_seed (least squares over the seed counts), in ms."""
    n = np.array([r["seeds"] for r in rows], float)
    t = np.array([r["call_s"] for r in rows], float)
    if len(set(n)) < 2:
        return {}
    per_seed, fixed = np.polyfit(n, t, 1)
    return {"fixed_ms": 1e3 * fixed, "per_seed_ms": 1e3 * per_seed}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="antmaze-large")
    ap.add_argument("--seeds", default="1,4,5,8,32")
    ap.add_argument("--what", default="chunk,relabel,summary,stage,run")
    ap.add_argument("--chunk", type=int, default=1000, help="steps per jitted chunk")
    ap.add_argument("--steps", type=int, default=4000, help="steps of a `run`")
    ap.add_argument("--relabel-every", type=int, default=2000, help="relabel interval of a `run`")
    ap.add_argument("--batch", type=int, help="batch size (default: the preset's)")
    ap.add_argument("--n", type=int, default=1_000_000, help="dataset size")
    ap.add_argument("--devices", default=None, help="'all' or N: split the seeds (default one)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--tag", default="", help="suffix of the JSON file name")
    ap.add_argument("--quick", action="store_true",
                    help="CPU smoke: pointmaze-medium, tiny nets and data, seeds 1,2")
    args = ap.parse_args()
    nets = {}
    if args.quick:
        args.preset, args.seeds, nets = "pointmaze-medium", "1,2", TINY_NETS
        args.chunk, args.steps, args.relabel_every, args.n, args.repeats = 20, 80, 40, 20_000, 2
    devices = args.devices if args.devices in (None, "all") else int(args.devices)
    cfg = get_config(args.preset, **{"train.batch_size": args.batch} if args.batch else {}, **nets, relabel=dict(relabel_every=args.relabel_every), train=dict(scan_steps=args.chunk, checkpoint_every=args.steps, steps=args.steps))
    dataset = synthetic(cfg, args.n)
    if cfg.relabel.relabel_every <= cfg.chunk_steps:
        raise SystemExit("--relabel-every must exceed --chunk (the stage row times a chunk "
                         "without relabel)")
    whats = args.what.split(",")
    by_what = {what: [] for what in whats}
    for seeds in (int(s) for s in args.seeds.split(",")):
        progs = sweep_programs(cfg, dataset, seeds, devices)
        stage = make_stage(cfg, dataset, seeds, devices, programs=progs)   # compiled once
        for what in whats:
            part = by_what[what]
            row = {"what": what, "seeds": seeds, **measure(what, cfg, progs, stage,
                                                           args.repeats)}
            if part and "seed_steps_per_s" in row:
                row["vs_1_seed"] = row["seed_steps_per_s"] / part[0]["seed_steps_per_s"]
            if part:
                row["wall_vs_1_seed"] = row["call_s"] / part[0]["call_s"]
            part.append(row)
            print(row, flush=True)
    rows = [r for what in whats for r in by_what[what]]
    fits = {what: fit(by_what[what]) for what in whats}
    for what, f in fits.items():
        print(f"{what}: fixed {f.get('fixed_ms', float('nan')):.2f} ms + "
              f"{f.get('per_seed_ms', float('nan')):.2f} ms per seed")
    goals = {}
    for what in ("run", "chunk"):
        by = {r["seeds"]: r for r in rows if r["what"] == what}
        if 1 in by and 5 in by:
            goals[f"{what}: 5 seeds wall <= 1.5x one"] = by[5]["call_s"] / by[1]["call_s"]
        if 1 in by and 32 in by:
            goals[f"{what}: 32 seeds >= 10x seed-steps/s"] = (by[32]["seed_steps_per_s"]
                                                          / by[1]["seed_steps_per_s"])
    for name, value in goals.items():
        print(f"goal {name}: {value:.2f}")
    write_results("extract_sweep_speed" + (f"_{args.tag}" if args.tag else ""), rows,
                  {"preset": args.preset, "batch": cfg.train.batch_size, "dataset_size": args.n,
                   "chunk": cfg.chunk_steps, "run_steps": args.steps,
                   "relabel_every": args.relabel_every, "devices": args.devices,
                   "fits": fits, "goals": goals, "quick": args.quick})


if __name__ == "__main__":
    main()
