"""The paper's Tables 1-3 and Figs. 4 and 7 on our generated data, from the result files of
dcsl_jax/paper/row.py (one `<task>-<method>-<agent>.json` per method of a row).

    python -m dcsl_jax paper tables docs/bench_results/paper --out docs/paper_tables.md
    # figures: docs/figures/paper_*.png

Every cell the paper has gets a row: ours (mean ± sample std over seeds, a bootstrap 95 %
CI over seeds, per seed), the prior-drawn and random references of the same run, whether
it beats both, its budget, card and date, and the paper's number (D4RL data) for
orientation; a cell without its result file says "not run" with the GPU command that
makes it. Figures in --figures:
`paper_<task>-curves.png` (Fig. 4: every method found for the task) and
`paper_lengths.png` (Fig. 7: the relabeled lengths of DCSL's extraction per task, from its
last relabel's histogram), `paper_<task>-skill-usage.png` (Fig. 6: the skills seed 0's
policy picks along episodes, one panel per method; skill_usage.py).

A result file without a traceable provenance block (`provenance_problem`: none, or no
commit) is refused with one line naming it, except the cells from before the block that
ran the diverging learner: those are listed apart, under SUPERSEDED, not in the tables.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dcsl_jax.paper.baselines import ROWS  # (label -> method, agent: the one row table)
from dcsl_jax.paper.results import plot_curves, plot_violins
from dcsl_jax.paper.numbers import PICKPLACE, TABLES, Table
from dcsl_jax.paper.row import ROW_METHODS  # (a row's methods per agent)
from dcsl_jax.paper import skill_usage
from dcsl_jax.config import flat_fields
from dcsl_jax.agents.config import learner_label
from dcsl_jax.tasks import get_task
from dcsl_jax.stats import bootstrap_ci, seed_spread

METHOD_OF = {label: (method, agent) for label, method, agent in ROWS}


def command(task: str, label: str) -> str:
    """The device call (carry .whl) that makes this cell: its task's row on the GPU queue
    (tools/gpu/gpu_queue.sh; `make paper TASK=<task>` on a GPU of one's own)."""
    _, agent = METHOD_OF[label]
    return f'bash tools/gpu/gpu_queue.sh start "{task}:{",".join(ROW_METHODS[agent])}:{agent}"'


SUPERSEDED = "Superseded (no provenance, diverging learner)"
SUPERSEDED_PREFIX = "paper_superseded_"     # the superseded cells' figures


class Refused(ValueError):
    """A result file the tables will not show: one line naming the file and why."""


def provenance_problem(result: dict):
    """Why `result` cannot be traced to the code, machine and inputs that made it (its
    "provenance" block, dcsl_jax/provenance.py: absent, incomplete, or without a commit),
    or None when it can."""
    block = result.get("provenance")
    if not isinstance(block, dict):
        return "no provenance block (written before result files recorded one)"
    lacking = [k for k in ("code", "machine", "configs") if not block.get(k)]
    if lacking:
        return f"its provenance block lacks {', '.join(lacking)}"
    if not block["code"].get("commit"):
        return f"its provenance names no commit ({block['code'].get('reason', 'no reason')})"
    return None


def load_results(folder: Path) -> tuple[dict, dict]:
    """({(task, method, agent): row.py's result}, the same of the superseded cells:
    {key: (file name, result)}) of the result JSONs in folder. A result whose provenance
    has a problem (provenance_problem) and that ran the diverging learner is superseded
    (the cells from before both were recorded): shown apart, in the SUPERSEDED section,
    not in the tables. Any other result with a problem is Refused. Cells replaced by a
    later row sit in folder/superseded/ and are read with the same rule."""
    out, superseded = {}, {}
    for file in sorted(folder.glob("*.json")) + sorted(folder.glob("superseded/*.json")):
        r = json.loads(file.read_text())
        if not {"task", "method", "agent", "summary"} <= set(r):
            continue
        key, problem = (r["task"], r["method"], r["agent"]), provenance_problem(r)
        if problem is None:
            out[key] = r
        elif diverging_learner(r):
            superseded[key] = (file.name, r)
        else:
            raise Refused(f"{file}: {problem}; rerun its cell (paper_row.py records the "
                          "block): the tables show no result they cannot trace")
    return out, superseded


def measure(result: dict, metric: str):
    """(final {mean, std, ci95, per_seed}, {reference: value}, unit) of the table's metric:
    success in %, kitchen's subtasks completed of 4, or timesteps. std (sample) and ci95
    (bootstrap over seeds) come from the per-seed values, so results written before either
    read alike (stats.seed_spread)."""
    final, refs = result["summary"]["final"], result["summary"]["references"]
    if metric == "success" and "subtasks_completed" in final:
        f = seed_spread(final["subtasks_completed"])
        return f, {k: v["subtasks_completed"] for k, v in refs.items()}, f" of {f['of']}"
    if metric == "success":
        f = seed_spread({"mean": 100 * final["success"]["mean"],
                         "std": 100 * final["success"]["std"],
                         "per_seed": [100 * v for v in final["success"]["per_seed"]]})
        return f, {k: 100 * v["success"] for k, v in refs.items()}, " %"
    return seed_spread(final["timesteps"]), {k: v["timesteps"] for k, v in refs.items()}, ""


def diverging_learner(result: dict) -> bool:
    """A SAC cell run with SPiRL's unnormalised critic on a task whose table entry bounds
    it (`Task.downstream_sac` critic_norm "layer": Meta-World, where that critic runs past
    its value bound; docs/results.md, "The learner study")."""
    if result["agent"] != "sac":
        return False
    bounded = get_task(result["task"]).downstream_sac
    sac = result["downstream_config"].get("sac", {})
    return bounded.get("critic_norm") == "layer" and sac.get("critic_norm") != "layer"


def seed_mark(summary: dict, k: int) -> str:
    """"†": seed k went non-finite and halted (counted as a failure); "*": it broke the
    health rule at some evaluation (agents/health.py); both can apply."""
    flagged = {int(s) for s in summary.get("flagged", {})}
    per_seed = summary.get("health", {}).get("per_seed", [])
    unhealthy = k < len(per_seed) and not per_seed[k]["healthy"]
    return ("†" if k in flagged else "") + ("*" if unhealthy else "")


def cell_row(table: Table, task: str, label: str, results: dict) -> str:
    paper = table.paper.get(task, {}).get(label, "—")
    r = results.get((task, *METHOD_OF[label]))
    if r is None or not r.get("summary"):
        why = "not run" if r is None else "cut at its deadline (its curves are in the JSON)"
        return (f"| {task} | {label} | {why} | | | | | `{command(task, label)}` (carry .whl) "
                f"| | {paper} |")
    f, refs, unit = measure(r, table.metric)
    ex, dcfg = flat_fields(r["extract_config"]), r["downstream_config"]   # nested or flat
    budget = (f"{ex['steps']:,} extraction steps; {r['summary']['episodes']:,} episodes × "
              f"{dcfg['seeds']} seeds, {dcfg['num_envs']} envs; {learner_label(dcfg)}"
              + ("" if r["complete"] else " (cut at its deadline)"))
    seeds = ", ".join(f"{v:.1f}{seed_mark(r['summary'], k)}"
                      for k, v in enumerate(f["per_seed"]))
    old = " ‡" if diverging_learner(r) else ""
    ci = " (95 % CI {:.1f}–{:.1f})".format(*f["ci95"]) if "ci95" in f else ""
    return (f"| {task} | {label} | {f['mean']:.1f} ± {f['std']:.1f}{unit}{ci}{old} | {seeds} | "
            f"{refs['prior']:.1f}{unit} | {refs['random']:.1f}{unit} | "
            f"{r['summary'].get('beats_references')} | {budget} | "
            f"{r.get('device_kind') or r['device']}, {r['date']} | {paper} |")


def markdown(results: dict, source: Path, superseded: dict | None = None) -> str:
    head = ("| task | method | ours (generated data) | per seed | prior-drawn | random | "
            "beats both | budget | card, date | paper (D4RL data) |")
    parts = ["# The paper's Tables 1–3 on our generated data\n\n"
             f"Written by `dcsl_jax/paper/tables.py` from `{source}/` (do not edit by "
             "hand). Ours: mean ± std over seeds of the last evaluation on the "
             "fixed episodes, on our generated datasets (not D4RL); ± is the sample standard "
             "deviation over seeds (ddof 1), the 95 % CI a percentile bootstrap of the mean "
             "over seeds (10,000 resamples of the per-seed values, fixed seed; with few seeds "
             "it is narrow, never reaching past the seeds' extremes). The paper's numbers are "
             "D4RL's, for orientation only. Success in %, kitchen's as subtasks completed of "
             "4; timesteps to complete count a failure as the episode cap. Per seed, † marks a "
             "seed that went non-finite and halted (counted as a failure), * one that broke "
             "the learner-health rule (`dcsl_jax/agents/health.py`) at some evaluation. ‡ "
             "marks a run of the diverging learner: SPiRL's unnormalised critic on a task whose "
             "entry in the task table now bounds it (docs/results.md, \"The learner study\")."]
    for table in TABLES:
        lines = [f"### {table.title}", "", head, "|" + "---|" * 10]
        lines += [cell_row(table, task, label, results)
                  for task in table.tasks for label in table.rows]
        parts.append("\n".join(lines))
    parts.append(comparisons_markdown(results))
    if superseded:
        parts.append(superseded_markdown(superseded, head))
    parts.append(usage_markdown(results))
    return "\n\n".join(parts)


COMPARISONS = (("DCSL-SAC", "SPiRL-SAC"), ("DCSL-SAC", "DCSL w/o relabel"))


def _paper_value(text: str):
    """The leading number of a paper cell ("64.4 ± 16.3", "94.7 %"), None for "—"."""
    head = text.split()[0] if text else "—"
    try:
        return float(head)
    except ValueError:
        return None


def comparison(table: Table, task: str, ours: str, other: str, results: dict):
    """The paper's comparison `ours` − `other` on `task` in `table`'s metric, as per-seed
    differences (seed k of one method against seed k of the other; both evaluated on the
    same fixed episodes, their training seeds independent) with a 95 % bootstrap CI of
    their mean: {paper, diffs, mean, ci95, better, stands}, or None where either cell is
    missing. `better`: the sign a better `ours` has (timesteps: lower). A claim stands
    only where the CI excludes 0."""
    a, b = (results.get((task, *METHOD_OF[label])) for label in (ours, other))
    if a is None or b is None or not a.get("summary") or not b.get("summary"):
        return None
    fa, fb = measure(a, table.metric)[0], measure(b, table.metric)[0]
    diffs = [x - y for x, y in zip(fa["per_seed"], fb["per_seed"])]
    lo, hi = bootstrap_ci(diffs)
    pa, pb = (_paper_value(table.paper.get(task, {}).get(label, "—")) for label in (ours, other))
    return {"paper": None if pa is None or pb is None else pa - pb, "diffs": diffs,
            "mean": sum(diffs) / len(diffs), "ci95": [lo, hi],
            "better": -1 if table.metric == "timesteps" else 1, "stands": lo > 0 or hi < 0}


def comparisons_markdown(results: dict) -> str:
    """The paper's comparisons (COMPARISONS) on every task where both cells ran."""
    lines = ["### The paper's comparisons", "",
             "Ours − theirs per seed, with a 95 % bootstrap CI of the mean difference; a "
             "claim stands only where the CI excludes 0. For timesteps a better DCSL is "
             "negative, for success positive.", "",
             "| task | metric | comparison | paper (D4RL data) | ours per seed | ours: mean "
             "(95 % CI) | claim |", "|---|---|---|---|---|---|---|"]
    found = {}      # a task in two tables (pick-place: Tables 2 and 3) compared once
    for table in TABLES:
        for task in table.tasks:
            for ours, other in COMPARISONS:
                c = comparison(table, task, ours, other, results)
                key = (task, table.metric, ours, other)
                if c is not None and (key not in found or found[key]["paper"] is None):
                    found[key] = c
    for (task, metric, ours, other), c in found.items():
        paper = "—" if c["paper"] is None else f"{c['paper']:+.1f}"
        claim = ("not supported (the CI holds 0)" if not c["stands"] else
                 "DCSL better" if c["mean"] * c["better"] > 0 else "DCSL worse")
        lines.append(
            f"| {task} | {metric} | {ours} − {other} | {paper} | "
            f"{', '.join(f'{d:+.1f}' for d in c['diffs'])} | {c['mean']:+.1f} "
            f"({c['ci95'][0]:+.1f} to {c['ci95'][1]:+.1f}) | {claim} |")
    return "\n".join(lines)


def superseded_markdown(superseded: dict, head: str) -> str:
    """The SUPERSEDED section: each such file with why, then its cells as the tables
    would show them (cell_row), under the tables' `head`."""
    cells = {key: r for key, (_, r) in superseded.items()}
    lines = [f"### {SUPERSEDED}", "",
             "Cells run before result files recorded their provenance (the commit, the "
             "card, the configs and the inputs' fingerprints: `dcsl_jax/provenance.py`) and "
             "by the diverging learner (‡). No number of theirs can be traced to the code "
             "that made it, so they are kept here only, not in the tables above, where "
             "their cells read \"not run\". Their figures: "
             f"`figures/{SUPERSEDED_PREFIX}<task>-curves.png` (with max |Q| and alpha), "
             f"`{SUPERSEDED_PREFIX}lengths.png`, `{SUPERSEDED_PREFIX}<task>-skill-usage.png`.",
             ""]
    lines += [f"- `{name}`: {provenance_problem(r)}" for name, r in superseded.values()]
    for table in TABLES:
        rows = [cell_row(table, task, label, cells) for task in table.tasks
                for label in table.rows if (task, *METHOD_OF[label]) in cells]
        if rows:
            lines += ["", f"{table.title}:", "", head, "|" + "---|" * (head.count("|") - 1),
                      *rows]
    return "\n".join(lines)


# Fig. 6's panels (the paper: SPiRL and DCSL on pick-place), in this order
USAGE_ROWS = ("SPiRL-SAC", "SkiMo-SAC", "DCSL-SAC")


def usage_panels(results: dict, task: str) -> list:
    """[(label, skill_usage record)] of the task's results that have one."""
    return [(label, r["skill_usage"]) for label in USAGE_ROWS
            if (r := results.get((task, *METHOD_OF[label]))) and r.get("skill_usage")]


def usage_markdown(results: dict) -> str:
    """Fig. 6 as numbers: per pick-place task and method, the consistency of the chosen
    skills across episodes at the same high-level step, or the command that records it."""
    lines = ["### Fig. 6: skills the policy picks along pick-place episodes", "",
             "Seed 0's greedy policy, each skill held 10 low-level steps (as the paper); "
             "consistency (skill_usage.py): the std across episodes of the chosen skill's "
             "PC 1 at the same high-level step over its std overall (0: every episode picks "
             "alike; about 1: the step says nothing). Figures: "
             "`figures/paper_<task>-skill-usage.png`.", "",
             "| task | method | consistency | PC 1 variance | episodes succeeded |",
             "|---|---|---|---|---|"]
    for task in PICKPLACE:
        have = dict(usage_panels(results, task))
        for label in USAGE_ROWS:
            usage = have.get(label)
            if usage is None:
                lines.append(f"| {task} | {label} | not run: `{command(task, label)}` "
                             "(carry .whl) | | |")
                continue
            pcs, explained = skill_usage.project(usage["z"])
            lines.append(f"| {task} | {label} | {skill_usage.consistency(pcs):.2f} | "
                         f"{100 * explained:.0f} % | {int(sum(usage['success']))} of "
                         f"{len(usage['success'])} |")
    return "\n".join(lines)


def figures(results: dict, out: Path, prefix: str = "paper_", note: str = "") -> list[Path]:
    """`<prefix><task>-curves.png` per task with results (every method's eval success, the best
    of their references dashed; BC left out; max |Q| and alpha beside), `<prefix>lengths.png`
    (DCSL's relabeled lengths per task, from the histogram of the extraction's last
    relabel) and `<prefix><task>-skill-usage.png`, into `out`; `note` ends every title (the
    superseded cells' figures say so)."""
    import numpy as np
    label_of = {ma: label for label, ma in METHOD_OF.items()}
    paths = []
    for task in dict.fromkeys(t for t, _, _ in results):
        found = [(label_of.get((m, a), f"{m}-{a}"), r) for (t, m, a), r in results.items()
                 if t == task and r.get("summary") and m != "bc"]
        if not found:
            continue
        level = max(v["success"] for _, r in found
                    for v in r["summary"]["references"].values())
        bound = next((r["summary"]["health"]["bound"] for _, r in found
                      if "health" in r["summary"]), None)
        paths.append(out / f"{prefix}{task}-curves.png")
        plot_curves([(label, r["curves"]) for label, r in found],
                    [("best reference (prior-drawn / random skills)", level)], paths[-1],
                    f"{task} (generated data{note})", bound)
    lengths = {}
    for (task, method, _), r in results.items():
        relabel = r["extraction"].get("last_relabel")
        if method == "dcsl" and relabel and task not in lengths:
            lengths[task] = np.repeat(relabel["hist"]["H"], relabel["hist"]["count"])
    if lengths:
        paths.append(out / f"{prefix}lengths.png")
        plot_violins(lengths, paths[-1], f"DCSL's relabeled lengths (generated data{note})")
    for task in dict.fromkeys(t for t, _, _ in results):
        panels = usage_panels(results, task)
        if panels:
            paths.append(out / f"{prefix}{task}-skill-usage.png")
            skill_usage.draw(panels, paths[-1], f"{task}, skills chosen (generated data{note})")
    return paths


def rows() -> list[str]:
    """`task:agent` of every row the tables hold (what `make paper TASK=all` runs), in the
    tables' order."""
    return list(dict.fromkeys(f"{task}:{METHOD_OF[label][1]}" for table in TABLES
                              for task in table.tasks for label in table.rows))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m dcsl_jax paper tables",
                                description=__doc__.splitlines()[0])
    p.add_argument("results", type=Path, nargs="?", help="folder of `paper row` result JSONs")
    p.add_argument("--out", type=Path, help="the tables' markdown file")
    p.add_argument("--figures", type=Path, default=None,
                   help="folder of the figures (default: figures/ beside --out)")
    p.add_argument("--rows", action="store_true",
                   help="print the tables' rows as task:agent, one per line, and stop")
    args = p.parse_args(argv)
    if args.rows:
        print("\n".join(rows()))
        return 0
    if args.results is None or args.out is None:
        p.error("give the results folder and --out")
    if not args.results.is_dir():
        print(f"error: {args.results}: not a folder of `paper row` results", file=sys.stderr)
        return 2
    try:
        results, superseded = load_results(args.results)
    except Refused as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    args.out.parent.mkdir(parents=True, exist_ok=True)
    text = markdown(results, args.results, superseded)
    args.out.write_text(text + "\n")
    print(text)
    where = args.figures or args.out.parent / "figures"
    print("figures:", *map(str, figures(results, where)))
    old = {key: r for key, (_, r) in superseded.items()}
    print("superseded figures:", *map(str, figures(old, where, SUPERSEDED_PREFIX,
                                                    "; superseded: diverging learner")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
