"""Train steps/s per preset at its batch size (synthetic data of the preset's dims).

    python bench/extract_speed.py [--presets antmaze-large,...] [--steps 2000] [--quick]

The number is the median over timed chunks of one jitted lax.scan of `--chunk` updates
(sampling + forward + backward + Adam), i.e. what `extract` runs between host visits.
Goal (issue #2): >= 3000 steps/s on an H100 for antmaze-large at batch 256.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax
import jax.numpy as jnp
import numpy as np

from common import timed, write_results
from dcsl_jax.config import get_config
from dcsl_jax.data.dataset import from_arrays
from dcsl_jax.extract import init_train_state, train_chunk


def synthetic(cfg, n: int, episode: int = 1000, seed: int = 0):
    rng = np.random.default_rng(seed)
    timeouts = (np.arange(n) % episode) == episode - 1
    obs = np.cumsum(rng.normal(scale=0.05, size=(n, cfg.obs_dim)), 0).astype(np.float32)
    return from_arrays(dict(observations=obs, timeouts=timeouts,
                            actions=rng.uniform(-1, 1, (n, cfg.action_dim)).astype(np.float32)))


def variant_overrides(variant: str) -> dict:
    out = {"flat_optimizer": True}
    for token in variant.split("-"):
        if token in ("flat", "plain"):
            out["flat_optimizer"] = token == "flat"
        elif token.startswith("unroll"):
            out["scan_unroll"] = int(token[len("unroll"):])
        elif token == "mlpenc":
            out["skill_encoder"] = "mlp"
        else:
            raise SystemExit(f"unknown variant token {token!r}")
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--presets", default="antmaze-large,antmaze-medium,kitchen,pickplace-rp,pointmaze-medium")
    ap.add_argument("--chunk", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--n", type=int, default=1_000_000, help="dataset size")
    ap.add_argument("--variants", default="flat",
                    help="comma list of variants, each '-'-joined tokens: plain (per-leaf Adam) "
                         "| flat (flattened Adam, the default), unrollN (scan unroll N), "
                         "mlpenc (skill_encoder='mlp'); e.g. flat,flat-unroll4,flat-mlpenc")
    ap.add_argument("--quick", action="store_true", help="CPU smoke run: tiny chunk and data")
    args = ap.parse_args()
    if args.quick:
        args.chunk, args.repeats, args.n = 20, 2, 20_000
    rows = []
    for preset in args.presets.split(","):
        for variant in args.variants.split(","):
            cfg = get_config(preset, scan_steps=args.chunk, relabel_every=args.chunk,
                             checkpoint_every=args.chunk, steps=10 * args.chunk,
                             **variant_overrides(variant))
            ds = synthetic(cfg, args.n)
            state = init_train_state(jax.random.PRNGKey(0), cfg, ds)
            fn = lambda s: train_chunk(s, ds, cfg, jnp.int32(cfg.chunk_steps))
            first, med, _ = timed(fn, state, repeats=args.repeats)
            rows.append({"preset": preset, "variant": variant, "batch": cfg.batch_size,
                         "obs_dim": cfg.obs_dim, "chunk": cfg.chunk_steps,
                         "steps_per_s": cfg.chunk_steps / med,
                         "ms_per_step": 1e3 * med / cfg.chunk_steps, "first_call_s": first})
            print(rows[-1], flush=True)
    write_results("extract_speed", rows, {"dataset_size": args.n})


if __name__ == "__main__":
    main()
