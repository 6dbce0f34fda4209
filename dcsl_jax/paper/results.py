"""Redraw docs/results.md's tables and figures from the run directories of
dcsl_jax/paper/sweep.py (their summary.json and metrics.csv).

    python -m dcsl_jax paper results runs/results [--docs docs]

Writes <docs>/results_tables.md (included by docs/results.md), one success-curve figure
per task under <docs>/figures/ (mean ± sample std over seeds, the references dashed) and
<docs>/bench_results/results_<date>.json with the device and date of every run.
"""
from __future__ import annotations

import argparse
import csv
import datetime
import json
import sys
from pathlib import Path

import numpy as np

from dcsl_jax.plots import scale_health_axis
from dcsl_jax.stats import sample_std, seed_spread


def load_runs(root: Path) -> list[dict]:
    runs = []
    for summary_file in sorted(root.glob("*/summary.json")):
        summary = json.loads(summary_file.read_text())
        with (summary_file.parent / "metrics.csv").open() as f:
            summary["rows"] = list(csv.DictReader(f))
        summary["dir"] = str(summary_file.parent)
        # sweep.py --variants names a run <task>-<agent>-<variant>
        prefix = f"{summary['task']}-{summary['agent']}"
        summary["variant"] = summary_file.parent.name[len(prefix) + 1:] \
            if summary_file.parent.name.startswith(prefix + "-") else ""
        extract_summary = summary_file.parent / "extract" / "summary.json"
        if extract_summary.exists():
            summary["extract_lengths"] = json.loads(extract_summary.read_text())["lengths"]
        runs.append(summary)
    return runs


def paper_ours_sac(task: str) -> tuple[str, str]:
    """The paper's Ours-SAC success and timesteps for a task (paper_numbers.TABLES)."""
    from dcsl_jax.paper.numbers import TABLES
    return tuple(t.paper.get(task, {}).get("DCSL-SAC", "—") for t in TABLES[:2])


def table(runs: list[dict]) -> str:
    """The runs' table: ± the sample std over seeds (from the per-seed values where the
    summary has them, stats.seed_spread)."""
    def pm(d, scale=1.0):
        d = seed_spread(d)
        return f"{d['mean'] * scale:.1f} ± {d['std'] * scale:.1f}"
    lines = ["| task | agent | variant | seeds | episodes | skill lengths H: mean (p5/p50/p95) | "
             "success (ours, generated data; ± the sample std over seeds) | "
             "timesteps | prior-drawn | random | paper success | paper timesteps | device |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        f, ref = r["final"], r["references"]
        paper = paper_ours_sac(r["task"])
        L = r.get("extract_lengths")
        lengths = (f"{L['H_mean']:.1f} ({L['H_p5']:.0f}/{L['H_p50']:.0f}/{L['H_p95']:.0f})"
                   if L else "—")
        lines.append(
            f"| {r['task']} | {r['agent']} | {r.get('variant') or 'preset'} | {r['seeds']} | "
            f"{r['episodes']} | {lengths} | "
            f"{pm(f['success'], 100)} % | {pm(f['timesteps'])} | "
            f"{100 * ref['prior']['success']:.1f} % / {ref['prior']['timesteps']:.0f} | "
            f"{100 * ref['random']['success']:.1f} % / {ref['random']['timesteps']:.0f} | "
            f"{paper[0]} | {paper[1]} | {r['device']} |")
    return "\n".join(lines)


def _value(v) -> float:
    """A metrics value as a float, nan where the row has none (missing or ""); 0 is 0."""
    return float("nan") if v in (None, "") else float(v)


def _largest(rows, key):
    """Per row, the largest |value| of `key`'s per-seed columns (`key/s<k>`), else of `key`;
    nan where the row has none of them."""
    cols = [k for k in rows[0] if k.startswith(f"{key}/s")] or [key]

    def largest(row):
        values = [abs(_value(row.get(c))) for c in cols]
        return max((v for v in values if not np.isnan(v)), default=float("nan"))
    return np.array([largest(r) for r in rows])


def seed_std(row: dict, key: str) -> float:
    """The sample std over seeds of `key` in one metrics row: from its per-seed columns
    `key/s<k>` where it has them (rows written before the sample std carry the population
    std in `key_std`), else `key_std`, else 0 (one seed)."""
    seeds = [row[k] for k in row if k.startswith(f"{key}/s") and row[k] not in (None, "")]
    return sample_std([float(v) for v in seeds]) if seeds else float(row.get(f"{key}_std") or 0.0)


def _q_key(rows) -> str | None:
    """The critic's scale the rows log: max |Q| per update where they have it, else the
    mean Q (older runs); None without either."""
    keys = set(rows[0]) if rows else set()
    return next((k for k in ("q_abs_max", "q") if k in keys or f"{k}/s0" in keys), None)


def evaluated(rows: list[dict]) -> list[dict]:
    """The rows that hold an evaluation: an `eval_success` value, 0 included (a CSV row
    without one has it missing or as the empty string)."""
    return [r for r in rows if r.get("eval_success") not in (None, "")]


def plot_curves(lines, references, path: Path, title: str,
                bound: float | None = None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Eval success against episodes: one line per (label, metrics.csv rows), mean ± std
    over seeds shaded; each (label, success) of `references` a dashed level. Where the
    rows carry the learner's health, two panels beside it: the largest seed's max |Q|
    (with the task's value `bound`) and the temperature alpha, each on a log axis where
    it spans more than a decade.
    Returns what the success panel drew: {label: (episodes, mean success)}."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    health = any(_q_key(rows) for _, rows in lines)
    fig, axes = plt.subplots(1, 3 if health else 1, figsize=(15 if health else 5.6, 3.6),
                             dpi=120, squeeze=False)
    ax = axes[0][0]
    drawn = {}
    for label, rows in lines:
        rows = evaluated(rows)
        x = np.array([float(r["episode"]) for r in rows])
        mean = np.array([float(r["eval_success"]) for r in rows])
        std = np.array([seed_std(r, "eval_success") for r in rows])
        ax.plot(x, mean, marker="o" if len(x) == 1 else None, label=label)
        drawn[label] = (x, mean)
        ax.fill_between(x, np.clip(mean - std, 0, 1), np.clip(mean + std, 0, 1), alpha=0.2)
        if health and _q_key(rows):
            q = _q_key(rows)
            axes[0][1].plot(x, _largest(rows, q),
                            label=label + ("" if q == "q_abs_max" else " (|mean Q|)"))
            axes[0][2].plot(x, _largest(rows, "alpha"), label=label)
    for (label, level), color in zip(references, ("k", "tab:gray")):
        ax.axhline(level, color=color, ls="--", lw=1, label=label)
    ax.set_xlabel("episodes")
    ax.set_ylabel("eval success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    if health:
        if bound is not None and np.isfinite(bound):
            axes[0][1].axhline(bound, color="tab:red", ls="--", lw=1, label="value bound")
        for a, name in ((axes[0][1], "max |Q|, largest seed"), (axes[0][2], "alpha, largest seed")):
            scale_health_axis(a)
            a.set_xlabel("episodes")
            a.set_title(name, fontsize=9)
        axes[0][1].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return drawn


def plot_violins(samples: dict, path: Path, title: str) -> None:
    """One violin (mean and extremes marked) per (name, 1-D array) of `samples`: the
    relabeled skill lengths of each task (the paper's Fig. 7)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(1.6 + 1.6 * len(samples), 3.4), dpi=120)
    ax.violinplot(list(samples.values()), showmeans=True, showextrema=True)
    ax.set_xticks(range(1, len(samples) + 1), list(samples))
    ax.set_ylabel("relabeled skill length H")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def figure(run: dict, path: Path) -> None:
    plot_curves([(f"{run['agent']} ({run['seeds']} seeds)", run["rows"])],
                [(f"{name} skills", ref["success"]) for name, ref in run["references"].items()],
                path, f"{run['task']} {run.get('variant') or ''} (generated data)")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m dcsl_jax paper results")
    p.add_argument("runs", type=Path)
    p.add_argument("--docs", type=Path, default=Path("docs"))
    args = p.parse_args(argv)
    runs = load_runs(args.runs)
    if not runs:
        print(f"{args.runs}: no finished runs (summary.json)", file=sys.stderr)
        return 2
    (args.docs / "figures").mkdir(parents=True, exist_ok=True)
    for run in runs:
        name = "-".join(filter(None, (run["task"], run["agent"], run.get("variant"))))
        figure(run, args.docs / "figures" / f"{name}-success.png")
    (args.docs / "results_tables.md").write_text(table(runs) + "\n")
    date = datetime.date.today().isoformat()
    out = args.docs / "bench_results" / f"results_{date}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps([{k: v for k, v in r.items() if k != "rows"} for r in runs],
                              indent=2))
    print(table(runs))
    print(f"-> {args.docs / 'results_tables.md'}, {out}, figures")
    return 0


if __name__ == "__main__":
    sys.exit(main())
