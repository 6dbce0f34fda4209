"""Downstream settings measured on the same skills: one extraction, then n seeds of the
downstream agent per named variant of downstream settings, all on the same fixed
evaluation episodes, in one table beside the prior-drawn and random references.

    python experiments/archive/protocol_study.py --task pointmaze-medium --seeds 5 --episodes 1024 \
        --extract-steps 2000 --extract-set model.hidden=64 --extract-set relabel.relabel_every=1000 \
        --variants "kl_mean:;kl_sum:sac.kl_reduction='sum';kl_sum5:sac.kl_reduction='sum',sac.target_kl=5.0" \
        --out runs/protocol                                            # CPU-sized

Writes <out>/<task>/<variant>/ (run directories), <out>/<task>/study.json (per variant:
settings, success / timesteps mean, std and per seed, references, wall time; the
evaluation seed, whether the study picked on the reported episodes, and its provenance:
dcsl_jax/provenance.py) and study.md (the table). A finished variant is skipped on a
rerun. Results are on our generated data.

The study picks settings, so by default its variants are evaluated on the selection
episodes (`eval_seed` = DownstreamConfig.select_seed), never on the episodes the reported
tables use; `--eval-on reported` evaluates on those (`eval_seed`), as the studies in
docs/results.md ran, and its study.json says `"picked_on_reported_episodes": true`. A
study.json evaluated on other episodes is not added to.
"""
from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from dcsl_jax.xla_flags import cpu_workaround  # noqa: E402

cpu_workaround()


def table(rows: list[dict]) -> str:
    pm = lambda d: f"{d['mean']:.3f} ± {d['std']:.3f}"
    lines = ["| variant | settings | success | timesteps | per-seed success | prior / random "
             "success | beats both | wall |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        f, refs = r["final"], r["references"]
        lines.append(f"| {r['variant']} | `{r['settings'] or 'defaults'}` | {pm(f['success'])} | "
                     f"{pm(f['timesteps'])} | {[round(v, 3) for v in f['success']['per_seed']]} | "
                     f"{refs['prior']['success']:.3f} / {refs['random']['success']:.3f} | "
                     f"{r['beats_references']} | {r['wall_s']:.0f} s |")
    return "\n".join(lines)


def main(argv=None) -> int:
    import jax

    from dcsl_jax.agents.stage import downstream
    from dcsl_jax.agents.config import DownstreamConfig, downstream_config
    from dcsl_jax.overrides import parse_override, parse_variants
    from dcsl_jax.extraction.provenance import recorded_dataset, skills_record
    from dcsl_jax.presets import get_config
    from dcsl_jax.provenance import code_version, provenance, skills_fingerprint
    from dcsl_jax.extraction.skillset import SkillSet
    from dcsl_jax.extraction.stage import extract

    code_version()       # the code as the study starts (read once per process)

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="pointmaze-medium")
    p.add_argument("--agent", default="sac")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--episodes", type=int, default=1024)
    p.add_argument("--extract-steps", type=int, default=2000)
    p.add_argument("--extract-set", type=parse_override, action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--set", type=parse_override, action="append", default=[], metavar="KEY=VALUE",
                   help="downstream setting for every variant")
    p.add_argument("--variants", type=parse_variants, required=True,
                   help='named downstream settings, "name:key=value,key=value;name2:..."')
    p.add_argument("--eval-on", choices=("select", "reported"), default="select",
                   help="the variants' evaluation episodes: the selection episodes "
                        "(select_seed, default) or the reported ones (eval_seed)")
    p.add_argument("--out", type=Path, default=Path("runs/protocol"))
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if any("eval_seed" in sets for sets in [dict(args.set), *args.variants.values()]):
        raise SystemExit("error: the study sets eval_seed itself: give --eval-on select "
                         "(select_seed) or --eval-on reported (eval_seed)")
    defaults = DownstreamConfig()
    eval_seed = defaults.select_seed if args.eval_on == "select" else defaults.eval_seed
    root = args.out / args.task
    study_file = root / "study.json"
    earlier = json.loads(study_file.read_text()) if study_file.exists() else None
    # a study.json from before the field evaluated every variant on the reported episodes
    before = (earlier or {}).get("eval_seed", defaults.eval_seed)
    if earlier is not None and before != eval_seed:
        raise SystemExit(f"error: {study_file} evaluated its variants on eval_seed {before}, "
                         f"not {eval_seed}: give --eval-on "
                         f"{'reported' if before == defaults.eval_seed else 'select'} or "
                         "another --out")
    root.mkdir(parents=True, exist_ok=True)
    cfg = get_config(args.task, **dict(args.extract_set), train=dict(steps=args.extract_steps))
    ext = root / "extract"
    if (ext / "summary.json").exists():
        skills = SkillSet.load(ext)
    else:
        state, _ = extract(cfg, ext, resume=(ext / "config.json").exists(),
                           progress=not args.no_progress)
        skills = SkillSet.from_state(cfg, state)
    rows = earlier["rows"] if earlier else []
    configs = (earlier or {}).get("provenance", {}).get("configs", {}).get("downstream", {})
    done = {r["variant"] for r in rows}
    for name, settings in args.variants.items():
        if name in done:
            continue
        dcfg = downstream_config(args.task, {"seeds": args.seeds, "agent": args.agent,
                                             "episodes": args.episodes,
                                             "eval_seed": eval_seed, **dict(args.set),
                                             **settings})
        run = root / name
        t0 = time.perf_counter()
        _, summary = downstream(dcfg, run, skills=skills, resume=(run / "config.json").exists(),
                                progress=not args.no_progress)
        rows.append({"variant": name, "settings": ", ".join(f"{k}={v}" for k, v in settings.items()),
                     "final": summary["final"], "references": summary["references"],
                     "beats_references": summary["beats_references"],
                     "code": summary["provenance"]["code"],
                     "wall_s": time.perf_counter() - t0})
        configs[name] = json.loads(dcfg.to_json())
        data = recorded_dataset(ext)
        study = {"task": args.task, "agent": args.agent, "seeds": args.seeds,
                 "episodes": args.episodes, "extraction": json.loads(cfg.to_json()),
                 "common_settings": dict(args.set), "device": str(jax.devices()[0]),
                 "date": datetime.date.today().isoformat(), "data": "generated (ours)",
                 "eval_seed": eval_seed,
                 "picked_on_reported_episodes": eval_seed == defaults.eval_seed,
                 "provenance": provenance(
                     {"extract": json.loads(cfg.to_json()), "downstream": configs},
                     dataset=data, skills=skills_fingerprint(skills_record(skills)),
                     missing=None if data else {"dataset_fingerprint": f"{ext} records none"}),
                 "rows": rows}
        study_file.write_text(json.dumps(study, indent=1))
        (root / "study.md").write_text(table(rows) + "\n")
        print(table(rows[-1:]), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
