"""A paper row's extraction phase (paper/row.py): which methods extract together (one
variants program for methods that differ only in the length rule), each extraction's run
folder under --work (a finished one loaded, a cut one continued), the extractions side by
side in processes of their own (--extract-jobs), committed skills archives standing for
extractions (--skills, refused where their config is not the row's), and each method's
skills archive written into --out."""
from __future__ import annotations

import json
import os
import shutil
import sys
import tarfile
import time
from pathlib import Path


def finished_dir(work: Path, method: str):
    """The folder of `method`'s finished extraction (summary.json written): its own run
    work/extract/<method>, or its member folder in a shared program's run
    work/extract/<group>/<method>; None when it has not finished."""
    root = work / "extract"
    for folder in [root / method, *sorted(root.glob(f"*/{method}"))]:
        if (folder / "summary.json").exists():
            return folder
    return None


def extract_groups(cfgs: dict, methods: list, share: bool = True) -> list:
    """`methods` in groups that extract as one program: with `share`, those whose configs
    differ only in the length rule and the seed (variants.program_differences), in
    method order; else each alone."""
    from dcsl_jax.extraction.dcsl.variants import program_differences
    groups = []
    for m in methods:
        for group in groups if share else ():
            if not program_differences([cfgs[group[0]], cfgs[m]]):
                group.append(m)
                break
        else:
            groups.append([m])
    return groups


def extract_group(cfgs: dict, group: list, work: Path, dataset, resume: bool) -> float:
    """Run (or, with resume, continue) the extraction of `group`: one method's run in
    work/extract/<m>, or several as one variants run in work/extract/<m1>+<m2>+...;
    returns its seconds."""
    from dcsl_jax.extraction.stage import extract
    t0 = time.perf_counter()
    run = work / "extract" / "+".join(group)
    again = resume and (run / "config.json").exists()
    if len(group) == 1:
        extract(cfgs[group[0]], run, dataset=dataset, resume=again, progress=False)
    else:
        extract(None, run, variants={m: cfgs[m] for m in group}, dataset=dataset,
                resume=again, progress=False)
    return time.perf_counter() - t0


def load_extraction(work: Path, method: str):
    """(SkillSet, the extraction's summary) of `method`'s finished extraction."""
    from dcsl_jax.extraction.skillset import SkillSet
    folder = finished_dir(work, method)
    return SkillSet.load(folder), json.loads((folder / "summary.json").read_text())


def seed_extractions(archives: Path, task: str, cfgs: dict, work: Path) -> dict:
    """Unpack `<archives>/<task>-<method>-skills.tgz` as method's finished extraction
    (work/extract/<method>: config.json, the skills' checkpoint, summary.json), for each
    method whose extraction has not finished; returns {method: archive} of those used.
    An archive made with another config than the row's is refused before anything is
    unpacked, since its skills would stand for a run this row does not describe."""
    from dcsl_jax.config import flat_fields
    found = {m: archives / f"{task}-{m}-skills.tgz" for m in cfgs}
    found = {m: a for m, a in found.items() if a.exists() and finished_dir(work, m) is None}
    for m, archive in found.items():
        with tarfile.open(archive) as tar:
            member = tar.getmember(f"{task}-{m}-skills/config.json")
            theirs = flat_fields(json.loads(tar.extractfile(member).read()))
        mine = flat_fields(json.loads(cfgs[m].to_json()))
        differ = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
        if differ:
            raise SystemExit(f"error: {archive} was extracted with another config: "
                             + ", ".join(f"{k}={theirs.get(k)!r} (row: {mine.get(k)!r})"
                                         for k in differ))
    for m, archive in found.items():
        dest = work / "extract" / m
        shutil.rmtree(dest, ignore_errors=True)           # a cut run of the same config
        part = dest.with_name(dest.name + ".part")
        shutil.rmtree(part, ignore_errors=True)
        with tarfile.open(archive) as tar:
            tar.extractall(part, filter="data")
        (part / f"{task}-{m}-skills").rename(dest)
        shutil.rmtree(part)
    return found


def extract_apart(args, groups: list, jobs: int) -> dict:
    """The extractions of `groups` (extract_groups), `jobs` at once, each by this script in
    a process of its own (--methods <its methods> --extract-only --resume, so none clears
    the others' folders); returns {method: its process's seconds}. One extraction's
    small programs leave a GPU idle between kernels, and processes sharing a GPU fill
    those gaps (three cells at once ran at 1.5x the cells per hour, docs/benchmarks.md).
    The results are those of the serial path (the same run folders and programs); the
    row then loads them."""
    import subprocess
    from concurrent.futures import ThreadPoolExecutor
    base = [sys.executable, "-m", "dcsl_jax", "paper", "row", "--task", args.task,
            "--agent", args.agent, "--out", str(args.out), "--work", str(args.work),
            "--extract-steps", str(args.extract_steps), "--extract-only", "--resume",
            "--extract-jobs", "1",
            *(["--separate-extractions"] if args.separate_extractions else []),
            *[a for k, v in args.extract_set for a in ("--extract-set", f"{k}={v!r}")],
            *(["--generator-backend", args.generator_backend] if args.generator_backend
              else [])]

    # the children import this package from where this file lies, whatever their cwd
    root = str(Path(__file__).resolve().parents[2])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [root, *filter(None, [os.environ.get("PYTHONPATH")])])}

    def one(group):
        t0 = time.perf_counter()
        rc = subprocess.run([*base, "--methods", ",".join(group)], env=env).returncode
        return group, rc, time.perf_counter() - t0

    with ThreadPoolExecutor(jobs) as pool:
        done = list(pool.map(one, groups))
    failed = [f"{'+'.join(g)} (exit {rc})" for g, rc, _ in done if rc]
    if failed:
        raise SystemExit(f"error: extraction failed: {', '.join(failed)}")
    return {m: seconds for group, _, seconds in done for m in group}


def export_skills(skills, summary, out: Path, name: str, work: Path) -> None:
    """`<out>/<name>-skills.tgz`: the skills alone (SkillSet.save), a few MB. Written
    under a temporary name and renamed, so a reader (the GPU queue collects them while
    the row runs) sees the whole archive or none."""
    folder = work / "skills" / name
    shutil.rmtree(folder, ignore_errors=True)
    skills.save(folder, step=skills.cfg.train.steps, summary=summary)
    final = out / f"{name}-skills.tgz"
    part = final.with_name(final.name + ".part")
    with tarfile.open(part, "w:gz") as tar:
        tar.add(folder, arcname=f"{name}-skills")
    part.replace(final)


def copy_archive(archive: Path, out: Path) -> None:
    """`archive` into `out` under its name (nothing to do when it lies there), written
    under a temporary name and renamed like export_skills' archives."""
    final = out / archive.name
    if final.exists() and final.samefile(archive):
        return
    part = final.with_name(final.name + ".part")
    shutil.copyfile(archive, part)
    part.replace(final)
