"""Result files can be traced to the code and inputs that made them (dcsl_jax/provenance.py):
a run's summary.json holds the commit, whether the tree was dirty, the machine, the configs
and the dataset's and skills' fingerprints; a copy of the tree without .git takes its
commit from DCSL_COMMIT or the stamp file, or says why it has none; dcsl_jax/paper/tables.py refuses
a cell without provenance, and shows the committed cells from before it apart. The
studies that pick settings evaluate on `select_seed`."""
import dataclasses
import importlib
import json
import shutil
import subprocess
import sys
import types
from pathlib import Path

import jax
import numpy as np
import pytest

from dcsl_jax import provenance as prov
from dcsl_jax.agents.config import DownstreamConfig
from dcsl_jax.extraction.provenance import skills_record
from dcsl_jax.extraction.skillset import SkillSet
from tests.helpers import TINY_DOWNSTREAM, tiny_config
from tests.reliability.common import RUN

from dcsl_jax.paper import tables as paper_tables

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
sys.path.insert(0, str(ROOT / "experiments" / "archive"))

PAPER = ROOT / "docs" / "bench_results" / "paper"


def _git(root, *args) -> str:
    return subprocess.run(["git", "-C", str(root), "-c", "user.name=t", "-c", "user.email=t@t",
                           *args], capture_output=True, text=True, check=True).stdout


def _this_checkout() -> tuple[str, bool]:
    changes = [line for line in _git(ROOT, "status", "--porcelain").splitlines()
               if line[3:] != prov.STAMP]
    return _git(ROOT, "rev-parse", "HEAD").strip(), bool(changes)


@pytest.fixture(scope="module")
def runs(tmp_path_factory, dataset):
    """A finished tiny extraction and a tiny downstream run on its skills."""
    from dcsl_jax.agents.stage import downstream
    from dcsl_jax.extraction.stage import extract
    tmp = tmp_path_factory.mktemp("provenance_runs")
    extract(tiny_config(**RUN), tmp / "extract", dataset=dataset, progress=False)
    dcfg = DownstreamConfig.for_task("pointmaze-medium", **TINY_DOWNSTREAM, backend="mujoco")
    downstream(dcfg, tmp / "downstream", extract_run=tmp / "extract", progress=False)
    return tmp


def test_a_runs_summary_records_the_commit_the_machine_and_its_inputs(runs, dataset):
    from dcsl_jax.data.provenance import dataset_fingerprint
    from dcsl_jax.extraction.provenance import load_skills
    commit, dirty = _this_checkout()
    read = lambda *p: json.loads(runs.joinpath(*p).read_text())
    ex, down = read("extract", "summary.json"), read("downstream", "summary.json")
    for block in (ex["provenance"], down["provenance"]):
        assert block["code"]["commit"] == commit and block["code"]["dirty"] is dirty
        assert block["code"]["source"] == "git"
        assert block["code"]["source_fingerprint"] == prov.source_fingerprint(ROOT)
        assert block["machine"]["device"] == str(jax.devices()[0])
        assert block["machine"]["versions"]["jax"] == jax.__version__
        assert {"jaxlib", "mujoco", "mujoco-mjx", "flax"} <= set(block["machine"]["versions"])
        assert block["machine"]["python"] == sys.version.split()[0]
    # the extraction: its whole config.json, the dataset it trained on
    block = ex["provenance"]
    assert block["configs"] == {"extract": read("extract", "config.json")}
    assert block["dataset_fingerprint"] == dataset_fingerprint(dataset) \
        == read("extract", "config.json")["dataset"]["fingerprint"]
    # downstream: both configs, the skills it ran and the dataset they came from
    block = down["provenance"]
    skills, record = load_skills(runs / "extract")
    assert block["configs"]["downstream"] == read("downstream", "config.json")
    assert block["configs"]["extract"] == json.loads(skills.cfg.to_json())
    assert block["skills_fingerprint"] == prov.skills_fingerprint(record)
    assert block["dataset_fingerprint"] == dataset_fingerprint(dataset)


def test_the_skills_fingerprint_is_stable_and_changes_with_any_leaf_or_the_config(cfg, params):
    """Every leaf of the networks downstream reads (DOWNSTREAM_NETS) changes it, the
    extraction-only networks (the skill encoder, the contrastive heads) do not."""
    from dcsl_jax.extraction.skillset import DOWNSTREAM_NETS
    skills = SkillSet(params=params, cfg=cfg)
    again = SkillSet(params=jax.tree_util.tree_map(np.array, params), cfg=cfg)
    fp = prov.skills_fingerprint(skills_record(skills))
    assert fp.startswith("blake2b-128:") and fp == prov.skills_fingerprint(skills_record(again))
    paths, tree = jax.tree_util.tree_flatten_with_path(params)
    read = [path[1].key in DOWNSTREAM_NETS for path, _ in paths]
    assert any(read) and not all(read)
    for k in range(len(paths)):
        changed = [np.array(x) for _, x in paths]
        changed[k].flat[0] += 1e-6
        other = SkillSet(params=jax.tree_util.tree_unflatten(tree, changed), cfg=cfg)
        assert (prov.skills_fingerprint(skills_record(other)) != fp) == read[k]
    other_cfg = cfg.replace(train=dict(seed=cfg.train.seed + 1))
    assert prov.skills_fingerprint(skills_record(SkillSet(params=params, cfg=other_cfg))) != fp
    population = prov.skills_fingerprint({"a": skills_record(skills)})
    assert population == {"a": fp}


def _checkout(tmp_path: Path) -> Path:
    """A git checkout of two source files, committed."""
    root = tmp_path / "tree"
    (root / "dcsl_jax").mkdir(parents=True)
    (root / "dcsl_jax" / "a.py").write_text("x = 1\n")
    (root / "pyproject.toml").write_text("[project]\n")
    _git(root, "init", "-q")
    _git(root, "add", ".")
    _git(root, "commit", "-q", "-m", "c")
    return root


def test_the_commit_comes_from_git_else_the_environment_else_the_stamp_else_a_reason(tmp_path):
    root = _checkout(tmp_path)
    head = _git(root, "rev-parse", "HEAD").strip()
    clean = prov.read_code(root, env={})
    assert clean == {"commit": head, "dirty": False, "source": "git",
                     "source_fingerprint": prov.source_fingerprint(root)}
    prov.stamp(root)                          # not a change of the tree
    assert prov.read_code(root, env={})["dirty"] is False
    (root / "dcsl_jax" / "a.py").write_text("x = 2\n")
    dirty = prov.read_code(root, env={})
    assert dirty["dirty"] is True and dirty["source_fingerprint"] != clean["source_fingerprint"]
    (root / "dcsl_jax" / "a.py").write_text("x = 1\n")
    # the tree copied without .git (as the device and the GPU queue get it)
    copy = tmp_path / "copy"
    shutil.copytree(root, copy, ignore=shutil.ignore_patterns(".git"))
    stamped = prov.read_code(copy, env={})
    assert (stamped["commit"], stamped["dirty"], stamped["source"]) == (head, False, prov.STAMP)
    env = prov.read_code(copy, env={"DCSL_COMMIT": "abc", "DCSL_DIRTY": "1"})
    assert (env["commit"], env["dirty"], env["source"]) == ("abc", True, "DCSL_COMMIT")
    (copy / "dcsl_jax" / "a.py").write_text("x = 3\n")       # edited after the stamp
    stale = prov.read_code(copy, env={})
    assert stale["commit"] == head and stale["dirty"] is True and "changed" in stale["reason"]
    (copy / prov.STAMP).unlink()
    none = prov.read_code(copy, env={})
    assert none["commit"] is None and none["dirty"] is None
    assert "not a git checkout" in none["reason"]


def _cell(task="pointmaze-medium", method="dcsl", current=True) -> dict:
    """A committed cell's JSON with its learner made current or left as it ran."""
    r = json.loads((PAPER / "superseded" / "pickplace-rp-dcsl-sac.json").read_text())
    r = {**r, "task": task, "method": method}
    if current:
        r["downstream_config"] = {**r["downstream_config"],
                                  "sac": {**r["downstream_config"]["sac"],
                                          "critic_norm": "layer", "clip_q_target": True}}
    return r


def test_paper_tables_show_the_committed_cells_from_before_provenance_apart(tmp_path):
    results, superseded = paper_tables.load_results(PAPER)
    rp = {("pickplace-rp", m, "sac") for m in ("dcsl", "dcsl-norelabel", "spirl", "skimo")}
    assert set(results) == rp                 # the healthy row, with its provenance
    assert set(superseded) == rp              # the diverging row it replaced, apart
    names = sorted(name for name, _ in superseded.values())
    assert names == ["pickplace-rp-dcsl-norelabel-sac.json", "pickplace-rp-dcsl-sac.json",
                     "pickplace-rp-skimo-sac.json", "pickplace-rp-spirl-sac.json"]
    md = tmp_path / "paper_tables.md"
    assert paper_tables.main([str(PAPER), "--out", str(md), "--figures",
                              str(tmp_path / "figures")]) == 0
    text = md.read_text()
    head, part = text.split(f"### {paper_tables.SUPERSEDED}")
    dcsl = results[("pickplace-rp", "dcsl", "sac")]["summary"]["final"]["timesteps"]
    rows = [line for line in head.splitlines() if line.startswith("| pickplace-rp | DCSL-SAC |")]
    assert rows and all(f"| {dcsl['mean']:.1f} ± " in line and "‡" not in line for line in rows)
    assert "- `pickplace-rp-dcsl-sac.json`: no provenance block" in part
    assert [line for line in part.splitlines() if line.startswith("| pickplace-rp | DCSL-SAC |")]


def test_paper_tables_refuse_a_new_cell_without_provenance_naming_it(tmp_path, capsys):
    folder = tmp_path / "cells"
    folder.mkdir()
    (folder / "new.json").write_text(json.dumps(_cell()))
    md = tmp_path / "out.md"
    assert paper_tables.main([str(folder), "--out", str(md)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and str(folder / "new.json") in err
    assert "no provenance block" in err and not md.exists()
    # a block without a commit is refused with its reason; one with it is taken
    block = {"code": prov.read_code(tmp_path, env={}), "machine": {"device": "cpu"},
             "configs": {"downstream": {}}}
    (folder / "new.json").write_text(json.dumps({**_cell(), "provenance": block}))
    assert paper_tables.main([str(folder), "--out", str(md)]) == 2
    assert "names no commit (not a git checkout" in capsys.readouterr().err
    block["code"] = {**block["code"], "commit": "abc", "dirty": False}
    (folder / "new.json").write_text(json.dumps({**_cell(), "provenance": block}))
    assert paper_tables.provenance_problem({**_cell(), "provenance": block}) is None
    results, superseded = paper_tables.load_results(folder)
    assert list(results) == [("pointmaze-medium", "dcsl", "sac")] and superseded == {}


def test_select_seed_is_the_studies_episodes_and_the_learner_study_reads_it(monkeypatch):
    import learner_study
    dcfg = DownstreamConfig()
    assert dcfg.select_seed == 777 and dcfg.select_seed != dcfg.eval_seed
    assert learner_study.SELECT_SEED == dcfg.select_seed
    cmd = learner_study.arm_command("sync16", Path("s"), Path("o"), 1, 8, None)
    assert cmd[cmd.index(f"eval_seed={dcfg.select_seed}") - 1] == "--set"
    # the study's seed is the config's, not a constant of its own
    import dcsl_jax.agents.config as config
    monkeypatch.setattr(config, "DownstreamConfig", lambda: types.SimpleNamespace(select_seed=5))
    try:
        assert importlib.reload(learner_study).SELECT_SEED == 5
    finally:
        monkeypatch.undo()
        importlib.reload(learner_study)


def test_a_study_evaluated_on_other_episodes_is_not_added_to(tmp_path, capsys):
    import protocol_study
    (tmp_path / "pointmaze-medium").mkdir()
    (tmp_path / "pointmaze-medium" / "study.json").write_text(json.dumps({"rows": []}))
    with pytest.raises(SystemExit, match="eval_seed 2025, not 777: give --eval-on reported"):
        protocol_study.main(["--task", "pointmaze-medium", "--variants", "a:", "--out",
                             str(tmp_path)])
    assert sorted(p.name for p in (tmp_path / "pointmaze-medium").iterdir()) == ["study.json"]


def test_the_learner_label_names_the_update_ratio_and_the_temperature_rule():
    from dcsl_jax.agents.config import learner_label
    tuned = DownstreamConfig.for_task("pointmaze-medium")
    assert learner_label(tuned) == "22 updates/episode, α tuned to target_kl 1"
    fixed = json.loads(DownstreamConfig.for_task("pickplace-rp").to_json())
    bounded = ("22 updates/episode, α fixed at 3, LayerNorm critic, target clipped to the "
               "value bound")
    assert learner_label(fixed) == bounded
    # the critic's head is named where it is not at Xavier init; a result file from before
    # the switch ran it there
    assert learner_label({**fixed, "sac": {**fixed["sac"], "critic_head_scale": 0.0}}) == (
        f"{bounded}, zero critic head")
    half = {**fixed, "sac": {**fixed["sac"], "critic_head_scale": 0.5}}
    assert learner_label(half) == f"{bounded}, critic head at 0.5 × Xavier"
    no_head = {**fixed, "sac": {k: v for k, v in fixed["sac"].items()
                                if k != "critic_head_scale"}}
    assert learner_label(no_head) == bounded
    spirl_critic = {**fixed, "sac": {**fixed["sac"], "critic_norm": "none",
                                     "clip_q_target": False}}
    assert learner_label(spirl_critic) == "22 updates/episode, α fixed at 3"
    cem = DownstreamConfig.for_task("pointmaze-medium", agent="cem", updates_per_episode=10)
    assert learner_label(cem) == "10 updates/episode"


def test_the_host_cpu_is_read_from_cpuinfo():
    text = ("processor\t: 0\nmodel name\t: AMD EPYC 9B14\nflags\t\t: fpu sse4_2 avx avx2 fma "
            "avx512f avx512_bf16\n\nprocessor\t: 1\nmodel name\t: other\nflags\t\t: fpu\n")
    assert prov.host_cpu(text) == {"model": "AMD EPYC 9B14",
                                   "isa": ["sse4_2", "avx", "avx2", "fma", "avx512f", "avx512_bf16"]}
    arm = "processor\t: 0\nFeatures\t: fp asimd sve\n"
    assert prov.host_cpu(arm)["isa"] == ["asimd", "sve"]


def test_the_machine_record_names_the_host_cpu():
    cpu = prov.machine()["host_cpu"]
    assert set(cpu) == {"model", "isa"} and isinstance(cpu["isa"], list)
