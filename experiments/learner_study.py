"""The learner study: which difference makes skill-level SAC diverge in the GPU rows, and
which bounded learner learns. Its design and rule are in docs/results.md ("The learner
study"), written before it ran.

Every arm trains the committed pick-place RP DCSL skills (3 seeds, 2,400 episodes by
default) and is evaluated on SELECTION episodes (`eval_seed` = SELECT_SEED, the config's
`select_seed`, never the reported `eval_seed`), so that the choice made here does not
touch the episodes a row reports.

    python experiments/learner_study.py run --skills DIR --out OUT [--arms a,b] [--parallel 4]
    python experiments/learner_study.py select --out OUT      # the rule -> OUT/study.json
    python experiments/learner_study.py select --out OUT --at 800 --skills DIR
                                       # cut arms, judged on their rows up to episode 800

`run` runs each arm as `python -m dcsl_jax downstream` in OUT/<arm>/ (arms side by side
with --parallel; an arm with a summary.json is skipped, a cut one resumed). `select`
reads every finished arm and applies RULE: it writes OUT/study.json (per arm and seed:
final and best success, unlearning, health) and OUT/study.md (the table), and prints the
winner's settings as `--set` arguments.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dcsl_jax.agents.config import DownstreamConfig  # noqa: E402

SELECT_SEED = DownstreamConfig().select_seed   # the selection episodes; rows report eval_seed
TASK = "pickplace-rp"

# arm -> (the question it answers, its downstream settings). Order = preference on a tie
# (cheaper and fewer switches first).
ARMS = {
    "stream256": ("the GPU rows' regime, today's learner",
                  {"collect": "stream", "num_envs": 256}),
    "sync16": ("the CPU regime that learns, today's learner",
               {"collect": "sync", "num_envs": 16}),
    "stream16": ("streaming itself, at the CPU's 16 envs",
                 {"collect": "stream", "num_envs": 16}),
    "sync200": ("many envs without streaming",
                {"collect": "sync", "num_envs": 200}),
    "stream256-ln": ("LayerNorm critics (RLPD)",
                     {"collect": "stream", "num_envs": 256, "sac.critic_norm": "layer"}),
    "stream256-clip": ("the target clipped to the task's value bound",
                       {"collect": "stream", "num_envs": 256, "sac.clip_q_target": True}),
    "stream256-ln-clip": ("both",
                          {"collect": "stream", "num_envs": 256, "sac.critic_norm": "layer",
                           "sac.clip_q_target": True}),
    "stream256-ln-clip-b2048": ("both, and the batch scaled with the envs (16 x 128)",
                                {"collect": "stream", "num_envs": 256,
                                 "sac.critic_norm": "layer", "sac.clip_q_target": True,
                                 "sac.batch_size": 2048}),
    "sync16-ln-clip": ("both, in the CPU regime",
                       {"collect": "sync", "num_envs": 16, "sac.critic_norm": "layer",
                        "sac.clip_q_target": True}),
}

RULE = ("an arm is eligible when every seed is healthy at every evaluation (agents/health.py "
        "HealthRule) and no seed unlearns (its final success within 2 standard errors of "
        "its own best evaluation, SE = sqrt(max(p (1 - p), 1 / n) / n) at the best p over "
        "n episodes); the winner is the eligible arm with the highest mean final success "
        "on the selection episodes; an arm within 1 pooled standard error of a higher one "
        "that comes earlier in ARMS (cheaper, fewer switches) wins the tie")


def arm_command(name: str, skills: Path, out: Path, seeds: int, episodes: int,
                backend: str | None) -> list[str]:
    sets = {"eval_seed": SELECT_SEED, **ARMS[name][1]}
    cmd = [sys.executable, "-m", "dcsl_jax", "downstream", "--env", TASK, "--extract-run",
           str(skills), "--seeds", str(seeds), "--episodes", str(episodes),
           "--run", str(out / name), "--no-progress"]
    if backend:
        cmd += ["--backend", backend]
    for k, v in sets.items():
        cmd += ["--set", f"{k}={v}"]
    if (out / name / "config.json").exists():
        cmd.append("--resume")
    return cmd


def run(args) -> int:
    names = args.arms.split(",") if args.arms else list(ARMS)
    unknown = [n for n in names if n not in ARMS]
    if unknown:
        raise SystemExit(f"error: unknown arms {unknown}; known: {', '.join(ARMS)}")
    args.out.mkdir(parents=True, exist_ok=True)

    def one(name):
        if (args.out / name / "summary.json").exists():
            return name, 0
        cmd = arm_command(name, args.skills, args.out, args.seeds, args.episodes, args.backend)
        with open(args.out / f"{name}.log", "a") as log:
            log.write(" ".join(cmd) + "\n")
            log.flush()
            return name, subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT)
    with ThreadPoolExecutor(args.parallel) as pool:
        for name, rc in pool.map(one, names):
            print(f"{name}: exit {rc}", flush=True)
    return 0


def read_rows(path: Path) -> list[dict]:
    with path.open() as f:
        return [{k: float(v) for k, v in r.items() if v != ""} for r in csv.DictReader(f)]


def se(p: float, n: int) -> float:
    return math.sqrt(max(p * (1.0 - p), 1.0 / n) / n)


def arm_bound(folder: Path, skills: Path) -> tuple[float, float]:
    """(|Q| bound, r_max) of an arm: its SAC's value bound on its task for the skills'
    longest skill (agents/stage.value_bound), as its summary.json's health records it."""
    from dcsl_jax.agents import health
    from dcsl_jax.agents.stage import value_bound
    from dcsl_jax.extraction.skillset import SkillSet
    from dcsl_jax.tasks import get_task
    dcfg = DownstreamConfig.from_json((folder / "config.json").read_text())
    return (health.health_bound(value_bound(dcfg, SkillSet.load(skills))),
            get_task(dcfg.task).reward_range[1])


def arm_result(folder: Path, at: int | None = None, skills: Path | None = None) -> dict:
    """One arm's record from its summary.json, or -- `at` an episode count -- from its
    metrics.csv rows up to `at` (a cut arm: health by the same rule, over the skills'
    value bound; no references, which only a finished run computes)."""
    rows = read_rows(folder / "metrics.csv")
    if at is None:
        summary = json.loads((folder / "summary.json").read_text())
        seeds, n, refs = summary["seeds"], summary["eval_episodes"], summary["references"]
        health_per_seed = summary["health"]["per_seed"]
    else:
        from dcsl_jax.agents import health
        rows = [r for r in rows if r["episode"] <= at]
        if not rows or rows[-1]["episode"] < at:
            raise ValueError(f"{folder.name} has not reached episode {at}")
        dcfg = DownstreamConfig.from_json((folder / "config.json").read_text())
        seeds, n, refs = dcfg.seeds, dcfg.num_eval, {}
        bound, r_max = arm_bound(folder, skills)
        health_per_seed = health.run_health(rows, seeds, bound, r_max)["per_seed"]
    key = lambda k: f"eval_success/s{k}" if seeds > 1 else "eval_success"
    per_seed = []
    for k in range(seeds):
        curve = [r[key(k)] for r in rows]
        best, final = max(curve), curve[-1]
        health_k = health_per_seed[k]
        per_seed.append({"final": final, "best": best, "curve": curve,
                         "unlearned": final < best - 2.0 * se(best, n),
                         "healthy": health_k["healthy"],
                         "first_unhealthy": health_k["first_unhealthy"],
                         "q_abs_max": max(r.get(f"q_abs_max/s{k}", float("nan"))
                                          for r in rows)})
    finals = [s["final"] for s in per_seed]
    mean = sum(finals) / len(finals)
    sd = math.sqrt(sum((f - mean) ** 2 for f in finals) / (len(finals) - 1)) \
        if len(finals) > 1 else 0.0
    return {"per_seed": per_seed, "mean_final": mean, "sd_final": sd,
            "sem_final": sd / math.sqrt(len(finals)),
            "episodes": int(rows[-1]["episode"]), "eval_episodes": n,
            "references": {r: v["success"] for r, v in refs.items()},
            "eligible": all(s["healthy"] and not s["unlearned"] for s in per_seed)}


def choose(results: dict) -> str | None:
    """RULE over {arm: arm_result} (in ARMS order)."""
    eligible = [a for a in ARMS if a in results and results[a]["eligible"]]
    if not eligible:
        return None
    top = max(eligible, key=lambda a: results[a]["mean_final"])
    for a in eligible:               # the first (cheapest) within a pooled SE of the top
        pooled = math.hypot(results[a]["sem_final"], results[top]["sem_final"])
        if results[top]["mean_final"] - results[a]["mean_final"] <= pooled:
            return a
    return top


def first_unhealthy(seed: dict) -> str:
    bad = seed["first_unhealthy"]
    return "–" if bad is None else str(bad["episode"])


def reached(folder: Path, at: int) -> bool:
    return (folder / "metrics.csv").exists() and any(
        r["episode"] >= at for r in read_rows(folder / "metrics.csv"))


def select(args) -> int:
    if args.at is None:
        results = {a: arm_result(args.out / a) for a in ARMS
                   if (args.out / a / "summary.json").exists()}
    else:
        if args.skills is None:
            raise SystemExit("error: select --at needs --skills (the value bound)")
        results = {a: arm_result(args.out / a, args.at, args.skills) for a in ARMS
                   if reached(args.out / a, args.at)}
    from dcsl_jax.provenance import provenance
    winner = choose(results)
    configs = {a: json.loads((args.out / a / "config.json").read_text()) for a in results}
    record = {"task": TASK, "select_seed": SELECT_SEED, "rule": RULE, "at_episode": args.at,
              "picked_on_reported_episodes": any(
                  c["eval_seed"] == DownstreamConfig().eval_seed for c in configs.values()),
              "provenance": provenance({"downstream": configs}),
              "arms_short_of_it": [a for a in ARMS if a not in results],
              "arms": {a: {"question": ARMS[a][0], "settings": ARMS[a][1], **r}
                       for a, r in results.items()},
              "winner": winner, "winner_settings": ARMS[winner][1] if winner else None}
    name = "study" if args.at is None else f"study_at_{args.at}"
    (args.out / f"{name}.json").write_text(json.dumps(record, indent=2))
    lines = ["| arm | question | success per seed (final) | mean ± sd | best per seed | "
             "unlearned | healthy | first unhealthy (episode) | max \\|Q\\| |",
             "|---|---|---|---|---|---|---|---|---|"]
    for a, r in results.items():
        ps = r["per_seed"]
        pct = lambda xs: " / ".join(f"{100 * x:.0f}" for x in xs)
        lines.append(f"| {a} | {ARMS[a][0]} | {pct([s['final'] for s in ps])} % | "
                     f"{100 * r['mean_final']:.1f} ± {100 * r['sd_final']:.1f} % | "
                     f"{pct([s['best'] for s in ps])} % | "
                     f"{sum(s['unlearned'] for s in ps)}/{len(ps)} | "
                     f"{sum(s['healthy'] for s in ps)}/{len(ps)} | "
                     f"{' / '.join(first_unhealthy(s) for s in ps)} | "
                     f"{max(s['q_abs_max'] for s in ps):.3g} |")
    (args.out / f"{name}.md").write_text("\n".join(lines) + f"\n\nwinner: {winner}\n")
    print("\n".join(lines))
    print(f"winner: {winner}")
    if winner:
        print("settings: " + " ".join(f"--set {k}={v}" for k, v in ARMS[winner][1].items()))
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run")
    r.add_argument("--skills", type=Path, required=True, help="the DCSL skills folder")
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--arms", default=None)
    r.add_argument("--seeds", type=int, default=3)
    r.add_argument("--episodes", type=int, default=2400)
    r.add_argument("--backend", default=None, help="mjx (default) | mujoco")
    r.add_argument("--parallel", type=int, default=1)
    s = sub.add_parser("select")
    s.add_argument("--out", type=Path, required=True)
    s.add_argument("--at", type=int, default=None,
                   help="judge every arm that reached this episode on its rows up to it "
                        "(cut arms); default: the finished arms at their end")
    s.add_argument("--skills", type=Path, default=None,
                   help="the skills folder (for --at: the value bound)")
    args = p.parse_args(argv)
    return run(args) if args.command == "run" else select(args)


if __name__ == "__main__":
    sys.exit(main())
