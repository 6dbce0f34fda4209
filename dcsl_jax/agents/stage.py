"""Downstream RL under the shared runner: `downstream(dcfg, run_dir, ...)`, what
`python -m dcsl_jax downstream` runs. It takes the skills of an extraction run (or runs
the extraction first, into `<run_dir>/extract`), then trains dcfg.seeds seeds of the
agent; seed k uses `PRNGKey(dcfg.seed + k)`, so it equals the single-seed run with
`seed = dcfg.seed + k` (tested). One Stage serves MJX and host (plain-MuJoCo) envs.
"""
from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from dcsl_jax import provenance, sharding, tasks
from dcsl_jax.agents import health
from dcsl_jax.agents.config import LATENT_AGENTS, DownstreamConfig, upgrade_config
from dcsl_jax.agents.env_batch import task_backend
from dcsl_jax.agents.skill_env import END_REASONS
from dcsl_jax.agents.population import make_population, metrics_row
from dcsl_jax.agents.sac_agent import sac_bounds
from dcsl_jax.agents.train import check_stream_envs, dcfg_envs, make_member
from dcsl_jax.presets import get_config
from dcsl_jax.extraction.provenance import (check_reusable, load_skills, record_identity,
                                            recorded_dataset, skills_record)
from dcsl_jax.extraction.skillset import SkillSet
from dcsl_jax.extraction.stage import extract
from dcsl_jax.plots import plot_learning_curves, plot_skill_durations
from dcsl_jax.runner import SEP, RunDirError, Stage, check_fresh, group_rows, run, write_atomic
from dcsl_jax.stats import spread

RUN_FILES = ("config.json", "metrics.csv", "checkpoints", "summary.json", "learning_curves.png",
             "skill_durations.png", "skill_durations.json", "summary.txt")
EXTRACT_DIR = "extract"      # where downstream runs its own extraction, in its run directory
CURVE_KEYS = ("success", "timesteps", "return", "subtasks")


def make_stage(dcfg: DownstreamConfig, skills, env=None, workers: int = 0) -> Stage:
    """The downstream sweep as a runner Stage, on the task's env batch (`env`: another
    unbatched task env; `workers`: processes for plain-MuJoCo envs).

    `skills`: one SkillSet (a seed sweep of one method), or {name: SkillSet} of one task
    (a population: every method x dcfg.seeds seeds, agents/population.py).

    The members run as `envs.members` of train.make_member's chunk over (state, skills):
    on MJX envs one `jit(vmap(chunk))`, so a method's seeds and a row's members are the
    same program; with dcfg.devices asking for more than one device the member axis lives
    on a 1-D mesh (sharding.seed_vmap: each device runs the vmapped init / chunk on its
    own members) and a checkpoint restores into the current mesh (Stage.target), so a
    sweep saved on 4 devices resumes on 2 or on one. On host envs the members run one
    after another in each chunk, the state stacked the same way, so metrics, checkpoints
    and resume are the same."""
    several = isinstance(skills, dict)
    groups = skills if several else {"": skills}
    dcfg = dataclasses.replace(dcfg, backend=task_backend(dcfg.task, dcfg.backend))
    envs = dcfg_envs(dcfg, env, workers)
    pop = make_population(groups, dcfg.seed, dcfg.seeds, dcfg.agent in LATENT_AGENTS)
    init, chunk, refs = make_member(dcfg, envs)
    mesh = sharding.seed_mesh(dcfg.devices) if dcfg.devices is not None else None
    mesh = mesh if mesh is not None and mesh.size > 1 else None
    members = functools.partial(envs.members, mesh=mesh)
    init_all, target = sharding.seed_init(lambda ks: init(*ks), (pop.keys, pop.skills), mesh,
                                          vmap=members)
    member_skills = sharding.shard_seeds(pop.skills, mesh) if mesh else pop.skills
    chunk_members = members(chunk, in_axes=(0, None, 0))
    chunk_all = lambda state, n: chunk_members(state, jnp.int32(n), member_skills)
    num_devices = mesh.size if mesh is not None else 1

    def refs_of():
        out = jax.device_get(envs.members(refs)(pop.groups))
        return [jax.tree_util.tree_map(lambda x, m=m: float(x[m]), out)
                for m in range(len(pop.names))]

    def advance(state, n):
        state, metrics = chunk_all(state, n)
        return state, metrics_row(metrics, pop)

    def finish(state, rows, run_dir, first_chunk_s):
        hist_all = np.asarray(jax.device_get(state.skill_hist)).reshape(
            (-1,) + state.skill_hist.shape[-2:])
        out = {}
        for m, (name, refs_m) in enumerate(zip(pop.names, refs_of())):
            summary = summarize(dcfg, group_rows(rows, name, several), refs_m, first_chunk_s,
                                run_dir)
            summary.update(devices=num_devices, **envs.summary)
            bound = health.health_bound(value_bound(dcfg, pop.skills))
            summary["health"] = health.run_health(
                group_rows(rows, name, several), dcfg.seeds, bound,
                tasks.get_task(dcfg.task).reward_range[1])
            hist = hist_all[m * dcfg.seeds:(m + 1) * dcfg.seeds]
            summary["skills_ended"] = {reason: int(hist[:, k].sum())
                                       for k, reason in enumerate(END_REASONS)}
            if run_dir:
                tag = f"_{name}" if several else ""
                plot_learning_curves(group_rows(rows, name, several), refs_m, dcfg,
                                     run_dir / f"learning_curves{tag}.png", bound)
                plot_skill_durations(hist.sum(0), END_REASONS, dcfg,
                                     run_dir / f"skill_durations{tag}.png")
                write_atomic(run_dir / f"skill_durations{tag}.json", json.dumps(
                    {"reasons": list(END_REASONS), "duration": list(range(hist.shape[-1])),
                     "counts_per_seed": hist.tolist()}))
            out[name] = summary
        envs.close()
        return {"groups": out, "run_dir": str(run_dir) if run_dir else None} if several \
            else out[""]

    config_json = dcfg.to_json() if not several else json.dumps(
        {**json.loads(dcfg.to_json()), "groups": list(pop.names)}, indent=2, sort_keys=True)
    label = f" x {len(pop.names)} methods" if several else ""
    shown = f"{pop.names[0]}{SEP}eval_success" if several else "eval_success"
    return Stage(name=f"{dcfg.agent} {dcfg.task}{label}{envs.label}",
                 config_json=config_json, total=dcfg.episodes, chunk=dcfg.eval_every,
                 init=init_all, advance=advance,
                 count=lambda s: int(np.asarray(s.counted).reshape(-1)[0]), finish=finish,
                 checkpoint_every=dcfg.checkpoint_every or dcfg.eval_every, unit="episode",
                 target=target, may_change=("episodes", "devices"), run_files=RUN_FILES,
                 postfix=lambda row: {shown: f"{row[shown]:.2f}"})


def value_bound(dcfg: DownstreamConfig, skills: SkillSet) -> tuple[float, float]:
    """The (lo, hi) interval of every return of dcfg's learner on these skills: SAC's
    value_bounds (agents/sac.py) with the longest skill executed; for other agents the
    same reward bound with SAC's discount settings and no KL term."""
    bounds = sac_bounds(dcfg, skills)
    return bounds if dcfg.agent == "sac" else (-float("inf"), bounds[1])


BEATS_RULE = ("every seed's success exceeds the better reference's by more than 2 standard "
              "errors of a success rate on the evaluation episodes at that rate "
              "(floor: one episode's worth)")


def beats_references(per_seed_success, refs: dict, num_eval: int) -> bool:
    """Whether the learned policy beats both references by a margin one seed's
    evaluation noise cannot reach (BEATS_RULE): p = the better reference's success,
    margin = 2 sqrt(max(p (1 - p), 1 / n) / n) for n evaluation episodes, and every
    seed above p + margin. 0.094 +- 0.094 against 0 / 0 (one seed at 0) does not."""
    p = max(refs["prior"]["success"], refs["random"]["success"])
    margin = 2.0 * float(np.sqrt(max(p * (1.0 - p), 1.0 / num_eval) / num_eval))
    return bool(min(per_seed_success) > p + margin)


def summarize(dcfg: DownstreamConfig, rows: list, refs: dict, first_chunk_s, run_dir) -> dict:
    last = rows[-1] if rows else {}
    per_seed = lambda key: ([float(last[f"{key}/s{k}"]) for k in range(dcfg.seeds)]
                            if dcfg.seeds > 1 else [float(last.get(key, np.nan))])
    # a member whose update turned non-finite (halted) counts as a failure: success and
    # subtasks 0, the episode length's timesteps; `flagged` names it with its episode
    halted = per_seed("halted") if {"halted", "halted/s0"} & set(last) else [-1.0] * dcfg.seeds
    flagged = {k: int(h) for k, h in enumerate(halted) if h >= 0}
    failed = {"success": 0.0, "subtasks": 0.0, "timesteps": float(dcfg.steps_per_episode)}
    final = {}
    for key in CURVE_KEYS:
        if key == "subtasks" and not {"eval_subtasks", "eval_subtasks/s0"} & set(last):
            continue                 # (a sweep's columns are per seed: eval_subtasks/s<k>)
        values = per_seed(f"eval_{key}")
        if key in failed:
            values = [failed[key] if k in flagged else v for k, v in enumerate(values)]
        final[key] = spread(values, ci=True)    # sample std, bootstrap 95 % CI over seeds
    # the paper's kitchen number reads as subtasks completed out of the task's 4: n x the
    # fraction the metrics carry, beside it
    n, sub = tasks.get_task(dcfg.task).num_subtasks, final.get("subtasks")
    if sub and n:
        final["subtasks_completed"] = {"mean": n * sub["mean"], "std": n * sub["std"],
                                       "ci95": [n * v for v in sub["ci95"]],
                                       "per_seed": [n * v for v in sub["per_seed"]], "of": n}
        for ref in refs.values():
            ref["subtasks_completed"] = n * ref["subtasks"]

    return {"task": dcfg.task, "agent": dcfg.agent, "seeds": dcfg.seeds,
            "episodes": int(float(last.get("episode", 0))), "eval_episodes": dcfg.num_eval,
            "final": final, "references": refs, "flagged": flagged,
            "beats_references": beats_references(final["success"]["per_seed"], refs,
                                                 dcfg.num_eval),
            "beats_rule": BEATS_RULE,
            "first_chunk_s": first_chunk_s, "device": str(jax.devices()[0]),
            "run_dir": str(run_dir) if run_dir else None}


def format_summary(summary: dict) -> str:
    if "groups" in summary:      # a population: each method's summary under its name
        return "\n".join(f"[{name}]\n" + format_summary(g)
                         for name, g in summary["groups"].items())
    f, r = summary["final"], summary["references"]
    pm = lambda d: f"{d['mean']:.3f} ± {d['std']:.3f}"
    lines = [f"DCSL downstream — {summary['agent']} on {summary['task']} "
             f"({summary['seeds']} seed(s), {summary['episodes']} episodes, {summary['device']})",
             f"  eval ({summary['eval_episodes']} fixed episodes): success {pm(f['success'])}, "
             f"timesteps {pm(f['timesteps'])}, return {pm(f['return'])}"
             + (f", subtasks {pm(f['subtasks'])}" if "subtasks" in f else ""),
             *(f"  reference {name:6s}: success {v['success']:.3f}, timesteps "
               f"{v['timesteps']:.1f}, return {v['return']:.3f}"
               + (f", subtasks {v['subtasks']:.3f}" if "subtasks" in v else "")
               for name, v in r.items()),
             f"  beats both references: {summary['beats_references']} "
             f"({summary.get('beats_rule', 'mean above both')})"]
    if summary.get("flagged"):
        lines.append("  non-finite, halted and counted as failures: " + ", ".join(
            f"seed {k} at episode {e}" for k, e in summary["flagged"].items()))
    bad = [k for k, s in enumerate(summary.get("health", {}).get("per_seed", []))
           if not s["healthy"]]
    if bad:
        lines.append(f"  unhealthy (agents/health.py): seeds {bad}")
    if summary.get("run_dir"):
        lines.append(f"  run directory: {summary['run_dir']} (config.json, metrics.csv, "
                     "checkpoints/, learning_curves.png, summary.json)")
    done = f.get("subtasks_completed")
    if done:
        lines.insert(2, f"  subtasks completed (of {done['of']}): {pm(done)}; references: "
                     + ", ".join(f"{name} {v['subtasks_completed']:.3f}"
                                 for name, v in r.items()))
    return "\n".join(lines)


def downstream(dcfg: DownstreamConfig, run_dir=None, *, skills=None,
               extract_run=None, extract_step: Optional[int] = None,
               allow_partial: bool = False, extract_cfg=None, dataset_path=None,
               data_dir=None, resume: bool = False, progress: bool = True, on_chunk=None,
               env=None, env_workers: int = 0):
    """Train dcfg.seeds seeds of the downstream agent; returns (state, summary).

    Tasks whose env has no MJX model (kitchen) and `dcfg.backend == "mujoco"` step their
    envs on the host (`env_workers` > 0: in that many processes, same results).

    Skills come from `skills` (a SkillSet; or {method: SkillSet} of one task, a population
    trained as one program whose summary holds each method's under "groups"), else the
    extraction run `extract_run` (its final checkpoint; an unfinished run only with
    `extract_step` = one of its checkpoints, or `allow_partial`: its newest), else an
    extraction with `extract_cfg` (default: the task's preset) run first into
    `<run_dir>/extract` (resumed if it is there and unfinished; reused if finished with
    the same settings) on `dataset_path` (default: the preset's generated dataset, cached
    in `data_dir`). config.json records them under "extraction" (extraction/provenance.py;
    a population: each method's record under its name), and a resume with other skills
    is refused."""
    run_dir = Path(run_dir) if run_dir is not None else None
    if run_dir is not None and resume and not (run_dir / "config.json").exists():
        raise RunDirError(f"{run_dir}: nothing to resume (no config.json)")
    if run_dir is not None and not resume:   # before an extraction runs
        check_fresh(run_dir, RUN_FILES, keep=(EXTRACT_DIR,))
    if dcfg.devices is not None:   # a device count that cannot work fails before extraction
        sharding.check_even(dcfg.seeds, sharding.seed_mesh(dcfg.devices))
    if env is None:                # so does streaming on host envs
        check_stream_envs(dcfg)
    if skills is None:
        skills, record = _skills(dcfg, run_dir, extract_run, extract_step, allow_partial,
                                 extract_cfg, progress,
                                 dict(dataset_path=dataset_path, data_dir=data_dir))
    elif isinstance(skills, dict):
        record = {name: skills_record(one) for name, one in skills.items()}
    else:
        record = skills_record(skills)
    for one in (skills.values() if isinstance(skills, dict) else [skills]):
        check_skills(one, dcfg)
    stage = with_skills_record(make_stage(dcfg, skills, env, env_workers), record)
    stage = dataclasses.replace(stage, inputs=provenance_inputs(stage.config_json, skills,
                                                                record))
    state, summary = run(stage, run_dir, resume=resume, progress=progress, on_chunk=on_chunk,
                         keep=(EXTRACT_DIR,))
    if run_dir:
        (run_dir / "summary.txt").write_text(format_summary(summary) + "\n")
    return state, summary


def with_skills_record(stage: Stage, record: dict) -> Stage:
    """The stage with the skills' record under "extraction" in its config.json, which a
    resume compares (but for where the extraction run lies, and `select_seed`, which no
    run reads: a run saved before that field resumes; settings renamed since are read
    under their new names, config.upgrade_config)."""
    def read_config(text):
        raw = upgrade_config(json.loads(text))
        raw.pop("select_seed", None)
        if "extraction" in raw:
            raw["extraction"] = record_identity(raw["extraction"])
        return raw
    config = {**json.loads(stage.config_json), "extraction": record}
    return dataclasses.replace(stage, config_json=json.dumps(config, indent=2, sort_keys=True),
                               read_config=read_config, recorded=("extraction",))


def provenance_inputs(config_json: str, skills, record: dict) -> dict:
    """The provenance inputs (runner.Stage.inputs) of a downstream run on `skills` (a
    SkillSet, or a population's {method: SkillSet}) with their `record`: its config.json
    and the skills' extraction Config as the configs, the skills' fingerprint and that of
    the dataset their run recorded (None for skills handed over in memory); a
    population's per method."""
    several = isinstance(skills, dict)
    groups, records = (skills, record) if several else ({"": skills}, {"": record})
    extract = {name: json.loads(one.cfg.to_json()) for name, one in groups.items()}
    data = {name: recorded_dataset(one["run"]) for name, one in records.items()}
    missing = ({"dataset_fingerprint": "the skills' extraction run records no dataset "
                "(skills handed over in memory, or a run from before the record)"}
               if None in data.values() else None)
    own = (lambda per_method: per_method) if several else (lambda per_method: per_method[""])
    return {"configs": {"extract": own(extract), "downstream": json.loads(config_json)},
            "dataset": own(data), "skills": provenance.skills_fingerprint(record),
            "missing": missing}


def check_skills(skills: SkillSet, dcfg) -> None:
    """Raise ValueError unless the skills fit the task: the observation dims they read,
    the action dims they emit and the termination dims they end on are the task's; and
    unless a flat policy (BC: skill_encoder "none", z ignored) runs without skill-level
    updates, which could not change what it does (its method row: --method bc)."""
    task = dcfg.task
    want, have = get_config(task), skills.cfg
    if have.model.skill_encoder == "none" and dcfg.updates_per_episode > 0:
        raise ValueError("the skills are a flat policy (skill_encoder 'none', BC): no skill "
                         "choice changes what it does, so there is nothing to train; run it "
                         "with --method bc (evaluation only)")
    fields = ("obs_dim", "action_dim", "termination_dims")    # of Config.data
    if any(getattr(want.data, f) != getattr(have.data, f) for f in fields):
        show = lambda c: ", ".join(f"{f} {getattr(c.data, f)}" for f in fields)
        raise ValueError(f"the skills (extracted for {have.data.env}: {show(have)}) do not fit "
                         f"task {task} ({show(want)}); extract skills on {task}'s data")


def _skills(dcfg, run_dir, extract_run, extract_step, allow_partial, extract_cfg, progress,
            data):
    """(skills, record) of the extraction run named, or of `<run_dir>/extract`."""
    if extract_run is not None:
        return load_skills(extract_run, extract_step, allow_partial)
    if extract_step is not None or allow_partial:
        raise ValueError("--extract-step and --allow-partial pick a checkpoint of the "
                         "--extract-run named; without one the extraction runs to its end")
    cfg = extract_cfg or get_config(dcfg.task)
    target = run_dir / EXTRACT_DIR if run_dir is not None else None
    if target is not None and (target / "summary.json").exists():
        check_reusable(target, cfg, data["dataset_path"])
        return load_skills(target)
    again = target is not None and (target / "config.json").exists()
    state, _ = extract(cfg, target, resume=again, progress=progress, **data)
    skills = SkillSet.from_state(cfg, state)
    return skills, skills_record(skills, target, cfg.train.steps if target else None)


__all__ = ["make_stage", "downstream", "with_skills_record", "provenance_inputs", "summarize",
           "format_summary", "check_skills", "beats_references", "BEATS_RULE"]
