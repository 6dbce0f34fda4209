"""One paper row end to end, timed by phase: the generated dataset, each method's extraction,
the downstream cells of all methods as ONE population (agents/population.py: methods x
seeds in one vmapped program sharing one env batch program), and per method a result
file as dcsl_jax/paper/tables.py reads it, with its skills.

    python -m dcsl_jax paper row --task pickplace-rp --gpu --out $OUT            # the row
    python -m dcsl_jax paper row --task pickplace-rp --gpu --out $OUT --resume   # cut one
    python -m dcsl_jax paper row --task pointmaze-medium --methods dcsl,spirl --seeds 2 \
        --episodes 8 --extract-steps 40 --extract-set model.hidden=16 --set num_envs=4 \
        --set eval_every=4 --out /tmp/row                                         # CPU smoke

Methods whose downstream settings are the same (every SAC row) share the population; a
method with its own (BC: evaluation only) runs as its own. Every phase resumes: each
extraction is a run directory under --work (a finished one is loaded, a cut one continued),
each population one run directory checkpointed at every evaluation, so with --resume a
row killed at any point goes on where it stopped; without it the row's folders under
--work are made anew. --deadline-s cuts a population that many seconds after its own
start (the extractions do not count), leaving its checkpoint for --resume; the row then
exits with status 3. --extract-jobs N (default: every extraction at once with --gpu) runs
the extractions in N processes side by side, each writing its skills archives when it ends.
Methods whose configs differ only in the skill-length rule (DCSL, DCSL w/o relabel, the eps
ablation: extraction/dcsl/variants.py) extract as one vmapped program, in
work/extract/<m1>+<m2>/ with a folder per method; --separate-extractions runs each alone.

Writes into --out, per method (name = `<task>-<method>-<agent>`): `<name>.json` (configs,
summary with per-seed values and the references, curves, the extraction's lengths, phase
timings, device, date; "complete": false if the deadline cut it; "skill_usage" on
pick-place), `<name>-curves.png`, `<task>-<method>-lengths.png`, `<name>-durations.png`,
and `<task>-<method>-skills.tgz` (the skills alone: `SkillSet.load` of its folder runs
downstream anywhere). Every result file holds a "provenance" block (dcsl_jax/provenance.py:
the commit and whether the tree was dirty, the card and library versions, both configs,
the dataset's and the skills' fingerprints), without which tables.py refuses it.
Results are on our generated data.
"""
from __future__ import annotations

import argparse
import csv
import datetime
import json
import os
import shutil
import sys
import time
from pathlib import Path

from dcsl_jax.xla_flags import cpu_workaround

cpu_workaround()

from dcsl_jax.paper.row_extract import (copy_archive, export_skills, extract_apart,  # noqa: E402
                                        extract_group, extract_groups, finished_dir,
                                        load_extraction, seed_extractions)

# a row's methods per agent: Tables 1-3's SAC rows with the relabel ablation and BC's
# evaluation; the CEM rows
ROW_METHODS = {"sac": ("dcsl", "dcsl-norelabel", "spirl", "skimo", "bc"),
               "cem": ("dcsl", "skimo")}

# --gpu: the paper's budget on one GPU per task. MJX tasks stream (agents/stream.py) with
# 256 envs per seed. Agents that do not stream (CEM: make_train refuses collect=stream)
# collect whole episodes over 200 envs, the most up to 256 that divide the 400-episode
# evaluation interval and the 4,000 episodes. Kitchen has no MJX model: its envs step
# plain MuJoCo on the GPU host's 16 cores (whole episodes: host envs do not stream), one
# method at a time, and the physics bounds the budget: 5 seeds x 4,000 episodes x 280
# steps = 5.6 M steps at <= 16 cores x ~477 steps/s (one env per core, docs/benchmarks.md)
# is >= 12 min per method, so its cells run 400 episodes per seed (a tenth of the
# paper's, stated in every kitchen cell), 5 evaluations (every 80 episodes: a multiple of
# the 16 envs), ~0.78 M steps with evaluation.
GPU_SETTINGS = {"kitchen": {"collect": "sync", "episodes": 400, "eval_every": 80,
                            "num_envs": 16}}
GPU_DEFAULT = {"sac": {"collect": "stream", "num_envs": 256},
               "cem": {"collect": "sync", "num_envs": 200}}
GPU_WORKERS = {"kitchen": 16}


def gpu_settings(task: str, agent: str) -> dict:
    """The downstream settings --gpu gives `agent` on `task` (GPU_SETTINGS, else the
    agent's GPU_DEFAULT)."""
    return GPU_SETTINGS.get(task, GPU_DEFAULT[agent])


class Deadline(Exception):
    pass


CUT = 3   # the exit status of a row a deadline cut (its checkpoints wait for --resume)


def read_csv(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with path.open() as f:
        return [{k: float(v) for k, v in r.items() if v != ""} for r in csv.DictReader(f)]


def parser(doc: str = __doc__, command: str = "row") -> argparse.ArgumentParser:
    from dcsl_jax.overrides import parse_override
    p = argparse.ArgumentParser(prog=f"python -m dcsl_jax paper {command}",
                                description=doc.splitlines()[0])
    p.add_argument("--task", default="antmaze-medium")
    p.add_argument("--methods", default=None,
                   help="comma-separated methods of extraction/methods.py (default: the "
                        "agent's row, ROW_METHODS)")
    p.add_argument("--agent", default="sac")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--episodes", type=int, default=4000)
    p.add_argument("--extract-steps", type=int, default=100_000)
    p.add_argument("--generator-backend", default=None,
                   help="mjx (antmaze on a GPU) | mujoco (default: mjx where the task's "
                        "generator offers it and a GPU runs)")
    p.add_argument("--gpu", action="store_true",
                   help="the task's GPU budget settings (GPU_SETTINGS; --set wins)")
    p.add_argument("--set", type=parse_override, action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--extract-set", type=parse_override, action="append", default=[],
                   metavar="KEY=VALUE")
    p.add_argument("--work", type=Path, default=Path("/tmp/paper_task"),
                   help="run directories and data (checkpoints stay here)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--resume", action="store_true",
                   help="continue the row's runs under --work where they stopped")
    p.add_argument("--env-workers", type=int, default=0,
                   help="plain-MuJoCo envs (kitchen): step them in this many processes")
    p.add_argument("--deadline-s", type=float, default=None,
                   help="stop a downstream population this many seconds after its start")
    p.add_argument("--extract-jobs", type=int, default=None,
                   help="extract this many methods at once, each in a process of its own "
                        "(default: all of them with --gpu, else 1)")
    p.add_argument("--skills", type=Path, default=None, metavar="DIR",
                   help="skills archives (<task>-<method>-skills.tgz, an earlier row's) "
                        "that stand for those methods' extractions; each must hold the "
                        "config this row would extract with")
    p.add_argument("--separate-extractions", action="store_true",
                   help="extract every method alone (default: methods that differ only in "
                        "the skill-length rule share one vmapped program)")
    p.add_argument("--extract-only", action="store_true",
                   help="stop after the extractions (and their skills archives)")
    p.add_argument("--usage-episodes", type=int, default=None,
                   help="episodes of seed 0's policy with skills held 10 steps for Fig. 6 "
                        "(skill_usage.py; default 8 on pick-place tasks, else 0)")
    return p


def populations(task: str, methods: list, settings: dict) -> list:
    """[(DownstreamConfig, [methods])]: the methods grouped by their downstream settings
    (the row's --set, then the method's own fields, as baselines_table applies them) and,
    for an agent that fine-tunes E and T (CEM), by E's architecture; on host envs (plain
    MuJoCo: kitchen) every method alone."""
    from dcsl_jax.agents.config import LATENT_AGENTS
    from dcsl_jax.agents.env_batch import task_backend
    from dcsl_jax.agents.config import downstream_config
    from dcsl_jax.presets import get_config
    from dcsl_jax.extraction.methods import get_method
    out = []
    for m in methods:
        dcfg = downstream_config(task, {**settings, **get_method(m).downstream})
        host = task_backend(task, dcfg.backend) == "mujoco"
        key = (dcfg, get_config(task, method=m).model.state_encoder
               if dcfg.agent in LATENT_AGENTS else None)
        for known, group in out:
            if known == key and not host:
                group.append(m)
                break
        else:
            out.append((key, [m]))
    return [(dcfg, group) for (dcfg, _), group in out]


def write_result(out: Path, name: str, result: dict) -> None:
    (out / f"{name}.json").write_text(json.dumps(result, indent=1, default=str))


def main(argv=None) -> int:
    import jax

    from dcsl_jax.agents.stage import downstream
    from dcsl_jax.extraction.provenance import recorded_dataset, skills_record
    from dcsl_jax.provenance import code_version, provenance, skills_fingerprint
    from dcsl_jax.runner import group_rows
    from dcsl_jax.presets import get_config
    from dcsl_jax.data import load_dataset

    from dcsl_jax.paper import skill_usage

    code_version()       # the code as the row starts (read once per process)
    args = parser().parse_args(argv)
    if args.gpu or (args.extract_jobs or 1) > 1:
        # processes side by side on one GPU: none may take 75 % of its memory up front
        # (set before this process's first device call; its children inherit it)
        os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    t_start = time.perf_counter()
    methods = [m for m in (args.methods or ",".join(ROW_METHODS[args.agent])).split(",")
               if m]
    workers = args.env_workers or (GPU_WORKERS.get(args.task, 0) if args.gpu else 0)
    gpu = jax.devices()[0].platform == "gpu"
    backend = args.generator_backend or ("mjx" if gpu and args.task.startswith("antmaze")
                                         else None)
    overrides = {"train.steps": args.extract_steps, **dict(args.extract_set)}
    if backend:
        overrides["data.generator_backend"] = backend
    cfgs = {m: get_config(args.task, method=m, **overrides) for m in methods}
    settings = {"seeds": args.seeds, "agent": args.agent, "episodes": args.episodes,
                **(gpu_settings(args.task, args.agent) if args.gpu else {}), **dict(args.set)}
    groups = populations(args.task, methods, settings)   # settings checked before any run
    work = args.work / f"{args.task}-{args.agent}"
    if not args.resume:
        shutil.rmtree(work, ignore_errors=True)
    args.out.mkdir(parents=True, exist_ok=True)

    seeded = seed_extractions(args.skills, args.task, cfgs, work) if args.skills else {}
    todo = [m for m in methods if finished_dir(work, m) is None]
    programs = extract_groups(cfgs, todo, share=not args.separate_extractions)
    t0 = time.perf_counter()
    # the data only where some extraction still has to run
    dataset = None if not todo else load_dataset(None, cfgs[methods[0]],
                                                 data_dir=args.work / "data", progress=False)
    data_s = time.perf_counter() - t0
    jobs = args.extract_jobs or (len(programs) if args.gpu else 1)
    t0 = time.perf_counter()
    apart = extract_apart(args, programs, jobs) if jobs > 1 and todo else {}
    extract_s = {m: 0.0 for m in methods}
    for group in programs if not apart else ():
        seconds = extract_group(cfgs, group, work, dataset, args.resume)
        extract_s.update({m: seconds for m in group})
    extract_s.update(apart)
    program_of = {m: group for group in programs for m in group}
    skills, extracted = {}, {}
    for m in methods:
        skills[m], extracted[m] = load_extraction(work, m)
        if m in seeded:         # the archive it came from, as it is
            copy_archive(seeded[m], args.out)
        elif m not in apart:    # else its process wrote the archive
            export_skills(skills[m], extracted[m], args.out, f"{args.task}-{m}", work)
    extractions_s = time.perf_counter() - t0
    del dataset
    if args.extract_only:
        return 0

    cut = False
    for dcfg, members in groups:
        run = work / "downstream" / "-".join(members)
        several = len(members) > 1
        last, t_pop = {}, time.perf_counter()

        def guard(count, state):
            last["state"] = state        # the state a deadline cut leaves (for skill_usage)
            if args.deadline_s is not None and time.perf_counter() - t_pop > args.deadline_s:
                raise Deadline(count)

        complete, summary = True, None
        try:
            last["state"], summary = downstream(
                dcfg, run, skills={m: skills[m] for m in members} if several else
                skills[members[0]], resume=args.resume and (run / "config.json").exists(),
                progress=False, on_chunk=guard, env_workers=workers)
        except Deadline:
            complete, cut = False, True
        downstream_s = time.perf_counter() - t_pop
        rows = read_csv(run / "metrics.csv")
        results = []
        for k, m in enumerate(members):
            name = f"{args.task}-{m}-{args.agent}"
            ex = finished_dir(work, m)
            relabels = [json.loads(line) for line in
                        (ex / "relabels.jsonl").read_text().splitlines()] \
                if (ex / "relabels.jsonl").exists() else []
            mine = (summary or {}).get("groups", {}).get(m) if several else summary
            data = recorded_dataset(ex)
            origin = provenance(
                {"extract": json.loads(cfgs[m].to_json()),
                 "downstream": json.loads(dcfg.to_json())}, dataset=data,
                skills=skills_fingerprint(skills_record(skills[m])),
                missing=None if data else {"dataset_fingerprint": f"{ex} records none"})
            result = {
                "task": args.task, "method": m, "agent": args.agent, "complete": complete,
                "data": "generated (ours), not D4RL",
                "device": str(jax.devices()[0]),
                "device_kind": getattr(jax.devices()[0], "device_kind", ""),
                "date": datetime.date.today().isoformat(), "jax": jax.__version__,
                "row": {"methods": members, "downstream_run": str(run)},
                "skills_from": str(seeded[m]) if m in seeded else None,
                "timings": {"data_s": data_s, "extract_s": extract_s[m],
                            "extract_program": program_of.get(m, [m]),
                            "extractions_s": extractions_s, "extract_jobs": jobs,
                            "downstream_s": downstream_s,
                            "total_s": time.perf_counter() - t_start},
                "extract_config": json.loads(cfgs[m].to_json()),
                "downstream_config": json.loads(dcfg.to_json()),
                "extraction": {"summary": extracted[m], "lengths": extracted[m]["lengths"],
                               "last_relabel": relabels[-1] if relabels else None},
                "summary": mine, "curves": group_rows(rows, m, several),
                "provenance": origin}
            write_result(args.out, name, result)
            results.append((k, m, name, result))
            tag = f"_{m}" if several else ""
            for src, dst in ((run / f"learning_curves{tag}.png", f"{name}-curves.png"),
                             (ex / "skill_lengths.png", f"{args.task}-{m}-lengths.png"),
                             (run / f"skill_durations{tag}.png", f"{name}-durations.png")):
                if src.exists():
                    shutil.copy(src, args.out / dst)
            final = (mine or {}).get("final", {}).get("success", {})
            print(f"{name}: complete {complete}, success {final.get('mean')} +- "
                  f"{final.get('std')}, extract {extract_s[m]:.1f} s, population "
                  f"{downstream_s:.1f} s ({len(members)} methods)", flush=True)
        # Fig. 6's rollouts after every member's result is written, so a time limit
        # during them loses none
        usage = (args.usage_episodes if args.usage_episodes is not None
                 else 8 * args.task.startswith("pickplace"))
        for k, m, name, result in results if usage and last.get("state") is not None else ():
            t1 = time.perf_counter()
            seed0 = jax.tree_util.tree_map(lambda x: x[k * dcfg.seeds], last["state"].agent)
            result["skill_usage"] = skill_usage.record(dcfg, skills[m], seed0, usage)
            result["timings"]["usage_s"] = time.perf_counter() - t1
            write_result(args.out, name, result)
    return CUT if cut else 0


if __name__ == "__main__":
    sys.exit(main())
