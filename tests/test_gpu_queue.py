"""tools/gpu/gpu_queue.sh, the GPU machine's queue of paper rows, on the CPU with a fake
`python -m dcsl_jax paper row`: it runs detached from its own copy of the tree (the tree laid
anew mid-run does not stop it), collects what finished in bounded calls, resumes a cut
cell at the next start, and does nothing where no queue was started."""
import os
import shutil
import subprocess
import tarfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# writes one result file and one skills archive per method; a cell whose task starts with
# "cut" exits 3 (a deadline cut) unless resumed; every call is logged
FAKE_ROW = '''
import argparse, json, os, pathlib, sys, time
assert sys.argv[1:3] == ["paper", "row"], sys.argv
p = argparse.ArgumentParser()
for a in ("--task", "--methods", "--agent", "--out", "--work"):
    p.add_argument(a)
p.add_argument("--resume", action="store_true")
args, rest = p.parse_known_args(sys.argv[3:])
with open(os.environ["FAKE_LOG"], "a") as f:
    f.write(json.dumps({"task": args.task, "resume": args.resume, "rest": rest}) + "\\n")
time.sleep(float(os.environ.get("FAKE_SLEEP", "0")))
out = pathlib.Path(args.out)
for m in args.methods.split(","):
    (out / f"{args.task}-{m}-{args.agent}.json").write_text(json.dumps({"method": m}))
    (out / f"{args.task}-{m}-skills.tgz").write_bytes(b"skills")
sys.exit(3 if args.task.startswith("cut") and not args.resume else 0)
'''


def _tree(path: Path) -> Path:
    """A repo tree as a device call lays it: the queue script and a fake package whose
    `python -m dcsl_jax` is the fake row."""
    (path / "tools" / "gpu").mkdir(parents=True)
    (path / "dcsl_jax").mkdir()
    shutil.copy(ROOT / "tools" / "gpu" / "gpu_queue.sh", path / "tools" / "gpu")
    (path / "dcsl_jax" / "__init__.py").write_text("")
    (path / "dcsl_jax" / "__main__.py").write_text(FAKE_ROW)
    return path


def _queue(repo: Path, env: dict, *args, out: Path):
    out.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(["bash", "tools/gpu/gpu_queue.sh", *args], cwd=repo, env={**env, "OUT": str(out)},
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return done.stdout, sorted(p.name for p in out.iterdir())


@pytest.fixture
def setup(tmp_path):
    env = {**os.environ, "QUEUE_DIR": str(tmp_path / "q"), "QUEUE_SETUP": "none",
           "QUEUE_PYTHON": "python3", "FAKE_LOG": str(tmp_path / "calls.jsonl"),
           "QUEUE_WAIT": "60"}
    return tmp_path, env


def _calls(tmp_path):
    import json
    return [json.loads(line) for line in (tmp_path / "calls.jsonl").read_text().splitlines()]


def test_queue_outlives_the_tree_collects_and_resumes_a_cut_cell(setup):
    tmp, env = setup
    repo = _tree(tmp / "repo")
    said, files = _queue(repo, {**env, "QUEUE_WAIT": "0", "FAKE_SLEEP": "3"}, "start",
                         "rowA:m1,m2:sac cutB:m3:sac", out=tmp / "out0")
    assert "queue started" in said and "queue running" in said
    # the next device call lays the tree anew while the first cell runs
    shutil.rmtree(repo)
    repo = _tree(tmp / "repo")
    said, files = _queue(repo, env, "collect", out=tmp / "out1")
    assert "queue not running" in said and "end cutB:m3:sac rc=3" in said
    assert "rowA-sac-m1.m2.tgz" in files                    # the finished cell's results
    assert {"rowA-m1-skills.tgz", "rowA-m2-skills.tgz", "queue.log"} <= set(files)
    # the cut cell is not done, but its skills are final: they come back already
    assert [f for f in files if f.startswith("cutB")] == ["cutB-m3-skills.tgz"]
    with tarfile.open(tmp / "out1" / "partial.tgz") as tar:   # the cut cell's JSON so far
        assert "results/cutB-sac-m3/cutB-m3-sac.json" in tar.getnames()
    with tarfile.open(tmp / "out1" / "rowA-sac-m1.m2.tgz") as tar:
        names = tar.getnames()
    assert "rowA-sac-m1.m2/rowA-m1-sac.json" in names
    assert not any(n.endswith("-skills.tgz") for n in names)  # those come as files of their own
    # nothing new: a collect sends nothing twice
    said, files = _queue(repo, env, "collect", out=tmp / "out2")
    assert "sent 0 file(s)" in said and not any(f.endswith("skills.tgz") for f in files)
    # a new start reruns only the cut cell, resumed
    said, files = _queue(repo, env, "start", out=tmp / "out3")
    assert "cutB-sac-m3.tgz" in files and "cutB-m3-skills.tgz" not in files  # sent once
    calls = _calls(tmp)
    assert [(c["task"], c["resume"]) for c in calls] == [("rowA", False), ("cutB", False),
                                                         ("cutB", True)]
    assert calls[0]["rest"] == ["--gpu"]


def test_a_start_while_the_queue_runs_only_collects(setup):
    tmp, env = setup
    repo = _tree(tmp / "repo")
    _queue(repo, {**env, "QUEUE_WAIT": "0", "FAKE_SLEEP": "4"}, "start", "rowA:m1:sac",
           out=tmp / "out0")
    said, _ = _queue(repo, {**env, "QUEUE_WAIT": "0"}, "start", "other:m9:sac",
                     out=tmp / "out1")
    assert "already running" in said
    _queue(repo, env, "collect", out=tmp / "out2")
    assert [c["task"] for c in _calls(tmp)] == ["rowA"]


def test_collect_sends_at_most_six_files_a_call(setup):
    tmp, env = setup
    repo = _tree(tmp / "repo")
    methods = ",".join(f"m{k}" for k in range(7))
    _, first = _queue(repo, env, "start", f"rowA:{methods}:sac", out=tmp / "out0")
    _, second = _queue(repo, env, "collect", out=tmp / "out1")
    sent = [f for f in first + second if f not in ("queue.log", "partial.tgz")]
    assert len([f for f in first if f not in ("queue.log", "partial.tgz")]) == 6
    assert sorted(sent) == sorted(["rowA-sac-" + methods.replace(",", ".") + ".tgz"]
                                  + [f"rowA-m{k}-skills.tgz" for k in range(7)])


def test_collect_without_a_queue_does_nothing(setup):
    tmp, env = setup
    said, files = _queue(_tree(tmp / "repo"), env, "collect", out=tmp / "out")
    assert "no queue on this machine" in said and files == []
    assert not (tmp / "q").exists()


def test_committed_skills_archives_reach_every_cell(setup):
    """A tree holding artifacts/skills (archives an earlier lease sent back) runs each
    cell with --skills on that folder; a tree without it, without."""
    tmp, env = setup
    repo = _tree(tmp / "repo")
    (repo / "artifacts" / "skills").mkdir(parents=True)
    _queue(repo, env, "start", "rowA:m1:sac", out=tmp / "out0")
    shutil.rmtree(tmp / "q")
    shutil.rmtree(repo / "artifacts")
    _queue(repo, env, "start", "rowB:m1:sac", out=tmp / "out1")
    assert [c["rest"] for c in _calls(tmp)] == [
        ["--skills", "artifacts/skills", "--gpu"], ["--gpu"]]


def test_start_refuses_a_machine_without_the_packages(setup):
    """No QUEUE_SETUP, no .whl in the tree, and a python that cannot import the packages:
    the start says what to carry and starts nothing (no queue, no cell run)."""
    tmp, env = setup
    repo = _tree(tmp / "repo")
    env = {k: v for k, v in env.items() if k != "QUEUE_SETUP"}
    done = subprocess.run(["bash", "tools/gpu/gpu_queue.sh", "start", "rowA:m1:sac"], cwd=repo,
                          env={**env, "QUEUE_PYTHON": "false", "OUT": str(tmp / "out")},
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and ".whl" in done.stderr
    assert not (tmp / "q").exists() and not (tmp / "calls.jsonl").exists()
