"""How many seeds learn under each critic: the share of seeds whose final success beats
both references, each seed's first training chunk that reached the goal, and the
difference in share between two arms with a 95 % bootstrap CI and Fisher's exact p.
The question and its rule are in docs/results.md ("Does LayerNorm cost the sparse
mazes?"), written before the runs.

    python experiments/critic_seed_share.py --arm plain=RUN_A --arm ln-clip=RUN_B \\
        --out docs/bench_results/critic_seed_share_<task>_cpu_<date>.json

Each RUN is a finished `python -m dcsl_jax downstream` folder (summary.json,
metrics.csv); every other --arm is compared with the first (first − other).
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dcsl_jax.stats import BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED  # noqa: E402


def share_difference_ci(a, b, level: float = 0.95, resamples: int = BOOTSTRAP_RESAMPLES,
                        seed: int = BOOTSTRAP_SEED) -> list[float]:
    """[low, high]: the percentile bootstrap interval of mean(a) − mean(b), the seeds of
    each arm resampled with replacement on their own (the arms' seeds are not paired:
    seed k of one critic shares nothing with seed k of the other but its number)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    rng = np.random.default_rng(seed)
    da = a[rng.integers(0, a.size, (resamples, a.size))].mean(axis=1)
    db = b[rng.integers(0, b.size, (resamples, b.size))].mean(axis=1)
    tail = (1.0 - level) / 2.0
    return [float(v) for v in np.quantile(da - db, [tail, 1.0 - tail])]


def fisher_exact_p(k_a: int, n_a: int, k_b: int, n_b: int) -> float:
    """Two-sided Fisher exact p of k_a/n_a against k_b/n_b successes: the summed
    hypergeometric probability of every table with the same margins that is no more
    likely than the one seen."""
    k, n = k_a + k_b, n_a + n_b
    prob = lambda x: math.comb(n_a, x) * math.comb(n_b, k - x) / math.comb(n, k)
    seen = prob(k_a)
    lo, hi = max(0, k - n_b), min(k, n_a)
    return float(min(1.0, sum(prob(x) for x in range(lo, hi + 1) if prob(x) <= seen * (1 + 1e-9))))


def first_success(rows: list[dict], member: int):
    """The episode closing the first chunk whose training episodes reached the goal
    (train_success > 0) for population member `member`, or None."""
    for row in rows:
        value = row.get(f"train_success/s{member}", row.get("train_success", ""))
        if value not in ("", None) and float(value) > 0:
            return int(float(row["episode"]))
    return None


def read_arm(run: Path) -> dict:
    """One arm's seeds: success, whether it learned (above both references), health and
    first successful chunk."""
    summary = json.loads((run / "summary.json").read_text())
    config = json.loads((run / "config.json").read_text())
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    success = summary["final"]["success"]["per_seed"]
    refs = summary["references"]
    best_ref = max(refs["prior"]["success"], refs["random"]["success"])
    health = summary.get("health", {}).get("per_seed", [{}] * len(success))
    seed0 = config["seed"]
    return {"run": str(run), "extraction": config["extraction"],
            "references": {"prior": refs["prior"]["success"], "random": refs["random"]["success"]},
            "seeds": [{"seed": seed0 + k, "success": s, "learns": bool(s > best_ref),
                       "first_success_episode": first_success(rows, k),
                       "healthy": health[k].get("healthy")} for k, s in enumerate(success)]}


def compare(name_a: str, a: dict, name_b: str, b: dict) -> dict:
    """The difference in the share of learning seeds, arm a minus arm b."""
    la = [float(s["learns"]) for s in a["seeds"]]
    lb = [float(s["learns"]) for s in b["seeds"]]
    ci = share_difference_ci(la, lb)
    return {"difference": f"{name_a} - {name_b}", "share": [float(np.mean(la)), float(np.mean(lb))],
            "learning_seeds": [int(sum(la)), int(sum(lb))], "seeds": [len(la), len(lb)],
            "share_difference": float(np.mean(la) - np.mean(lb)), "ci95": ci,
            "ci_excludes_0": bool(ci[0] > 0 or ci[1] < 0),
            "fisher_p": fisher_exact_p(int(sum(la)), len(la), int(sum(lb)), len(lb))}


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--arm", action="append", required=True, help="NAME=RUN_DIR")
    p.add_argument("--out", required=True)
    args = p.parse_args()
    arms = {}
    for text in args.arm:
        name, _, run = text.partition("=")
        if not run or not (Path(run) / "summary.json").exists():
            sys.exit(f"error: --arm {text!r}: give NAME=RUN_DIR of a finished downstream run")
        arms[name] = read_arm(Path(run))
    (first, base), *others = arms.items()
    out = {"arms": arms, "comparisons": [compare(first, base, name, arm) for name, arm in others]}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    for name, arm in arms.items():
        print(f"{name}: " + " ".join(f"s{s['seed']}={s['success']:.0%}"
                                      f"({s['first_success_episode'] or '-'})" for s in arm["seeds"]))
    for c in out["comparisons"]:
        print(f"{c['difference']}: {c['learning_seeds'][0]}/{c['seeds'][0]} vs "
              f"{c['learning_seeds'][1]}/{c['seeds'][1]}, difference {c['share_difference']:+.2f}, "
              f"95 % CI [{c['ci95'][0]:+.2f}, {c['ci95'][1]:+.2f}], Fisher p {c['fisher_p']:.3f}")


if __name__ == "__main__":
    main()
