"""Contact census of metaworld's own env under its scripted policy: which geom pairs touch
(dist < 0), and on how many steps -- the evidence behind the pruned contact masks of
``dcsl_jax/envs/metaworld.py`` (``PARTNERS``; docs/envs_metaworld.md, "what is changed").
CPU only (metaworld's env, plain MuJoCo).

    python bench/metaworld_contacts.py [--task pick-place-v3] [--n-tasks 10] [--seed 0]

Prints one row per pair (most steps first); writes JSON to $OUT/metaworld_contacts.json if
$OUT is set.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def contact_census(task: str, policy=None, n_tasks: int = 10, steps: int | None = None,
                   seed: int = 0) -> dict[tuple[str, str], int]:
    """{(geom, geom): steps in contact} over the first ``n_tasks`` MT1 tasks of ``seed``,
    ``steps`` per episode (default: the env's episode length)."""
    import collections
    import warnings

    import metaworld
    from metaworld import policies

    from dcsl_jax.data.generate.metaworld import env_episode_length

    steps = env_episode_length(task) if steps is None else steps
    warnings.filterwarnings("ignore", message=".*Constant.*")
    policy = policy or {"pick-place-v3": policies.SawyerPickPlaceV3Policy,
                        "peg-insert-side-v3": policies.SawyerPegInsertionSideV3Policy}[task]()
    mt = metaworld.MT1(task, seed=seed)
    env = mt.train_classes[task]()
    counts: collections.Counter = collections.Counter()
    name = lambda g: env.model.geom(g).name or f"g{g}:{env.model.body(env.model.geom_bodyid[g]).name}"
    for t in mt.train_tasks[:n_tasks]:
        env.set_task(t)
        obs, _ = env.reset()
        for _ in range(steps):
            obs, *_ = env.step(policy.get_action(obs))
            for c in env.data.contact[: env.data.ncon]:
                if c.dist < 0:
                    counts[(name(c.geom1), name(c.geom2))] += 1
    env.close()
    return dict(counts)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="pick-place-v3",
                   choices=("pick-place-v3", "peg-insert-side-v3"))
    p.add_argument("--n-tasks", type=int, default=10, help="MT1 tasks (episodes)")
    p.add_argument("--steps", type=int, default=None, help="steps per episode (env's: 200)")
    p.add_argument("--seed", type=int, default=0, help="MT1 seed")
    args = p.parse_args(argv)
    from dcsl_jax.data.generate.metaworld import env_episode_length

    steps = env_episode_length(args.task) if args.steps is None else args.steps
    counts = contact_census(args.task, n_tasks=args.n_tasks, steps=steps, seed=args.seed)
    rows = sorted(counts.items(), key=lambda kv: -kv[1])
    for (a, b), n in rows:
        print(f"{a:40s} {b:40s} {n:8d}")
    if os.environ.get("OUT"):
        path = Path(os.environ["OUT"]) / "metaworld_contacts.json"
        path.write_text(json.dumps({"task": args.task, "n_tasks": args.n_tasks,
                                    "seed": args.seed, "steps": steps,
                                    "pairs": [[a, b, n] for (a, b), n in rows]}, indent=1))
        print("wrote", path)
    return counts


if __name__ == "__main__":
    main()
