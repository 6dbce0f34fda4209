"""Per-subtask completion rates of the scripted kitchen generator
(dcsl_jax/data/generate/kitchen.py) at noise 0 and the default action noise, on seeded
mixed episodes (rate = completed / episodes whose plan holds the subtask). CPU only.
Prints a table, writes bench/results/kitchen_generator_success.json (or $OUT/).

    python bench/kitchen_generator_success.py [--episodes 100] [--seed 100] [--processes 2]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=100)
    p.add_argument("--processes", type=int, default=2)
    args = p.parse_args()
    from bench.common import write_results
    from dcsl_jax.data.generate import kitchen as G
    from dcsl_jax.envs.kitchen import SUBTASKS

    rows, extra = [], {"episodes": args.episodes, "seed": args.seed,
                       "processes": args.processes, "generator_version": G.VERSION,
                       "jitter": G.JITTER}
    for noise in (0.0, G.ACTION_NOISE):
        _, meta = G.generate(episodes=args.episodes, seed=args.seed, noise=noise,
                             processes=args.processes, progress=False)
        c = meta["completion"]
        for t in SUBTASKS:
            rows.append({"noise": noise, "subtask": t, "planned": c[t]["attempted"],
                         "completed": c[t]["completed"], "rate": c[t]["rate"],
                         "unplanned_done": c[t]["completed_unplanned"]})
        rows.append({"noise": noise, "subtask": "all planned done (episodes)",
                     "planned": args.episodes, "rate": c["episodes_all_planned_done"]})
        extra[f"seconds_noise_{noise}"] = meta["generation_seconds"]
        extra[f"steps_per_second_noise_{noise}"] = meta["steps_per_second"]
    write_results("kitchen_generator_success", rows, extra)


if __name__ == "__main__":
    main()
