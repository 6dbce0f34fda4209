"""The paper's Fig. 5 on our data: 50 random skills of SPiRL, SkiMo and DCSL, each executed
from one start state, one panel per method.

    python -m dcsl_jax paper random-skills --task pointmaze-medium \
        --out docs/figures/random_skills_pointmaze-medium_cpu.png            # CPU
    python -m dcsl_jax paper random-skills --task antmaze-large --arena \
        --out docs/figures/random_skills_antmaze-large_arena_cpu.png  # CPU ~15 min

Skills come from `<runs>/<task>-<method>-extract` (dcsl_jax/paper/baselines.py's
extractions; a missing one is run first with that script's budget). Every method executes
the same 50 skills z = tanh(eps), eps ~ N(0, I) (the skills' prior p(z); `--draw
uniform`: U(-1, 1)) by its own execution rule (SPiRL / SkiMo 10 steps, DCSL until its
target or delta_max; `--horizon N`: N steps for all) from the same start: PointMaze's
free cell nearest the maze centre; `--arena`: the paper's open floor (AntMaze with no
wall collisions, the ant at the maze centre). Each panel and `<out>.json` give the end
points' reach and spread (`spread`).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dcsl_jax.xla_flags import cpu_workaround

cpu_workaround()

METHODS = (("SPiRL", "spirl"), ("SkiMo", "skimo"), ("DCSL", "dcsl"))


def start_env(task: str, arena: bool):
    """(unbatched MJX env, its start state, wall squares [(x, y, side)]) for the task."""
    import jax.numpy as jnp
    import numpy as np

    from dcsl_jax.envs import make_env
    from dcsl_jax.tasks import ENVS, get_task
    name = get_task(task).env
    if ENVS[name].attr == "PointMaze":
        env = make_env(name, backend="mjx")
        grid = env.maze_map
        free = [(r, c) for r, row in enumerate(grid) for c, v in enumerate(row) if v != 1]
        centre = np.array([len(grid), len(grid[0])]) / 2 - 0.5
        xy = env.cell_xy(min(free, key=lambda rc: np.sum((np.array(rc) - centre) ** 2)))
        walls = [(c + 0.5 - len(row) / 2, len(grid) / 2 - (r + 0.5), 1.0)
                 for r, row in enumerate(grid) for c, v in enumerate(row) if v == 1]
        return env, env.reset_to(jnp.asarray(xy), jnp.asarray(xy) + 100.0), walls
    if ENVS[name].attr != "AntMaze":
        raise ValueError(f"{task}: a pointmaze or antmaze task")
    from dcsl_jax.envs.antmaze import MAZE_SIZE_SCALING, MAZES, cell_to_xy
    env = make_env(name, backend="mjx", walls="none" if arena else "quadrant",
                   terminate_on_success=False)
    grid = MAZES[env.maze]
    qpos = np.array(env.init_qpos)
    if arena:   # the paper: obstacles removed, the ant at the centre of the maze
        qpos[:2] = cell_to_xy(env.maze, np.array([len(grid) // 2, len(grid[0]) // 2]))
    walls = [] if arena else [(*cell_to_xy(env.maze, np.array([r, c])), MAZE_SIZE_SCALING)
                              for r, row in enumerate(grid) for c, v in enumerate(row) if v == 1]
    return env, env.reset_to(qpos, np.zeros(14), np.full(2, 1e3)), walls


def execute(skills, env, state0, z, horizon: int | None):
    """xy [S, T + 1, 2] and the live mask [S, T + 1] of every skill executed from state0."""
    import jax
    import jax.numpy as jnp

    from dcsl_jax.envs.wrappers import VmapWrapper
    n, cap = z.shape[0], horizon or skills.max_skill_steps
    batch = VmapWrapper(env)
    state = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), state0)
    obs0 = skills.observe(state.obs)
    target = skills.target(obs0, z)

    def body(carry, t):
        state, live = carry
        obs = skills.observe(state.obs)
        state = batch.step(state, skills.act(obs, z))
        nxt = skills.observe(state.obs)
        ended = (t + 1 >= cap) | (skills.reached(target, nxt) if horizon is None else False)
        return (state, live & ~ended), (state.obs[:, :2], live)

    _, (xy, live) = jax.jit(lambda s: jax.lax.scan(body, (s, jnp.ones(n, bool)),
                                                    jnp.arange(cap)))(state)
    xy = jnp.concatenate([jnp.broadcast_to(state0.obs[:2], (1, n, 2)), xy], 0)
    live = jnp.concatenate([jnp.ones((1, n), bool), live], 0)
    return jnp.swapaxes(xy, 0, 1), jnp.swapaxes(live, 0, 1)


def spread(xy, live) -> dict:
    """Where the skills end, in the plane: `reach` the mean distance of the end points from
    the start, `spread` their mean distance from their own centroid (0 when every skill
    does the same thing, whatever its reach), `steps` the mean steps executed."""
    import numpy as np
    last = live.sum(axis=1) - 1                           # the last live index per skill
    ends = xy[np.arange(xy.shape[0]), last]
    return {"reach": float(np.linalg.norm(ends - xy[0, 0], axis=1).mean()),
            "spread": float(np.linalg.norm(ends - ends.mean(0), axis=1).mean()),
            "steps": float(last.mean())}


def draw(panels, walls, path: Path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 4.2), dpi=120)
    colours = plt.cm.hsv(np.linspace(0, 1, panels[0][1].shape[0], endpoint=False))
    # one scale for every panel, so the methods' reach compares at a glance
    span = max(np.abs(xy[live] - xy[0, 0]).max() for _, xy, live in panels) * 1.15 + 1e-3
    for ax, (name, xy, live) in zip(np.atleast_1d(axes), panels):
        for x, y, side in walls:
            ax.add_patch(plt.Rectangle((x - side / 2, y - side / 2), side, side, color="0.85"))
        for k in range(xy.shape[0]):
            ax.plot(xy[k][live[k], 0], xy[k][live[k], 1], color=colours[k], lw=1.0)
        ax.plot(*xy[0, 0], "k*", ms=10)
        ax.set_xlim(xy[0, 0, 0] - span, xy[0, 0, 0] + span)
        ax.set_ylim(xy[0, 0, 1] - span, xy[0, 0, 1] + span)
        ax.set_aspect("equal")
        ax.set_title(name)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def main(argv=None) -> int:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from dcsl_jax.paper.baselines import extraction_config
    from dcsl_jax.extraction.skillset import SkillSet
    from dcsl_jax.extraction.stage import extract
    p = argparse.ArgumentParser(prog="python -m dcsl_jax paper random-skills",
                                description=__doc__.splitlines()[0])
    p.add_argument("--task", default="pointmaze-medium")
    p.add_argument("--runs", type=Path, default=Path("runs/baselines"),
                   help="folder of <task>-<method>-extract runs (`paper baselines --out`)")
    p.add_argument("--out", type=Path, default=Path("docs/figures/random_skills.png"))
    p.add_argument("--skills", type=int, default=50)
    p.add_argument("--draw", choices=("normal", "uniform"), default="normal")
    p.add_argument("--horizon", type=int, help="steps per skill (default: each method's rule)")
    p.add_argument("--arena", action="store_true", help="AntMaze without walls (the paper's)")
    p.add_argument("--data-dir", type=Path)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="tiny extractions (a smoke run)")
    args = p.parse_args(argv)
    env, state0, walls = start_env(args.task, args.arena)
    key = jax.random.PRNGKey(args.seed)
    skill_dim = extraction_config(args.task, "dcsl", args.quick).model.skill_dim
    z = (jnp.tanh(jax.random.normal(key, (args.skills, skill_dim))) if args.draw == "normal"
         else jax.random.uniform(key, (args.skills, skill_dim), minval=-1.0, maxval=1.0))
    from dcsl_jax.provenance import provenance
    panels, stats, configs = [], {}, {}
    for label, method in METHODS:
        run = args.runs / f"{args.task}-{method}-extract"
        if not (run / "summary.json").exists():
            extract(extraction_config(args.task, method, args.quick), run,
                    data_dir=args.data_dir, resume=(run / "config.json").exists())
        skills = SkillSet.load(run)
        configs[method] = json.loads((run / "config.json").read_text())
        xy, live = execute(skills, env, state0, z, args.horizon)
        rule = (f"{args.horizon} steps" if args.horizon else
                f"{skills.max_skill_steps} steps" if skills.cfg.relabel.execution == "fixed" else
                f"to its target, <= {skills.max_skill_steps}")
        xy, live = np.asarray(xy), np.asarray(live)
        stats[label] = spread(xy, live)
        panels.append((f"{label} ({rule})\nreach {stats[label]['reach']:.3f}, spread "
                       f"{stats[label]['spread']:.3f}", xy, live))
    draw(panels, walls, args.out, f"{args.skills} skills ({args.draw} draw), "
         f"{args.task}{' open floor' if args.arena else ''}, from one start")
    args.out.with_suffix(".json").write_text(json.dumps(
        {"task": args.task, "arena": args.arena, "skills": args.skills, "draw": args.draw,
         "horizon": args.horizon, "runs": str(args.runs), "per_method": stats,
         "provenance": provenance({"extract": configs})}, indent=1))
    print(args.out, json.dumps(stats))
    return 0


if __name__ == "__main__":
    sys.exit(main())
