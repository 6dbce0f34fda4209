"""Relabel of 1M synthetic states (delta_max = 30) vs the NumPy loop of Algorithm 2.

    python bench/relabel_speed.py [--n 1000000] [--subset 300] [--chunks 16384,65536] [--quick]

The NumPy reference (dcsl_jax/reference.py) runs on `--subset` starts and is scaled to
per-state time; the ratio is reference time per state over jitted time per state.
Goals (issue #2): 1M states <= 100 ms on an H100 and >= 1000x the NumPy loop.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax
import numpy as np

from common import timed, write_results
from common import synthetic
from dcsl_jax.presets import get_config
from dcsl_jax.data.dataset import initial_lengths
from dcsl_jax.extraction.dcsl.model import init_params
from dcsl_jax.extraction.dcsl.reference import relabel_reference
from dcsl_jax.extraction.dcsl.relabel import relabel


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="antmaze-large")
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--subset", type=int, default=300)
    ap.add_argument("--chunks", default="16384,65536,262144")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    if args.quick:
        args.n, args.subset, args.chunks = 50_000, 50, "16384"
    base = get_config(args.preset)
    ds = synthetic(base, args.n)
    params = init_params(jax.random.PRNGKey(0), base)
    lengths = initial_lengths(ds, base)
    rows = []
    for chunk in [int(c) for c in args.chunks.split(",")]:
        cfg = get_config(args.preset, relabel=dict(relabel_chunk=chunk))
        first, med, out = timed(lambda: relabel(params, ds, lengths, cfg), repeats=5)
        rows.append({"what": f"jit relabel (chunk {chunk})", "states": args.n,
                     "seconds": med, "us_per_state": 1e6 * med / args.n, "first_call_s": first,
                     "H_mean": float(np.mean(np.asarray(out)))})
        print(rows[-1], flush=True)
    best = min(rows, key=lambda r: r["seconds"])
    obs = np.asarray(ds.observations)
    timeouts = np.zeros(args.n, bool)
    timeouts[np.asarray(ds.episode_end)] = True
    starts = np.random.default_rng(0).choice(args.n - 100, args.subset, replace=False)
    t0 = time.perf_counter()
    relabel_reference(params, obs, timeouts, np.asarray(lengths), base, starts=starts)
    ref = (time.perf_counter() - t0) / args.subset
    rows.append({"what": "NumPy loop of Algorithm 2 (per-state, scaled)", "states": args.subset,
                 "seconds": ref * args.n, "us_per_state": 1e6 * ref})
    rows.append({"what": "speed-up of best jit over NumPy", "states": args.n,
                 "seconds": None, "us_per_state": None,
                 "ratio": ref * args.n / best["seconds"]})
    write_results("relabel_speed", rows, {"preset": args.preset, "delta_max": base.relabel.delta_max})


if __name__ == "__main__":
    main()
