"""DCSL variants as one vmapped extraction against each alone: what sharing the program
(extraction/dcsl/variants.py, paper_row's default) costs and saves.

    python bench/extract_variants_speed.py [--preset pickplace-rp]
        [--methods dcsl,dcsl-norelabel] [--steps 2000] [--n 200000] [--quick]

For the separate runs and for the shared one: a whole runner run of --steps updates (relabels
every --relabel-every, no run directory) twice on the same compiled programs: `first_s`
(compile included) and `run_s` (the second run). "separate" sums the methods' single runs
(one after another, as one process would run them); "shared" is one run of all of them.
The row's decision: shared pays when its run_s (and first_s) are below the separate sum.
Synthetic data of the preset's dims (bench/common.py `synthetic`). The JSON goes to $OUT or
bench/results/.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import synthetic, write_results  # noqa: E402
from dcsl_jax.extraction.dcsl.variants import shared_config  # noqa: E402
from dcsl_jax.extraction.stage import make_stage, sweep_programs  # noqa: E402
from dcsl_jax.presets import get_config  # noqa: E402
from dcsl_jax.runner import run  # noqa: E402

# --quick: the tests' network sizes, so the CPU smoke compiles in seconds
TINY_NETS = {"model.hidden": 32, "model.rep_hidden": 16, "model.state_latent": 16, "train.batch_size": 16, "model.skill_dim": 3, "relabel.relabel_chunk": 4096}


def two_runs(cfg, dataset, variants=None) -> tuple[float, float]:
    """(first run's seconds incl. compile, second run's) of one Stage's programs."""
    progs = sweep_programs(cfg, dataset, variants=variants)
    times = []
    for _ in range(2):
        stage = make_stage(cfg, dataset, programs=progs, variants=variants)
        t0 = time.perf_counter()
        run(stage, None, progress=False)
        times.append(time.perf_counter() - t0)
    return times[0], times[1]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="pickplace-rp")
    p.add_argument("--methods", default="dcsl,dcsl-norelabel")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--relabel-every", type=int, default=1000)
    p.add_argument("--n", type=int, default=200_000, help="dataset transitions")
    p.add_argument("--quick", action="store_true", help="tiny nets and data (CPU smoke)")
    args = p.parse_args(argv)
    extra = dict(TINY_NETS) if args.quick else {}
    run_cfg = {"train.steps": args.steps, "relabel.relabel_every": args.relabel_every,
               "train.checkpoint_every": args.relabel_every, **extra}
    variants = {m: get_config(args.preset, method=m, **run_cfg)
                for m in args.methods.split(",")}
    cfg = shared_config(list(variants.values()))
    dataset = synthetic(cfg, 4_000 if args.quick else args.n)
    rows, separate = [], [0.0, 0.0]
    for name, one in variants.items():
        first, again = two_runs(one, dataset)
        separate = [separate[0] + first, separate[1] + again]
        rows.append({"run": f"alone: {name}", "members": 1, "first_s": first, "run_s": again})
    rows.append({"run": "separate (sum)", "members": len(variants), "first_s": separate[0],
                 "run_s": separate[1]})
    first, again = two_runs(cfg, dataset, variants)
    rows.append({"run": "shared", "members": len(variants), "first_s": first, "run_s": again,
                 "speedup_run": separate[1] / again, "speedup_first": separate[0] / first})
    for r in rows:
        r["member_steps_per_s"] = r["members"] * args.steps / r["run_s"]
    write_results("extract_variants_speed", rows,
                  {"preset": args.preset, "methods": list(variants), "steps": args.steps,
                   "dataset_size": int(dataset.size), "quick": args.quick,
                   "config": dataclasses.asdict(cfg) if not args.quick else None})


if __name__ == "__main__":
    main()
