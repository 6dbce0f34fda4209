"""The paper's comparison (Tables 1 and 2) on our data: every method on the same budget.

    python -m dcsl_jax paper baselines --out runs/baselines        # 2 mazes x 5 seeds (CPU: hours)
    python -m dcsl_jax paper baselines --out /tmp/bq --quick        # every row, tiny (minutes)

Rows: DCSL-SAC, DCSL-CEM, SPiRL-SAC, SkiMo-SAC, SkiMo-CEM, BC, DCSL w/o relabel, each
with its references on the same fixed evaluation episodes (skills drawn from the prior,
uniform random skills). One extraction per (task, method), shared by its agents, into
<out>/<task>-<method>-extract; then <out>/<task>-<method>-<agent>/ with `--seeds` downstream
seeds in one vmapped program (the convention of dcsl_jax/paper/sweep.py). A
finished run is skipped, an unfinished one resumed. Writes <out>/baselines_table.json and
<out>/baselines_table.md (success, timesteps to complete, references, extraction speed)
and the figures of `figures` (learning curves per task, relabeled lengths).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dcsl_jax.xla_flags import cpu_workaround

cpu_workaround()

# (label, method, agent): the paper's rows that our package holds
ROWS = (("DCSL-SAC", "dcsl", "sac"), ("DCSL-CEM", "dcsl", "cem"),
        ("SPiRL-SAC", "spirl", "sac"), ("SkiMo-SAC", "skimo", "sac"),
        ("SkiMo-CEM", "skimo", "cem"), ("BC", "bc", "sac"),
        ("DCSL w/o relabel", "dcsl-norelabel", "sac"))

# The shared budget. Extraction: 3000 steps at 64-wide nets, relabeled every 1000 steps;
# 128 skill windows per step (SkiMo: rows of 10 skills, so 13 rows; BC: windows of 2
# pairs, so 64 windows = 128 pairs). Downstream: 1024 episodes at the default 22 updates
# per episode (the UTD that learns on every seed in docs/results.md "Downstream protocol";
# 4 learned on too few seeds to rank anything), with a 128-wide critic (at the default 256
# the protocol study's 22-update row took 66 min of the shared 2 cores, these take 8-10:
# the table would not fit the machine's two hours).
EXTRACT = {"train.steps": 3000, "relabel.relabel_every": 1000, "model.hidden": 64, "model.rep_hidden": 32, "model.state_latent": 32}
BATCH = {"skimo": 13, "bc": 64}         # others: 128
DOWNSTREAM = {"episodes": 1024, "updates_per_episode": 22, "sac.critic_hidden": 128}
CEM = {"cem.num_samples": 64, "cem.num_policy": 8, "cem.num_elites": 8, "cem.iterations": 3,
       "cem.horizon": 3, "model.horizon": 3}   # SkiMo's planner at CPU size (README)

# --quick: every row in a few minutes (plain-MuJoCo envs, tiny nets and budgets)
QUICK_EXTRACT = {"train.steps": 20, "relabel.relabel_every": 10, "train.scan_steps": 10, "train.checkpoint_every": 10, "model.hidden": 16, "model.rep_hidden": 8, "model.state_latent": 8, "data.generator_episodes": 12}
QUICK_BATCH = {"skimo": 2, "bc": 8}     # others: 16
QUICK_DOWNSTREAM = {"episodes": 4, "num_envs": 2, "eval_every": 2, "eval_episodes": 2,
                    "episode_length": 40, "updates_per_episode": 1, "buffer_capacity": 256,
                    "sac.batch_size": 8, "sac.critic_hidden": 16, "cem.num_samples": 8,
                    "cem.num_policy": 2, "cem.num_elites": 2, "cem.iterations": 1,
                    "cem.horizon": 2, "cem.warmup_episodes": 0, "model.horizon": 2,
                    "model.batch_size": 4, "model.heads_hidden": 8, "model.heads_layers": 2}


def extraction_config(task: str, method: str, quick: bool):
    from dcsl_jax.presets import get_config
    base, batch = (QUICK_EXTRACT, QUICK_BATCH.get(method, 16)) if quick else \
        (EXTRACT, BATCH.get(method, 128))
    return get_config(task, method=method, **base, train=dict(batch_size=batch))


def downstream_settings(method: str, agent: str, seeds: int, quick: bool, backend,
                        cem_episodes=None) -> dict:
    """The downstream budget of a row; BC's method row fixes its own (evaluation only).
    `cem_episodes`: a shorter budget for the CEM rows (planning per skill is the CPU's
    slow part), evaluated every quarter of it; the table's episodes column shows it."""
    from dcsl_jax.extraction.methods import get_method
    out = {"seeds": seeds, "agent": agent, **(QUICK_DOWNSTREAM if quick else DOWNSTREAM)}
    if agent == "cem" and not quick:
        out.update(CEM)
        if cem_episodes:
            out.update(episodes=cem_episodes, eval_every=cem_episodes // 4)
    if backend:
        out["backend"] = backend
    return {**out, **get_method(method).downstream}


def run_wall_s(run: Path):
    """The run's own wall time: the last `wall_s` of its metrics.csv (counted from the
    run's last start, so a resumed run reports its resumed part), so a row skipped here
    as finished still reports what it cost."""
    import csv
    with (run / "metrics.csv").open() as f:
        rows = [r for r in csv.DictReader(f) if r.get("wall_s")]
    return float(rows[-1]["wall_s"]) if rows else None


def run_rows(args) -> list[dict]:
    from dcsl_jax.agents.stage import downstream, format_summary
    from dcsl_jax.agents.config import downstream_config
    from dcsl_jax.extraction.stage import extract
    results = []
    for task in args.tasks.split(","):
        extractions = {}
        for label, method, agent in ROWS + tuple((m, m, "sac") for m in args.methods):
            run = args.out / f"{task}-{method}-{agent}"
            if args.rows and label not in args.rows and not (run / "summary.json").exists():
                continue                    # not asked for and not run before
            ex_dir = args.out / f"{task}-{method}-extract"
            if method not in extractions:
                cfg = extraction_config(task, method, args.quick)
                if not (ex_dir / "summary.json").exists():
                    extract(cfg, ex_dir, data_dir=args.data_dir, progress=not args.no_progress,
                            resume=(ex_dir / "config.json").exists())
                summary = json.loads((ex_dir / "summary.json").read_text())
                extractions[method] = {"steps_per_s": summary["steps_per_s"],
                                       "lengths": summary["lengths"],
                                       "wall_s": run_wall_s(ex_dir)}
            dcfg = downstream_config(task, downstream_settings(method, agent, args.seeds,
                                                               args.quick, args.backend,
                                                               args.cem_episodes))
            if not (run / "summary.json").exists():
                _, summary = downstream(dcfg, run, extract_run=ex_dir, progress=not args.no_progress,
                                        resume=(run / "config.json").exists())
                print(format_summary(summary), flush=True)
            summary = json.loads((run / "summary.json").read_text())
            results.append({"task": task, "row": label, "method": method, "agent": agent,
                            "seeds": summary["seeds"], "episodes": summary["episodes"],
                            "final": summary["final"], "references": summary["references"],
                            "extraction": extractions[method], "device": summary["device"],
                            "downstream_wall_s": run_wall_s(run), "run_dir": str(run),
                            # the run's own block (runner.py); None: a run from before it
                            "provenance": summary.get("provenance")})
    return results


def figures(results: list[dict], out: Path) -> list[Path]:
    """<out>/<task>-curves.png (the paper's Fig. 4: every row's eval success over episodes,
    mean ± sample std over seeds, the best of the rows' prior-drawn / random references dashed;
    BC has no skills and is left out of that level) and <out>/lengths.png (Fig. 7: the
    relabeled lengths of each task's DCSL extraction, as violins; every start of the
    dataset, the ~1 % too close to an episode's end to be sampled included)."""
    import csv

    import numpy as np

    from dcsl_jax.paper.results import plot_curves, plot_violins
    paths, tasks = [], list(dict.fromkeys(r["task"] for r in results))
    for task in tasks:
        rows = [r for r in results if r["task"] == task]
        lines = []
        for r in rows:
            with (Path(r["run_dir"]) / "metrics.csv").open() as f:
                lines.append((r["row"], list(csv.DictReader(f))))
        level = max((r["references"][k]["success"] for r in rows if r["method"] != "bc"
                     for k in ("prior", "random")), default=0.0)
        paths.append(out / f"{task}-curves.png")
        plot_curves(lines, [("best reference (prior-drawn / random skills)", level)],
                    paths[-1], f"{task}: {rows[0]['seeds']} seeds per row (generated data)")
    lengths = {t: np.load(out / f"{t}-dcsl-extract" / "skill_lengths.npy") for t in tasks
               if (out / f"{t}-dcsl-extract" / "skill_lengths.npy").exists()}
    if lengths:
        paths.append(out / "lengths.png")
        plot_violins(lengths, paths[-1], "DCSL's relabeled lengths (generated data)")
    return paths


def markdown(results: list[dict]) -> str:
    from dcsl_jax.stats import seed_spread

    def pm(d, scale=1.0):          # the sample std and bootstrap CI, from the seeds' values
        d = seed_spread(d)
        ci = " (95 % CI {:.1f}–{:.1f})".format(*(v * scale for v in d["ci95"])) \
            if "ci95" in d else ""
        return f"{d['mean'] * scale:.1f} ± {d['std'] * scale:.1f}{ci}"
    seeds = lambda d, scale=1.0: ", ".join(f"{v * scale:.0f}" for v in d["per_seed"])
    wall = lambda s: "—" if s is None else f"{s / 60:.1f}"
    lines = ["| task | method | seeds | episodes | success % | per-seed success % | timesteps | "
             "per-seed timesteps | prior-drawn success % / timesteps | random success % / "
             "timesteps | extraction steps/s | skill length H mean | wall min (extract / "
             "downstream) |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        ref, ex, f = r["references"], r["extraction"], r["final"]
        refs = [f"{100 * ref[k]['success']:.1f} / {ref[k]['timesteps']:.0f}"
                for k in ("prior", "random")]
        lines.append(f"| {r['task']} | {r['row']} | {r['seeds']} | {r['episodes']} | "
                     f"{pm(f['success'], 100)} | {seeds(f['success'], 100)} | "
                     f"{pm(f['timesteps'])} | {seeds(f['timesteps'])} | "
                     f"{refs[0]} | {refs[1]} | {ex['steps_per_s']:.0f} | "
                     f"{ex['lengths']['H_mean']:.1f} | {wall(ex.get('wall_s'))} / "
                     f"{wall(r.get('downstream_wall_s'))} |")
    lines += ["", "± is the sample standard deviation over seeds (ddof 1), the 95 % CI a "
              "percentile bootstrap of the mean over seeds (10,000 resamples, fixed seed).",
              "", "BC ignores the skill, so its references are BC itself; its row's episodes "
              "are one chunk without updates before the evaluation (extraction/methods.py). "
              f"Device: {results[0]['device'] if results else '-'}."]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m dcsl_jax paper baselines",
                                description=__doc__.splitlines()[0])
    p.add_argument("--tasks", default="pointmaze-medium,pointmaze-large")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--out", type=Path, default=Path("runs/baselines"))
    p.add_argument("--data-dir", type=Path, help="cache of the generated datasets")
    p.add_argument("--backend", choices=("mjx", "mujoco"),
                   help="downstream envs (default mjx; --quick: mujoco)")
    p.add_argument("--quick", action="store_true",
                   help="every row at tiny sizes, pointmaze-medium, 2 seeds (a smoke run)")
    p.add_argument("--rows", type=lambda s: s.split(","), default=None,
                   help='run only these rows (labels, e.g. "SPiRL-SAC,BC"); rows run before '
                        "stay in the table")
    p.add_argument("--methods", type=lambda s: s.split(","), default=[],
                   help="also these methods of the method table (extraction/methods.py, "
                        'e.g. "dcsl-eps-5,dcsl-k10"), with SAC, labelled by their name')
    p.add_argument("--cem-episodes", type=int, default=None,
                   help="episodes of the CEM rows (default: the shared budget)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.quick:
        args.tasks, args.seeds = "pointmaze-medium", min(args.seeds, 2)
        args.backend = args.backend or "mujoco"
    args.out.mkdir(parents=True, exist_ok=True)
    results = run_rows(args)
    (args.out / "baselines_table.json").write_text(json.dumps(results, indent=2))
    (args.out / "baselines_table.md").write_text(markdown(results) + "\n")
    print(markdown(results))
    print("figures:", *map(str, figures(results, args.out)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
