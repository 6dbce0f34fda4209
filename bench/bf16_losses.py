"""The loss curves of float32 vs bf16 matmuls (Config.train.matmul_dtype, issue #14), same seed.

    python bench/bf16_losses.py [--preset pointmaze-medium] [--steps 1000] [--batch 64]
        [--chunk 50] [--dtypes float32,bfloat16]

Trains from the same initial state and PRNG stream with each matmul dtype on the preset's
generated dataset (cached under ~/.cache/dcsl_jax/data; generated if missing), the paper's
networks, no relabel, and prints the per-chunk mean of each loss term side by side with the
relative difference to the first dtype. bf16 is opt-in because it changes these numbers;
this is the evidence of by how much.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax
import jax.numpy as jnp

from common import write_results
from dcsl_jax.presets import get_config
from dcsl_jax.data import load_dataset
from dcsl_jax.extraction.dcsl.train import init_train_state, train_chunk

TERMS = ("loss_total", "bc_nll", "nce", "reconstruction", "target_prediction")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="pointmaze-medium")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--chunk", type=int, default=50)
    ap.add_argument("--dtypes", default="float32,bfloat16")
    args = ap.parse_args()
    curves = {}
    for dtype in args.dtypes.split(","):
        cfg = get_config(args.preset, relabel=dict(relabel_every=args.steps, use_relabel=False), train=dict(steps=args.steps, batch_size=args.batch, scan_steps=args.chunk, checkpoint_every=args.steps, matmul_dtype=dtype))
        dataset = load_dataset(None, cfg, progress=False)
        state = init_train_state(jax.random.PRNGKey(cfg.train.seed), cfg, dataset)
        curve = []
        for _ in range(args.steps // cfg.chunk_steps):
            state, metrics = train_chunk(state, dataset, cfg, jnp.int32(cfg.chunk_steps))
            curve.append({k: float(metrics[k]) for k in TERMS})
        curves[dtype] = curve
        print(dtype, curve[-1], flush=True)
    ref, *others = list(curves)
    rows = []
    for i in range(len(curves[ref])):
        row = {"step": (i + 1) * args.steps // len(curves[ref])}
        for term in TERMS:
            a = curves[ref][i][term]
            row[f"{term}_{ref}"] = a
            for other in others:
                b = curves[other][i][term]
                row[f"{term}_{other}"] = b
                row[f"{term}_rel_diff"] = (b - a) / max(abs(a), 1e-8)
        rows.append(row)
    summary = {f"max_abs_rel_diff_{t}": max(abs(r[f"{t}_rel_diff"]) for r in rows)
               for t in TERMS} if others else {}
    print(summary)
    write_results("bf16_losses", rows, {"preset": args.preset, "batch": args.batch,
                                        "steps": args.steps, **summary})


if __name__ == "__main__":
    main()
