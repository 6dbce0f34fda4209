"""dcsl_jax/paper/row.py: a task's methods x seeds as ONE downstream population (MJX
pointmaze at tiny sizes). Member k of the row equals the single cell of its method and
seed bit for bit; a row killed with SIGKILL resumes to the same end; each method gets its
result file and its skills alone, which load anywhere.

The runs compared bit for bit are subprocesses with XLA:CPU's default fusion emitters.
The suite's (and the CLI's) MJX workaround turns them off (dcsl_jax/xla_flags.py), and
the older emitters' loops round differently at another batch size: there the row's members
and the single cells agree to ~1e-7 relative (measured), not in every bit."""
import json
import os
import shutil
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from dcsl_jax import checkpoint as ckpt
from dcsl_jax.extraction.skillset import SkillSet
from dcsl_jax.paper import row as paper_row

ROOT = Path(__file__).resolve().parents[2]
ROW = ("-m", "dcsl_jax", "paper", "row")   # the row as `make paper` runs it

TASK, METHODS = "pointmaze-medium", ("dcsl", "spirl")
EXTRACT = {"model.hidden": 16, "model.rep_hidden": 8, "model.state_latent": 8, "train.batch_size": 8,
           "data.generator_episodes": 12, "relabel.relabel_every": 10, "train.scan_steps": 10,
           "train.checkpoint_every": 10}
DOWNSTREAM = {"num_envs": 4, "eval_every": 4, "eval_episodes": 4, "episode_length": 30,
              "updates_per_episode": 1, "buffer_capacity": 256, "sac.batch_size": 8,
              "sac.critic_hidden": 16, "collect": "stream", "backend": "mjx"}
EPISODES = 12                      # three chunks: a kill after the second has one to redo


def _flags(flag: str, settings: dict) -> list:
    return [a for k, v in settings.items() for a in (flag, f"{k}={v!r}")]


def _argv(work: Path, out: Path) -> list:
    return ["--task", TASK, "--methods", ",".join(METHODS), "--seeds", "2",
            "--episodes", str(EPISODES), "--extract-steps", "20",
            *_flags("--extract-set", EXTRACT), *_flags("--set", DOWNSTREAM),
            "--work", str(work), "--out", str(out), "--usage-episodes", "0"]


def _default_emitters() -> dict:
    """This process's environment (its compilation cache included) with XLA's default CPU
    fusion emitters: the workaround's flag taken out of XLA_FLAGS, and not added again."""
    from dcsl_jax.xla_flags import FLAG
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if f != FLAG)
    return {**os.environ, "XLA_FLAGS": flags, "DCSL_XLA_CPU_FUSION_EMITTERS": "1"}


def _python(*args, **kw):
    return subprocess.Popen([sys.executable, *map(str, args)], cwd=ROOT,
                            env=_default_emitters(), **kw)


def _row(work: Path, out: Path) -> None:
    assert _python(*ROW, *_argv(work, out)).wait() == 0


def _population(work: Path) -> Path:
    return work / f"{TASK}-sac" / "downstream" / "-".join(METHODS)


def _final_state(run: Path) -> dict:
    return ckpt.load_tree(run / "checkpoints")


@pytest.fixture(scope="module")
def row(tmp_path_factory):
    work, out = tmp_path_factory.mktemp("work"), tmp_path_factory.mktemp("out")
    _row(work, out)
    return work, out


def test_each_method_has_its_result_and_its_skills(row, tmp_path):
    work, out = row
    for m in METHODS:
        result = json.loads((out / f"{TASK}-{m}-sac.json").read_text())
        assert result["complete"] and result["row"]["methods"] == list(METHODS)
        assert len(result["summary"]["final"]["success"]["per_seed"]) == 2
        assert set(result["summary"]["references"]) == {"prior", "random"}
        assert result["curves"][-1]["episode"] == EPISODES
        assert "eval_success/s1" in result["curves"][-1]            # its own columns
        with tarfile.open(out / f"{TASK}-{m}-skills.tgz") as tar:
            tar.extractall(tmp_path)
        alone = SkillSet.load(tmp_path / f"{TASK}-{m}-skills")
        full = SkillSet.load(work / f"{TASK}-sac" / "extract" / m)
        obs = np.linspace(-1, 1, 8, dtype=np.float32).reshape(2, 4)
        np.testing.assert_array_equal(alone.prior(obs)[0], full.prior(obs)[0])
        assert alone.cfg == full.cfg
    assert (out / f"{TASK}-spirl-sac-curves.png").stat().st_size > 5_000


def test_member_k_of_the_row_is_the_single_cell_bit_for_bit(row, tmp_path):
    """SPiRL beside DCSL: other execution (fixed H = 10, no target), its own cap; in the
    row its seeds are members 2 and 3."""
    work, _ = row
    cli = _python("-m", "dcsl_jax", "downstream", "--env", TASK, "--method", "spirl",
                  "--extract-run", work / f"{TASK}-sac" / "extract" / "spirl",
                  "--run", tmp_path / "single", "--seeds", 2, "--episodes", EPISODES,
                  "--no-progress", *_flags("--set", DOWNSTREAM))
    assert cli.wait() == 0
    single, pop = _final_state(tmp_path / "single"), _final_state(_population(work))
    flat = lambda tree: dict(jax.tree_util.tree_flatten_with_path(tree)[0])
    single, pop = flat(single), flat(pop)
    assert single.keys() == pop.keys()
    for path, a in single.items():
        b = np.asarray(pop[path])[2:4]
        if "skill_hist" in jax.tree_util.keystr(path):   # the row's bins reach DCSL's cap 30
            assert not b[..., a.shape[-1]:].any()
            b = b[..., :a.shape[-1]]
        np.testing.assert_array_equal(np.asarray(a), b, err_msg=jax.tree_util.keystr(path))
    mine = json.loads((tmp_path / "single" / "summary.json").read_text())
    theirs = json.loads((_population(work) / "summary.json").read_text())["groups"]["spirl"]
    assert mine["final"] == theirs["final"] and mine["references"] == theirs["references"]


def test_a_cut_then_killed_row_resumes_to_the_same_end(row, tmp_path):
    """A deadline cut (exit 3, its result file says incomplete), then a resumed run killed
    with SIGKILL after its next checkpoint, then --resume: the same final state as the
    uninterrupted row; the finished extractions are loaded, not rerun."""
    work, _ = row
    cut, out = tmp_path / "work", tmp_path / "out"
    shutil.copytree(work / "data", cut / "data")
    shutil.copytree(work / f"{TASK}-sac" / "extract", cut / f"{TASK}-sac" / "extract")
    argv = [*ROW, *_argv(cut, out), "--resume"]
    assert _python(*argv, "--deadline-s", 0).wait() == paper_row.CUT
    result = json.loads((out / f"{TASK}-dcsl-sac.json").read_text())
    assert result["complete"] is False and result["summary"] is None
    assert result["timings"]["extract_s"] == 0.0          # the finished extraction was loaded
    checkpoints = _population(cut) / "checkpoints"
    assert sorted(p.name for p in checkpoints.iterdir() if p.name.isdigit()) == ["4"]
    proc = _python(*argv)
    deadline = time.time() + 600
    while not (checkpoints / "8").is_dir() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.2)
    proc.kill()                                          # SIGKILL: nothing gets to clean up
    proc.wait()
    assert not (_population(cut) / "summary.json").exists()
    assert _python(*argv).wait() == 0
    assert json.loads((out / f"{TASK}-dcsl-sac.json").read_text())["complete"]
    a, b = _final_state(_population(work)), _final_state(_population(cut))
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_extractions_in_processes_of_their_own_are_the_rows(row, tmp_path):
    """--extract-jobs 2 --extract-only: both methods extracted at once, each by a process
    of its own, end in the same checkpoints as the row's serial extractions, and each
    process writes its method's skills archive."""
    work, _ = row
    apart, out = tmp_path / "work", tmp_path / "out"
    shutil.copytree(work / "data", apart / "data")
    argv = [*ROW, *_argv(apart, out), "--resume",
            "--extract-jobs", 2, "--extract-only"]
    assert _python(*argv).wait() == 0
    assert not (apart / f"{TASK}-sac" / "downstream").exists()
    for m in METHODS:
        assert (out / f"{TASK}-{m}-skills.tgz").stat().st_size > 1_000
        a = ckpt.load_tree(work / f"{TASK}-sac" / "extract" / m / "checkpoints")
        b = ckpt.load_tree(apart / f"{TASK}-sac" / "extract" / m / "checkpoints")
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))



def test_methods_that_differ_in_the_length_rule_extract_as_one_program(row, tmp_path):
    """DCSL and DCSL w/o relabel: one variants run (extract/dcsl+dcsl-norelabel/, a folder
    per method, extraction/dcsl/variants.py), each method's skills archived; its DCSL
    member ends where the row's own DCSL extraction does. --separate-extractions and
    methods of other models keep their own runs."""
    from dcsl_jax.presets import get_config
    cfgs = {m: get_config("pickplace-rp", method=m) for m in paper_row.ROW_METHODS["sac"]}
    assert paper_row.extract_groups(cfgs, list(cfgs)) == [
        ["dcsl", "dcsl-norelabel"], ["spirl"], ["skimo"], ["bc"]]
    assert paper_row.extract_groups(cfgs, list(cfgs), share=False) == [[m] for m in cfgs]
    work, _ = row
    shared, out = tmp_path / "work", tmp_path / "out"
    shutil.copytree(work / "data", shared / "data")
    argv = list(map(str, _argv(shared, out)))
    argv[argv.index("--methods") + 1] = "dcsl,dcsl-norelabel"
    assert paper_row.main([*argv, "--resume", "--extract-only"]) == 0
    extract = shared / f"{TASK}-sac" / "extract"
    assert sorted(p.name for p in extract.iterdir()) == ["dcsl+dcsl-norelabel"]
    for m in ("dcsl", "dcsl-norelabel"):
        assert paper_row.finished_dir(shared / f"{TASK}-sac", m) == \
            extract / "dcsl+dcsl-norelabel" / m
        assert (out / f"{TASK}-{m}-skills.tgz").stat().st_size > 1_000
    mine = ckpt.load_tree(extract / "dcsl+dcsl-norelabel" / "checkpoints")
    theirs = ckpt.load_tree(work / f"{TASK}-sac" / "extract" / "dcsl" / "checkpoints")
    np.testing.assert_array_equal(np.asarray(mine["lengths"])[0], theirs["lengths"])
    assert (np.asarray(mine["lengths"])[1][np.asarray(mine["lengths"])[1] <= 10] == 10).all()


def test_skills_archives_stand_for_their_extractions(row, tmp_path):
    """--skills <an earlier row's --out>: each method's archive is unpacked as its finished
    extraction on a fresh --work (no dataset made, no training step run) and loads as the
    same skills; an archive made with another config is refused with nothing unpacked."""
    work, out = row
    fresh, again = tmp_path / "work", tmp_path / "out"
    assert paper_row.main([*map(str, _argv(fresh, again)), "--skills", str(out),
                           "--extract-only"]) == 0
    assert not (fresh / "data").exists()
    obs = np.linspace(-1, 1, 8, dtype=np.float32).reshape(2, 4)
    for m in METHODS:
        seeded = fresh / f"{TASK}-sac" / "extract" / m
        assert not (seeded / "metrics.csv").exists()
        ran = SkillSet.load(work / f"{TASK}-sac" / "extract" / m)
        np.testing.assert_array_equal(SkillSet.load(seeded).prior(obs)[0], ran.prior(obs)[0])
        name = f"{TASK}-{m}-skills.tgz"     # the archive passed on as it came
        assert (again / name).read_bytes() == (out / name).read_bytes()
    other = tmp_path / "other"
    argv = [*map(str, _argv(other, tmp_path / "out2")), "--skills", str(out)]
    argv[argv.index("--extract-steps") + 1] = "30"
    with pytest.raises(SystemExit, match=r"another config: steps=20 \(row: 30\)"):
        paper_row.main(argv)
    assert not (other / f"{TASK}-sac" / "extract").exists()
