"""SPiRL-SAC's temperature on pick-place RP, on the CPU: does alpha run away, and does the
reward's scale drive it? One SPiRL extraction (small nets), then the downstream SAC per
variant (`--variant name:key=value,...`, the `--set` keys of the CLI), one seed, plain-MuJoCo
envs, the same fixed evaluation episodes. Writes `<out>/sac_alpha_check.json`: the per-chunk
curves (alpha, KL to the prior, Q, critic loss, success, return) of every variant.
Results are on our generated data.

    nice -n 10 python experiments/archive/sac_alpha_check.py --out /tmp/check --set eval_episodes=16 \
        --variant default: --variant reward_x30:sac.reward_scale=30.0

(the run of docs/results.md, "Why SPiRL-SAC collapses on pick-place RP": 2.4 + 6 + 6.5 min
on the 2-core CPU). A finished extraction or variant in --out is reused, so variants can
be added by a later call.
"""
from __future__ import annotations

import argparse
import csv
import datetime
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from dcsl_jax.xla_flags import cpu_workaround  # noqa: E402

cpu_workaround()

KEYS = ("episode", "alpha", "prior_divergence", "q", "q_target", "critic_loss",
        "policy_log_std", "eval_success", "eval_return", "train_return", "wall_s")


def _variant(text: str):
    from dcsl_jax.overrides import parse_override
    name, _, rest = text.partition(":")
    return name, dict(parse_override(kv) for kv in rest.split(",") if kv)


def main(argv=None) -> int:
    import jax

    from dcsl_jax.agents.stage import downstream
    from dcsl_jax.agents.config import downstream_config
    from dcsl_jax.overrides import parse_override
    from dcsl_jax.presets import get_config
    from dcsl_jax.data import load_dataset
    from dcsl_jax.extraction.provenance import recorded_dataset, skills_record
    from dcsl_jax.extraction.skillset import SkillSet
    from dcsl_jax.extraction.stage import extract
    from dcsl_jax.provenance import code_version, provenance, skills_fingerprint

    code_version()       # the code as the check starts (read once per process)

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="pickplace-rp")
    p.add_argument("--method", default="spirl")
    p.add_argument("--extract-steps", type=int, default=2000)
    p.add_argument("--extract-set", type=parse_override, action="append",
                   default=[("hidden", 64)], metavar="KEY=VALUE")
    p.add_argument("--episodes", type=int, default=512)
    p.add_argument("--set", type=parse_override, action="append", default=[], metavar="KEY=VALUE",
                   help="downstream settings shared by every variant")
    p.add_argument("--variant", type=_variant, action="append", required=True)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    cfg = get_config(args.task, method=args.method, **dict(args.extract_set), train=dict(steps=args.extract_steps))
    t0 = time.perf_counter()
    dataset = load_dataset(None, cfg, data_dir=args.out / "data", progress=False)
    # a finished extraction in <out>/extract is resumed (= loaded), so variants can be added
    resume = (args.out / "extract" / "summary.json").exists()
    state, _ = extract(cfg, args.out / "extract", dataset=dataset, progress=False,
                       resume=resume)
    skills = SkillSet.from_state(cfg, state)
    result = {"task": args.task, "method": args.method, "data": "generated (ours)",
              "device": str(jax.devices()[0]), "date": datetime.date.today().isoformat(),
              "extract_config": json.loads(cfg.to_json()),
              "extract_s": time.perf_counter() - t0, "variants": {}}
    if (args.out / "sac_alpha_check.json").exists():     # variants added to an earlier run
        earlier = json.loads((args.out / "sac_alpha_check.json").read_text())
        result.update(extract_s=earlier["extract_s"], variants=earlier["variants"])
    base = {"seeds": 1, "episodes": args.episodes, "backend": "mujoco", "num_envs": 16,
            "eval_every": 128, **dict(args.set)}
    for name, overrides in args.variant:
        dcfg = downstream_config(args.task, {**base, **overrides})
        run = args.out / name
        if (run / "metrics.csv").exists():      # a variant already run: keep its result
            continue
        t0 = time.perf_counter()
        _, summary = downstream(dcfg, run, skills=skills, progress=False)
        with (run / "metrics.csv").open() as f:
            rows = [{k: float(r[k]) for k in KEYS if r.get(k, "") != ""}
                    for r in csv.DictReader(f)]
        result["variants"][name] = {"overrides": {k: str(v) for k, v in overrides.items()},
                                    "downstream_config": json.loads(dcfg.to_json()),
                                    "seconds": time.perf_counter() - t0,
                                    "references": summary["references"], "curves": rows,
                                    "code": summary["provenance"]["code"]}
        result["provenance"] = provenance(
            {"extract": json.loads(cfg.to_json()),
             "downstream": {n: v["downstream_config"] for n, v in result["variants"].items()}},
            dataset=recorded_dataset(args.out / "extract"),
            skills=skills_fingerprint(skills_record(skills)))
        (args.out / "sac_alpha_check.json").write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
