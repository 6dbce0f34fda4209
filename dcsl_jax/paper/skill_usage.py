"""The paper's Fig. 6 on our data: the skills a trained high-level policy picks along
episodes, reduced to one dimension by PCA.

`record` rolls out one seed's greedy policy on fresh episodes (their resets differ: on
pick-place the object's start and the goal) with every skill held for `hold` low-level
steps -- the paper holds DCSL's for 10, SPiRL's length, "for a more precise analysis" --
and returns the chosen z per episode. `project` fits the PCA on one method's chosen z
(each method has its own skill space) and `consistency` says how alike the episodes'
choices are at the same high-level step. `draw` makes the figure, one panel per method:
x the first principal component, y the high-level step, one line per episode.
dcsl_jax/paper/task.py stores `record`'s output in its result JSON ("skill_usage");
dcsl_jax/paper/tables.py draws `paper_<task>-skill-usage.png` from those. From finished
runs of dcsl_jax/paper/baselines.py (CPU):

    python -m dcsl_jax paper skill-usage --runs runs/baselines --task pointmaze-medium \
        --out docs/figures/skill_usage_pointmaze-medium_cpu.png
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path


# the figure's episodes: a key of their own, not the evaluation episodes' (train.py's
# eval_seed), so the figure shows episodes the reported success rates did not use
USAGE_SEED_OFFSET = 1


def record(dcfg, skills, agent_state, episodes: int = 8, hold: int = 10) -> dict:
    """{"hold", "z" [episode][high-level step][Z], "success" [episode]}: `episodes`
    episodes of the greedy policy of `agent_state` (one seed's agent state), every skill
    executed for exactly `hold` steps (the skills' execution set to "fixed"), resets from
    PRNGKey(dcfg.eval_seed + USAGE_SEED_OFFSET). An episode that ends early (success with
    termination) has fewer steps."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from dcsl_jax.agents.config import AGENTS
    from dcsl_jax.agents.env_batch import task_backend
    from dcsl_jax.agents.skill_env import episode_stats, make_rollout
    from dcsl_jax.agents.train import dcfg_envs
    dcfg = dataclasses.replace(dcfg, backend=task_backend(dcfg.task, dcfg.backend))
    # every skill held `hold` steps: no target ends it, its cap is `hold`
    rule = skills.rule
    held = skills.replace(execution=rule.replace(max_skill_steps=jnp.full_like(rule.max_skill_steps, hold),
                                                 target_ended=jnp.zeros_like(rule.target_ended)),
                          max_skill_steps_bound=hold)
    agent = AGENTS[dcfg.agent](dcfg, skills)
    envs = dcfg_envs(dcfg)
    rollout = make_rollout(envs, held, lambda a: agent.policy(a, False), dcfg.steps_per_episode,
                           hold, dcfg.goal_dims)
    if not envs.host:
        rollout = jax.jit(rollout)
    keys_reset, key_run = jax.random.split(jax.random.PRNGKey(dcfg.eval_seed + USAGE_SEED_OFFSET))
    carry, out = rollout(agent_state, jax.random.split(keys_reset, episodes), key_run,
                         agent.policy_state(episodes))
    success = np.asarray(episode_stats(carry, dcfg.steps_per_episode)["success"])
    envs.close()
    z, valid = np.asarray(out.transition.z), np.asarray(out.valid)     # [T, E, Z], [T, E]
    return {"hold": hold, "seed_offset": USAGE_SEED_OFFSET,
            "z": [np.round(z[valid[:, e], e], 4).tolist() for e in range(episodes)],
            "success": success.tolist()}


def project(z_per_episode: list) -> tuple[list, float]:
    """(the first principal component of every chosen z, per episode; the fraction of
    the variance it explains), the PCA fitted on all of them together."""
    import numpy as np
    flat = np.concatenate([np.asarray(z, float).reshape(-1, np.shape(z)[-1])
                           for z in z_per_episode if len(z)])
    mean = flat.mean(0)
    _, sv, vt = np.linalg.svd(flat - mean, full_matrices=False)
    explained = float(sv[0] ** 2 / max(np.sum(sv ** 2), 1e-12))
    return [((np.asarray(z, float) - mean) @ vt[0]).tolist() if len(z) else []
            for z in z_per_episode], explained


def consistency(pc_per_episode: list) -> float:
    """How far the episodes' choices at the same high-level step lie apart, relative to
    all choices: the mean over steps (those two or more episodes reach) of the std across
    episodes at that step, over the std of every value. 0: every episode picks the same
    skill at each step; about 1: the step says nothing about the choice."""
    import numpy as np
    longest = max(len(p) for p in pc_per_episode)
    at_step = [[p[k] for p in pc_per_episode if len(p) > k] for k in range(longest)]
    spread = [np.std(v) for v in at_step if len(v) >= 2]
    overall = np.std(np.concatenate([np.asarray(p, float) for p in pc_per_episode]))
    return float(np.mean(spread) / overall) if spread and overall > 0 else float("nan")


def draw(panels: list, path: Path, title: str) -> None:
    """panels: [(label, record's output)]; one panel each, PC 1 against the high-level
    step, one line per episode (solid: it succeeded)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    fig, axes = plt.subplots(1, len(panels), figsize=(4.0 * len(panels), 4.4), dpi=120,
                             squeeze=False)
    for ax, (label, usage) in zip(axes[0], panels):
        pcs, explained = project(usage["z"])
        colours = plt.cm.viridis(np.linspace(0, 0.9, len(pcs)))
        for pc, ok, colour in zip(pcs, usage["success"], colours):
            ax.plot(pc, np.arange(len(pc)), marker="o", ms=2.5, lw=1.0, color=colour,
                    ls="-" if ok else ":")
        ax.set_xlabel(f"skill, PC 1 ({100 * explained:.0f} % of variance)")
        ax.set_ylabel(f"high-level step (× {usage['hold']} low-level steps)")
        ax.set_title(f"{label}: consistency {consistency(pcs):.2f}", fontsize=9)
        ax.invert_yaxis()
    fig.suptitle(title + " (0: every episode picks alike at each step; dotted: failed)",
                 fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def load_run(run: Path, extract_run: Path):
    """(DownstreamConfig, SkillSet, seed 0's agent state) of a finished downstream run."""
    import jax

    from dcsl_jax import checkpoint as ckpt
    from dcsl_jax.agents.config import DownstreamConfig
    from dcsl_jax.agents.stage import make_stage
    from dcsl_jax.extraction.skillset import SkillSet
    dcfg = DownstreamConfig.from_json((run / "config.json").read_text())
    skills = SkillSet.load(extract_run)
    state, _ = ckpt.load_stage(run / "checkpoints", make_stage(dcfg, skills).init)
    return dcfg, skills, jax.tree_util.tree_map(lambda x: x[0], state.agent)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m dcsl_jax paper skill-usage",
                                description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=Path, default=Path("runs/baselines"),
                   help="`paper baselines`' folder: <task>-<method>-extract, <task>-<method>-sac")
    p.add_argument("--task", default="pointmaze-medium")
    p.add_argument("--methods", default="spirl,skimo,dcsl")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--hold", type=int, default=10)
    p.add_argument("--out", type=Path, required=True, help="the figure; <out>.json beside it")
    args = p.parse_args(argv)
    from dcsl_jax.paper.random_skills import METHODS     # (label, method) of Fig. 5's panels
    labels = {method: label for label, method in METHODS}
    from dcsl_jax.provenance import provenance
    panels, configs = [], {}
    for method in args.methods.split(","):
        run, ex = (args.runs / f"{args.task}-{method}-sac", args.runs / f"{args.task}-{method}-extract")
        if not (run / "summary.json").exists():
            print(f"{run}: no finished downstream run (dcsl_jax/paper/baselines.py makes "
                  "it)", file=sys.stderr)
            return 2
        usage = record(*load_run(run, ex), episodes=args.episodes, hold=args.hold)
        configs[method] = json.loads((run / "config.json").read_text())
        pcs, explained = project(usage["z"])
        usage.update(consistency=consistency(pcs), pc1_variance=explained)
        panels.append((labels.get(method, method), usage))
        print(f"{method}: consistency {usage['consistency']:.3f}, PC 1 {100 * explained:.0f} %,"
              f" {int(sum(usage['success']))} of {args.episodes} episodes succeeded", flush=True)
    draw(panels, args.out, f"{args.task}, skills chosen (generated data, CPU)")
    args.out.with_suffix(".json").write_text(json.dumps(
        {"task": args.task, "episodes": args.episodes, "hold": args.hold,
         "data": "generated (ours), not D4RL",
         "methods": {label: {k: u[k] for k in ("consistency", "pc1_variance", "success")}
                     for label, u in panels},
         "provenance": provenance({"downstream": configs})}, indent=1))
    print("wrote", args.out, args.out.with_suffix(".json"))
    return 0


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["record", "project", "consistency", "draw", "USAGE_SEED_OFFSET"]
