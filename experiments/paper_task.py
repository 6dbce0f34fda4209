"""One paper task end to end in one process, timed by phase: the generated dataset, the
extraction of one method, n seeds of the downstream agent with evaluation, and a few
small result files (no checkpoints) -- what one GPU call returns.

    python experiments/paper_task.py --task antmaze-medium --out $OUT          # GPU, paper budget
    python experiments/paper_task.py --task antmaze-medium --method spirl --out $OUT   # a baseline
    python experiments/paper_task.py --task pointmaze-medium --out /tmp/pt --seeds 2 \
        --episodes 64 --extract-steps 300 --extract-set hidden=32 --set num_envs=8  # CPU smoke

Writes into --out, with name = `<task>-<method>-<agent>`: `<name>.json` (configs, summary
with per-seed values and the references, the evaluation curves per seed, the extraction's
length statistics and histogram, phase timings, device, date; "complete": false if
--deadline-s cut the run; "skill_usage": the skills seed 0's policy picks, for Fig. 6),
`<name>-curves.png`, `<task>-<method>-lengths.png`, `<name>-durations.png`;
experiments/paper_tables.py reads the JSONs into the paper's tables and figures. Results
are on our generated data.
"""
from __future__ import annotations

import argparse
import csv
import datetime
import json
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from dcsl_jax.xla_flags import cpu_workaround  # noqa: E402

cpu_workaround()


class Deadline(Exception):
    pass


def _rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with path.open() as f:
        return [{k: float(v) for k, v in r.items() if v != ""} for r in csv.DictReader(f)]


def main(argv=None) -> int:
    import jax

    from dcsl_jax.agents.stage import downstream
    from dcsl_jax.cli import _override, downstream_config
    from dcsl_jax.config import get_config
    from dcsl_jax.data import load_dataset
    from dcsl_jax.extraction.methods import METHODS, get_method
    from dcsl_jax.extraction.skillset import SkillSet
    from dcsl_jax.extraction.stage import extract

    import skill_usage

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="antmaze-medium")
    p.add_argument("--method", default="dcsl", choices=list(METHODS),
                   help="the skill method (extraction/methods.py): dcsl, spirl, skimo, bc, ...")
    p.add_argument("--agent", default="sac")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--episodes", type=int, default=4000)
    p.add_argument("--extract-steps", type=int, default=100_000)
    p.add_argument("--generator-backend", default=None,
                   help="mjx (antmaze on a GPU) | mujoco (default: mjx where the task's "
                        "generator offers it and a GPU runs)")
    p.add_argument("--set", type=_override, action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--extract-set", type=_override, action="append", default=[],
                   metavar="KEY=VALUE")
    p.add_argument("--work", type=Path, default=Path("/tmp/paper_task"),
                   help="run directories and data (checkpoints stay here)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--env-workers", type=int, default=0,
                   help="plain-MuJoCo envs (kitchen): step them in this many processes")
    p.add_argument("--deadline-s", type=float, default=None,
                   help="stop the downstream stage at this many seconds after start")
    p.add_argument("--usage-episodes", type=int, default=None,
                   help="episodes of seed 0's policy with skills held 10 steps for Fig. 6 "
                        "(skill_usage.py; default 8 on pick-place tasks, else 0)")
    args = p.parse_args(argv)
    t_start = time.perf_counter()
    gpu = jax.devices()[0].platform == "gpu"
    backend = args.generator_backend or ("mjx" if gpu and args.task.startswith("antmaze")
                                         else None)
    extract_overrides = {"steps": args.extract_steps, **dict(args.extract_set)}
    if backend:
        extract_overrides["generator_backend"] = backend
    cfg = get_config(args.task, method=args.method, **extract_overrides)
    # the method's own downstream fields last (BC: evaluation only), as baselines_table
    dcfg = downstream_config(args.task, {"seeds": args.seeds, "agent": args.agent,
                                         "episodes": args.episodes, **dict(args.set),
                                         **get_method(args.method).downstream})
    name = f"{args.task}-{args.method}-{args.agent}"
    shutil.rmtree(args.work / name, ignore_errors=True)
    args.out.mkdir(parents=True, exist_ok=True)
    timings = {}

    t0 = time.perf_counter()
    dataset = load_dataset(None, cfg, data_dir=args.work / "data", progress=False)
    timings["data_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    state, extract_summary = extract(cfg, args.work / name / "extract", dataset=dataset,
                                     progress=False)
    timings["extract_s"] = time.perf_counter() - t0
    skills = SkillSet.from_state(cfg, state)
    del state

    last = {}

    def guard(count, state):
        last["state"] = state          # the state a deadline cut leaves (for skill_usage)
        if args.deadline_s is not None and time.perf_counter() - t_start > args.deadline_s:
            raise Deadline(count)

    t0, complete, summary = time.perf_counter(), True, None
    try:
        last["state"], summary = downstream(
            dcfg, args.work / name / "downstream", skills=skills, progress=False,
            on_chunk=guard, env_workers=args.env_workers)
    except Deadline:
        complete = False
    timings["downstream_s"] = time.perf_counter() - t0
    timings["total_s"] = time.perf_counter() - t_start

    run = args.work / name
    lengths = json.loads((run / "extract" / "summary.json").read_text())["lengths"]
    relabels = [json.loads(line) for line in
                (run / "extract" / "relabels.jsonl").read_text().splitlines()] \
        if (run / "extract" / "relabels.jsonl").exists() else []
    result = {"task": args.task, "method": args.method, "agent": args.agent,
              "complete": complete,
              "data": "generated (ours), not D4RL",
              "device": str(jax.devices()[0]), "device_kind": getattr(jax.devices()[0],
                                                                      "device_kind", ""),
              "date": datetime.date.today().isoformat(), "jax": jax.__version__,
              "timings": timings, "extract_config": json.loads(cfg.to_json()),
              "downstream_config": json.loads(dcfg.to_json()),
              "extraction": {"summary": extract_summary, "lengths": lengths,
                             "last_relabel": relabels[-1] if relabels else None},
              "summary": summary, "curves": _rows(run / "downstream" / "metrics.csv")}
    write = lambda: (args.out / f"{name}.json").write_text(json.dumps(result, indent=1,
                                                                         default=str))
    write()       # before the figure's rollout, so a time limit cannot lose the result
    usage = (args.usage_episodes if args.usage_episodes is not None
             else 8 * args.task.startswith("pickplace"))
    if usage and last.get("state") is not None:
        t0 = time.perf_counter()
        seed0 = jax.tree_util.tree_map(lambda x: x[0], last["state"].agent)
        result["skill_usage"] = skill_usage.record(dcfg, skills, seed0, usage)
        timings["usage_s"] = time.perf_counter() - t0
        write()
    for src, dst in (("downstream/learning_curves.png", f"{name}-curves.png"),
                     ("extract/skill_lengths.png", f"{args.task}-{args.method}-lengths.png"),
                     ("downstream/skill_durations.png", f"{name}-durations.png")):
        if (run / src).exists():
            shutil.copy(run / src, args.out / dst)
    final = (summary or {}).get("final", {}).get("success", {})
    print(f"{name}: complete {complete}, success {final.get('mean')} +- {final.get('std')}, "
          f"timings {json.dumps({k: round(v, 1) for k, v in timings.items()})}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
