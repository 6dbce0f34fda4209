"""Train steps/s per preset at its batch size (synthetic data of the preset's dims).

    python bench/extract_speed.py [--presets antmaze-large,...] [--variants flat,flat-fused]
        [--chunk 1000] [--tag NAME] [--quick]

The number is the median over timed chunks of one jitted lax.scan of `--chunk` updates
(sampling + forward + backward + Adam), i.e. what `extract` runs between host visits.
Each row also has the compile time and the chunk's kernel counts (bench/extract_profile.py
`kernel_counts`: kernels one step launches, fusions, custom calls).
Goal (issue #2): >= 3000 steps/s on an H100 for antmaze-large at batch 256.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax
import jax.numpy as jnp

from common import synthetic, timed, variant_overrides, write_results
from dcsl_jax.presets import get_config
from hlo import kernel_counts
from dcsl_jax.extraction.dcsl.train import init_train_state, train_chunk


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--presets", default="antmaze-large,antmaze-medium,kitchen,pickplace-rp,pointmaze-medium")
    ap.add_argument("--chunk", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--n", type=int, default=1_000_000, help="dataset size")
    ap.add_argument("--variants", default="flat",
                    help="comma list of variants, each '-'-joined tokens: plain (per-leaf Adam) "
                         "| flat (flattened Adam, the default), unrollN (scan unroll N), "
                         "mlpenc (skill_encoder='mlp'), fusedlstm (fused_lstm), fusedheads "
                         "(fused_heads), fused (both), bf16 (matmul_dtype='bfloat16'); "
                         "e.g. flat,flat-unroll4,flat-fused,flat-fused-bf16")
    ap.add_argument("--tag", default="", help="suffix of the JSON file name")
    ap.add_argument("--quick", action="store_true", help="CPU smoke run: tiny chunk and data")
    args = ap.parse_args()
    if args.quick:
        args.chunk, args.repeats, args.n = 20, 2, 20_000
    rows = []
    for preset in args.presets.split(","):
        for variant in args.variants.split(","):
            cfg = get_config(preset, **variant_overrides(variant), relabel=dict(relabel_every=args.chunk), train=dict(scan_steps=args.chunk, checkpoint_every=args.chunk, steps=10 * args.chunk))
            ds = synthetic(cfg, args.n)
            state = init_train_state(jax.random.PRNGKey(0), cfg, ds)
            n = jnp.int32(cfg.chunk_steps)
            t0 = time.perf_counter()
            compiled = train_chunk.lower(state, ds, cfg, n).compile()
            compile_s = time.perf_counter() - t0
            first, med, _ = timed(lambda s: compiled(s, ds, n), state, repeats=args.repeats)
            counts = kernel_counts(compiled.as_text())
            rows.append({"preset": preset, "variant": variant, "batch": cfg.train.batch_size,
                         "obs_dim": cfg.data.obs_dim, "chunk": cfg.chunk_steps,
                         "steps_per_s": cfg.chunk_steps / med,
                         "ms_per_step": 1e3 * med / cfg.chunk_steps, "compile_s": compile_s,
                         "first_call_s": first, "kernels_per_step": counts["kernels_per_step"],
                         "fusions": counts["fusions"], "custom_calls": counts["custom_calls"],
                         "matmuls": counts["matmuls"]})
            print(rows[-1], flush=True)
    write_results("extract_speed" + (f"_{args.tag}" if args.tag else ""), rows,
                  {"dataset_size": args.n, "xla_flags": os.environ.get("XLA_FLAGS", "")})


if __name__ == "__main__":
    main()
