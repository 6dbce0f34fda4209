"""The table of downstream variants on one extraction (experiments/archive/protocol_study.py
studies, possibly several roots run side by side), with each variant's last-chunk
temperature, KL to the prior and Q per seed, how its skills ended, and -- where
`pickplace_probe.py policy` wrote one -- how far pi moved and whether it reads the goal.

    python experiments/archive/pickplace_variants.py runs/study_a/pickplace-rp runs/study_b/pickplace-rp \
        --probes runs/probe --out docs/bench_results/<name>.json

`--probes DIR` reads DIR/policy_<variant>.json. Writes the JSON and prints the markdown
rows. The JSON says `"picked_on_reported_episodes"`: whether any variant was evaluated on
the reported episodes (`eval_seed` 2025, the default) rather than the selection episodes
(`select_seed`), and holds the provenance of this table and every variant's run config.
Results are on our generated data.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path

LAST = ("alpha", "prior_divergence", "q", "eval_ended_cap", "eval_ended_target",
        "eval_skill_duration", "train_return")


def _rows(run: Path) -> list[dict]:
    with (run / "metrics.csv").open() as f:
        return [{k: float(v) for k, v in r.items() if v != ""} for r in csv.DictReader(f)]


def variant(root: Path, row: dict, probes: Path | None) -> dict:
    run = root / row["variant"]
    cfg = json.loads((run / "config.json").read_text())
    curves = _rows(run)
    seeds = cfg["seeds"]
    per = lambda r, k: [r[f"{k}/s{s}"] for s in range(seeds)] if f"{k}/s0" in r else [r[k]]
    last, before = curves[-1], curves[-2]
    updates = cfg["eval_every"] * cfg["updates_per_episode"]
    full_rate = math.exp(cfg["sac"]["alpha_lr"] * updates)    # Adam's full rate per chunk
    out = {"variant": row["variant"], "settings": row["settings"], "eval_seed": cfg["eval_seed"],
           "final": row["final"], "references": row["references"],
           "beats_references": row["beats_references"], "wall_s": row["wall_s"],
           "last_chunk": {k: per(last, k) for k in LAST if k in last or f"{k}/s0" in last},
           "alpha_growth_last_chunk": [a / b for a, b in zip(per(last, "alpha"),
                                                            per(before, "alpha"))],
           "alpha_full_rate_per_chunk": full_rate,
           "curves": [{k: per(r, k) for k in ("episode",) + LAST + ("eval_success",
                                                                    "eval_return")
                       if k in r or f"{k}/s0" in r} for r in curves]}
    probe = probes / f"policy_{row['variant']}.json" if probes else None
    if probe is not None and probe.exists():
        out["policy_probe"] = json.loads(probe.read_text())["by_episode"]
    return out


def markdown(rows: list[dict]) -> str:
    mean = lambda xs: sum(xs) / len(xs)
    f = lambda xs, d=2: ", ".join(f"{x:.{d}g}" for x in xs)
    lines = ["| variant | success % per seed | timesteps | return | α end (×/chunk) | "
             "KL end | Q end | skills ended cap / target, mean length |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        fin, lc = r["final"], r["last_chunk"]
        lines.append(
            f"| {r['variant']} | {', '.join(f'{100 * s:.1f}' for s in fin['success']['per_seed'])}"
            f" | {fin['timesteps']['mean']:.1f} ± {fin['timesteps']['std']:.1f}"
            f" | {fin['return']['mean']:.1f} ± {fin['return']['std']:.1f}"
            f" | {f(lc['alpha'], 3)} (×{f(r['alpha_growth_last_chunk'])})"
            f" | {f(lc['prior_divergence'])} | {f(lc['q'], 3)}"
            f" | {100 * mean(lc['eval_ended_cap']):.0f} / {100 * mean(lc['eval_ended_target']):.0f}"
            f" %, {mean(lc['eval_skill_duration']):.1f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("roots", type=Path, nargs="+", help="protocol_study <out>/<task> folders")
    p.add_argument("--probes", type=Path, default=None)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    from dcsl_jax.agents.config import DownstreamConfig
    from dcsl_jax.provenance import provenance
    rows, meta, configs = [], None, {}
    for root in args.roots:
        study = json.loads((root / "study.json").read_text())
        meta = meta or {k: v for k, v in study.items() if k not in ("rows", "provenance")}
        rows += [variant(root, r, args.probes) for r in study["rows"]]
        configs.update({r["variant"]: json.loads((root / r["variant"] / "config.json")
                                                 .read_text()) for r in study["rows"]})
    reported = DownstreamConfig().eval_seed
    meta["picked_on_reported_episodes"] = any(r["eval_seed"] == reported for r in rows)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({**meta, "rows": rows,
                                    "provenance": provenance({"downstream": configs})},
                                   indent=1))
    print(markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
