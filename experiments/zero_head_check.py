"""The zero critic head on pick-place RP: does LayerNorm + clip + zero head keep the
critic inside its bound and learn as LayerNorm + clip does? Its design and rule are in
docs/results.md ("The pick-place check on the CPU"), written before it ran.

Each arm is one `python -m dcsl_jax downstream` run (3 seeds, the committed skills,
evaluated on the selection episodes) in OUT/<method>-<arm>/, arm one of ARMS:

    python experiments/zero_head_check.py --out OUT     # -> OUT/zero_head_check.{json,md}

It reads each run's summary.json and metrics.csv as the learner study does
(learner_study.arm_result: final and best success per seed, health by HealthRule) and
applies RULE per method.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from learner_study import SELECT_SEED, arm_result  # noqa: E402

# arm -> its settings beyond the task's (then LayerNorm + clip, tasks.py)
ARMS = {"lnclip": {},
        "head0": {"sac.critic_head_scale": 0.0},
        "plain": {"sac.critic_norm": "none", "sac.clip_q_target": False}}
METHODS = ("dcsl", "spirl")
RULE = ("the zero head passes for a method when (a) every zero-head member is healthy at "
        "every evaluation (HealthRule), (b) its mean final success is above LayerNorm + "
        "clip's or below it by at most one pooled standard error (sd / sqrt(seeds) of each "
        "arm, combined in quadrature), and (c) for DCSL, every zero-head seed's final "
        "success is above the prior-drawn reference; it becomes every task's critic when "
        "it passes for every method. The plain arm (SPiRL's critic) is read, not ruled on")


def judge(method: str, head: dict, base: dict) -> dict:
    """RULE for one method: its conditions {"a_healthy", "b_within_pooled_se",
    "c_above_prior"}, "pooled_se" and "passes" (all three)."""
    pooled = math.hypot(head["sem_final"], base["sem_final"])
    a = all(s["healthy"] for s in head["per_seed"])
    b = head["mean_final"] >= base["mean_final"] - pooled
    c = (method != "dcsl"
         or all(s["final"] > head["references"]["prior"] for s in head["per_seed"]))
    return {"a_healthy": a, "b_within_pooled_se": b, "c_above_prior": c,
            "pooled_se": pooled, "passes": a and b and c}


def row(name: str, r: dict) -> str:
    ps = r["per_seed"]
    pct = lambda xs: " / ".join(f"{100 * x:.1f}" for x in xs)
    refs = r["references"]
    return (f"| {name} | {pct([s['final'] for s in ps])} % | {100 * r['mean_final']:.1f} ± "
            f"{100 * r['sd_final']:.1f} % | {pct([s['best'] for s in ps])} % | "
            f"{sum(s['healthy'] for s in ps)}/{len(ps)} | {max(s['q_abs_max'] for s in ps):.3g}"
            f" | {100 * refs.get('prior', float('nan')):.1f} / "
            f"{100 * refs.get('random', float('nan')):.1f} % |")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    results = {f"{m}-{a}": arm_result(args.out / f"{m}-{a}") for m in METHODS for a in ARMS
               if (args.out / f"{m}-{a}" / "summary.json").exists()}
    missing = [f"{m}-{a}" for m in METHODS for a in ("lnclip", "head0")
               if f"{m}-{a}" not in results]
    if missing:
        raise SystemExit(f"error: {args.out}: no finished run for {', '.join(missing)}")
    verdicts = {m: judge(m, results[f"{m}-head0"], results[f"{m}-lnclip"]) for m in METHODS}
    configs = {a: json.loads((args.out / a / "config.json").read_text()) for a in results}
    seeds = {c["eval_seed"] for c in configs.values()}
    record = {"task": "pickplace-rp", "rule": RULE, "arms": ARMS, "eval_seeds": sorted(seeds),
              "picked_on_selection_episodes": seeds == {SELECT_SEED},
              "runs": results, "verdicts": verdicts,
              "zero_head_for_every_task": all(v["passes"] for v in verdicts.values())}
    (args.out / "zero_head_check.json").write_text(json.dumps(record, indent=2))
    lines = ["| run | final success per seed | mean ± sd | best per seed | healthy | "
             "max \\|Q\\| | refs prior / random |", "|---|---|---|---|---|---|---|"]
    lines += [row(name, r) for name, r in results.items()]
    lines += ["", *(f"{m}: {v}" for m, v in verdicts.items()),
              f"zero head for every task: {record['zero_head_for_every_task']}"]
    (args.out / "zero_head_check.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
