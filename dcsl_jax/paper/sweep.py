"""Run the seed sweeps behind docs/results.md: for each task, an extraction on our
generated dataset, then n seeds of skill-prior SAC in one vmapped program.

    python -m dcsl_jax paper sweep --tasks antmaze-medium,antmaze-large \
        --seeds 5 --out runs/results                     # the paper's budgets (GPU)
    python -m dcsl_jax paper sweep --tasks pointmaze-medium --seeds 2 \
        --episodes 1024 --extract-steps 2000 --set updates_per_episode=4   # CPU-sized

    python -m dcsl_jax paper sweep --tasks antmaze-medium,pickplace-rp --seeds 3 \
        --variants "paper:;norm:data.obs_norm=True;ema:model.target_encoder=ema"   # extraction switches

Each task writes <out>/<task>-<agent>/ (its extraction in ./extract); with --variants,
one <out>/<task>-<agent>-<variant>/ per named set of extraction overrides (values parsed as
by --set; `name:` alone is the preset). A finished run is skipped, an unfinished one
resumed, so the script can be rerun after a cut. Then `python -m dcsl_jax paper results
<out>` redraws the tables and figures (a variant table with the relabeled lengths).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from dcsl_jax.xla_flags import cpu_workaround

cpu_workaround()


def main(argv=None) -> int:
    from dcsl_jax.agents.stage import downstream, format_summary
    from dcsl_jax.agents.config import downstream_config
    from dcsl_jax.overrides import parse_override, parse_variants
    from dcsl_jax.presets import get_config

    p = argparse.ArgumentParser(prog="python -m dcsl_jax paper sweep",
                                description=__doc__.splitlines()[0])
    p.add_argument("--tasks", default="antmaze-medium,antmaze-large,pickplace-me,"
                                      "pickplace-mr,pickplace-rp")
    p.add_argument("--agent", default="sac")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--episodes", type=int, help="per seed (default: the paper's 4000)")
    p.add_argument("--extract-steps", type=int, help="default: the paper's 100000")
    p.add_argument("--generator-backend", choices=("mujoco", "mjx"),
                   help="simulator of the generated datasets (mjx: antmaze on the GPU)")
    p.add_argument("--out", type=Path, default=Path("runs/results"))
    p.add_argument("--set", type=parse_override, action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--extract-set", type=parse_override, action="append", default=[],
                   metavar="KEY=VALUE", help="extraction Config override for every run")
    p.add_argument("--variants", type=parse_variants, default={"": {}},
                   help='named extraction overrides, "name:key=value,key=value;name2:..."')
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    runs = [(task, name, overrides) for task in args.tasks.split(",")
            for name, overrides in args.variants.items()]
    for task, variant, variant_overrides in runs:
        overrides = {"seeds": args.seeds, "agent": args.agent, **dict(args.set)}
        if args.episodes:
            overrides["episodes"] = args.episodes
        dcfg = downstream_config(task, overrides)
        extract = {"data.generator_backend": args.generator_backend} if args.generator_backend else {}
        if args.extract_steps:
            extract["train.steps"] = args.extract_steps
        extract.update(dict(args.extract_set), **variant_overrides)
        run = args.out / "-".join(filter(None, (task, args.agent, variant)))
        if (run / "summary.json").exists():
            print(f"{run}: done, skipped")
            continue
        t0 = time.perf_counter()
        _, summary = downstream(dcfg, run, extract_cfg=get_config(task, **extract),
                                resume=(run / "config.json").exists(),
                                progress=not args.no_progress)
        print(format_summary(summary), f"\n  wall {time.perf_counter() - t0:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
