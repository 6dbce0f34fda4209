"""dcsl_jax/paper/task.py (one cell end to end: row.py with one method), tables.py (its
results as the paper's tables) and experiments/archive/protocol_study.py (downstream
variants on one extraction) at the baselines table's --quick budget: their result files,
the deadline cut, the method reaching the run, the table cells, skip on rerun."""
import json
import re
import sys
from pathlib import Path

import pytest

from dcsl_jax.paper import baselines as baselines_table
from dcsl_jax.paper import row as paper_row
from dcsl_jax.paper import tables as paper_tables
from dcsl_jax.paper import task as paper_task

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "experiments" / "archive"))
import protocol_study  # noqa: E402

TASK = "pointmaze-medium"


def _flags(flag: str, settings: dict) -> list[str]:
    return [a for k, v in settings.items() for a in (flag, f"{k}={v!r}")]


EXTRACT = _flags("--extract-set", {k: v for k, v in baselines_table.QUICK_EXTRACT.items()
                                   if k != "train.steps"} | {"train.batch_size": 16})
DOWNSTREAM = _flags("--set", {k: v for k, v in baselines_table.QUICK_DOWNSTREAM.items()
                              if k != "episodes"} | {"backend": "mujoco"})
STEPS = str(baselines_table.QUICK_EXTRACT["train.steps"])
EPISODES = str(baselines_table.QUICK_DOWNSTREAM["episodes"])


@pytest.fixture(scope="module")
def paper(tmp_path_factory):
    work, out = tmp_path_factory.mktemp("work"), tmp_path_factory.mktemp("out")
    argv = ["--task", TASK, "--seeds", "2", "--episodes", EPISODES, "--extract-steps", STEPS,
            "--work", str(work), "--usage-episodes", "2", *EXTRACT, *DOWNSTREAM]
    assert paper_task.main([*argv, "--out", str(out)]) == 0
    return argv, work, out


def test_paper_task_writes_one_whole_task(paper):
    _, _, out = paper
    result = json.loads((out / f"{TASK}-dcsl-sac.json").read_text())
    assert result["method"] == "dcsl" and result["complete"] is True and result["data"].startswith("generated")
    assert set(result["timings"]) == {"data_s", "extract_s", "extract_program",
                                      "extractions_s", "extract_jobs", "downstream_s",
                                      "total_s", "usage_s"}
    assert result["timings"]["extract_program"] == ["dcsl"]   # one method: its own program
    assert result["timings"]["extract_jobs"] == 1         # no --gpu: one after another
    assert result["timings"]["total_s"] >= result["timings"]["extract_s"] > 0
    assert result["extract_config"]["train"]["steps"] == int(STEPS)
    assert result["downstream_config"]["seeds"] == 2
    final = result["summary"]["final"]["success"]
    assert len(final["per_seed"]) == 2 and 0.0 <= final["mean"] <= 1.0
    assert set(result["summary"]["references"]) == {"prior", "random"}
    assert result["curves"] and result["curves"][-1]["episode"] == int(EPISODES)
    assert result["extraction"]["lengths"]["H_mean"] > 0
    origin = result["provenance"]           # what tables.py requires of a cell
    assert paper_tables.provenance_problem(result) is None
    assert origin["configs"] == {"extract": result["extract_config"],
                                 "downstream": result["downstream_config"]}
    assert origin["dataset_fingerprint"].startswith("blake2b-128:")
    assert origin["skills_fingerprint"].startswith("blake2b-128:")
    # Fig. 6's record: seed 0's skills, each held 10 steps, along 2 episodes
    usage = result["skill_usage"]
    steps = baselines_table.QUICK_DOWNSTREAM["episode_length"]
    assert usage["hold"] == 10 and len(usage["success"]) == 2
    assert [len(z) for z in usage["z"]] == [steps // 10] * 2
    assert {len(v) for z in usage["z"] for v in z} == {result["extract_config"]["model"]["skill_dim"]}
    for png in (f"{TASK}-dcsl-sac-curves.png", f"{TASK}-dcsl-lengths.png",
                f"{TASK}-dcsl-sac-durations.png"):
        assert (out / png).stat().st_size > 5_000


def test_paper_task_past_its_deadline_says_incomplete(paper, tmp_path):
    argv, _, _ = paper
    assert paper_task.main([*argv, "--out", str(tmp_path), "--deadline-s", "0"]) == paper_row.CUT
    result = json.loads((tmp_path / f"{TASK}-dcsl-sac.json").read_text())
    assert result["complete"] is False and result["summary"] is None
    assert result["extraction"]["lengths"]["H_mean"] > 0       # the extraction still counts


def test_paper_task_runs_the_method_it_is_given(paper, tmp_path):
    argv, _, _ = paper
    assert paper_task.main([*argv, "--out", str(tmp_path), "--method", "bc"]) == 0
    result = json.loads((tmp_path / f"{TASK}-bc-sac.json").read_text())
    assert result["method"] == "bc" and result["extract_config"]["model"]["skill_encoder"] == "none"
    # BC's own downstream fields win over --set: evaluation only, no updates
    assert result["downstream_config"]["updates_per_episode"] == 0


def test_skill_usage_measures_how_alike_the_episodes_choose():
    from dcsl_jax.paper import skill_usage
    line = [[[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]] * 3       # 3 episodes, the same choices
    pcs, explained = skill_usage.project(line)
    assert explained == pytest.approx(1.0) and skill_usage.consistency(pcs) == 0.0
    assert pcs[0] == pytest.approx([-2 ** 0.5, 0.0, 2 ** 0.5]) or \
        pcs[0] == pytest.approx([2 ** 0.5, 0.0, -2 ** 0.5])
    # two episodes choosing the same two skills in opposite order: the step says nothing
    assert skill_usage.consistency([[0.0, 1.0], [1.0, 0.0]]) == pytest.approx(1.0)
    # an episode that ended early counts only at the steps it reached
    assert skill_usage.consistency([[0.0, 1.0, 5.0], [0.0, 1.0]]) == 0.0


def _as_task(result: dict, task: str) -> dict:
    return {**result, "task": task}


def test_paper_tables_fill_the_cells_they_have_and_name_the_command_of_the_rest(paper, tmp_path):
    _, _, out = paper
    real = json.loads((out / f"{TASK}-dcsl-sac.json").read_text())
    folder = tmp_path / "results"
    folder.mkdir()
    (folder / "a.json").write_text(json.dumps(_as_task(real, "antmaze-medium")))
    kitchen = _as_task(real, "kitchen")
    kitchen["summary"] = {**real["summary"], "final": {**real["summary"]["final"],
        "subtasks_completed": {"mean": 2.5, "std": 0.5, "per_seed": [2.0, 3.0], "of": 4}},
        "references": {"prior": {**real["summary"]["references"]["prior"],
                                 "subtasks_completed": 1.0},
                       "random": {**real["summary"]["references"]["random"],
                                  "subtasks_completed": 0.0}}}
    (folder / "k.json").write_text(json.dumps(kitchen))
    (folder / "p.json").write_text(json.dumps(_as_task(real, "pickplace-rp")))
    (folder / "other.json").write_text(json.dumps({"not": "a result"}))
    md = tmp_path / "docs" / "paper_tables.md"
    assert paper_tables.main([str(folder), "--out", str(md)]) == 0
    lines = md.read_text().splitlines()
    cells = lambda task, label: [line for line in lines
                                 if line.startswith(f"| {task} | {label} |")]
    # every cell of the paper's three tables has its row, in each table it belongs to
    for table in paper_tables.TABLES:
        for task in table.tasks:
            for label in table.rows:
                assert cells(task, label)
    # ours: mean ± the sample std over seeds, then the bootstrap 95 % CI over seeds
    s = real["summary"]["final"]["success"]
    first = cells("antmaze-medium", "DCSL-SAC")[0]
    assert (f"| {100 * s['mean']:.1f} ± {100 * s['std']:.1f} % (95 % CI "
            f"{100 * s['ci95'][0]:.1f}–{100 * s['ci95'][1]:.1f}) |") in first
    assert "| 68.0 ± 36.9 |" in first and real["date"] in first
    t = real["summary"]["final"]["timesteps"]
    assert (f"| {t['mean']:.1f} ± {t['std']:.1f} (95 % CI {t['ci95'][0]:.1f}–"
            f"{t['ci95'][1]:.1f}) |") in cells("antmaze-medium", "DCSL-SAC")[1]
    # an old result's population std (0.5 for [2, 3]) reads as the sample std, with its CI;
    # the per-seed marks are the real quick run's health (its seed 0 may break the rule)
    assert re.search(r"\| 2\.5 ± 0\.7 of 4 \(95 % CI 2\.0–3\.0\) \| 2\.0[†*]*, 3\.0[†*]* \| "
                     r"1\.0 of 4 \| 0\.0 of 4 \|", cells("kitchen", "DCSL-SAC")[0])
    assert "± is the sample standard deviation over seeds" in lines[2]
    missing = cells("antmaze-large", "SkiMo-CEM")[1]                   # in Table 2
    assert "not run" in missing and "| 993.5 ± 13.9 |" in missing
    assert 'bash tools/gpu/gpu_queue.sh start "antmaze-large:dcsl,skimo:cem"' in missing
    assert 'start "kitchen:dcsl,dcsl-norelabel,spirl,skimo,bc:sac"' in cells("kitchen", "BC")[0]
    assert (md.parent / "figures" / "paper_antmaze-medium-curves.png").stat().st_size > 5_000
    assert (md.parent / "figures" / "paper_lengths.png").stat().st_size > 5_000
    # Fig. 6: the pick-place result with its skill usage has its number and figure
    usage = lines[lines.index("### Fig. 6: skills the policy picks along pick-place episodes"):]
    pcs, _ = paper_tables.skill_usage.project(real["skill_usage"]["z"])
    done = [line for line in usage if line.startswith("| pickplace-rp | DCSL-SAC |")]
    assert done == [line for line in done
                    if f"| {paper_tables.skill_usage.consistency(pcs):.2f} |" in line] != []
    assert "not run" in [line for line in usage if line.startswith("| pickplace-mr | SPiRL-SAC")][0]
    assert (md.parent / "figures" / "paper_pickplace-rp-skill-usage.png").stat().st_size > 5_000


def test_every_rows_gpu_settings_make_a_valid_downstream_config():
    """paper_row's --gpu settings of every task of the tables build a DownstreamConfig for
    every method of its rows, so no queued row fails on its arguments; kitchen's are sized
    to its host cores."""
    for row in paper_tables.rows():
        task, agent = row.split(":")
        groups = paper_row.populations(task, list(paper_row.ROW_METHODS[agent]),
                                       {"seeds": 5, "agent": agent, "episodes": 4000,
                                        **paper_row.gpu_settings(task, agent)})
        assert sorted(m for _, ms in groups for m in ms) == sorted(paper_row.ROW_METHODS[agent])
        sizes = [len(ms) for _, ms in groups]
        if task == "kitchen":                                  # host envs: one at a time
            assert set(sizes) == {1}
        elif agent == "sac":         # one population, BC's evaluation alone (its own settings)
            assert sizes == [4, 1]
        else:                        # CEM fine-tunes E: DCSL's LSTM cell, SkiMo's MLP apart
            assert sizes == [1, 1]
        for dcfg, _ in groups:       # streaming only where make_train takes it (MJX, SAC)
            assert (dcfg.collect == "stream") == (agent == "sac" and task != "kitchen")
    kitchen = paper_row.gpu_settings("kitchen", "sac")
    assert kitchen["episodes"] == 400 and kitchen["num_envs"] == paper_row.GPU_WORKERS["kitchen"]
    assert paper_row.gpu_settings("antmaze-large", "sac") == {"collect": "stream", "num_envs": 256}
    assert paper_row.gpu_settings("antmaze-large", "cem") == {"collect": "sync", "num_envs": 200}


def test_protocol_study_runs_each_variant_on_one_extraction(tmp_path, monkeypatch):
    monkeypatch.setenv("DCSL_DATA", str(tmp_path / "data"))      # its generated data
    argv = ["--task", TASK, "--seeds", "2", "--episodes", EPISODES, "--extract-steps", STEPS,
            *EXTRACT, *DOWNSTREAM, "--out", str(tmp_path), "--no-progress",
            "--variants", "base:;utd2:updates_per_episode=2"]
    assert protocol_study.main(argv) == 0
    root = tmp_path / TASK
    study = json.loads((root / "study.json").read_text())
    assert [r["variant"] for r in study["rows"]] == ["base", "utd2"]
    assert study["rows"][1]["settings"] == "updates_per_episode=2"
    cfg = lambda v: json.loads((root / v / "config.json").read_text())
    assert cfg("base")["updates_per_episode"] == 1 and cfg("utd2")["updates_per_episode"] == 2
    # a study that picks settings evaluates on the selection episodes, and says so
    select = cfg("base")["select_seed"]
    assert cfg("base")["eval_seed"] == cfg("utd2")["eval_seed"] == study["eval_seed"] == select
    assert study["picked_on_reported_episodes"] is False
    assert set(study["provenance"]["configs"]["downstream"]) == {"base", "utd2"}
    assert study["provenance"]["dataset_fingerprint"].startswith("blake2b-128:")
    for r in study["rows"]:
        assert len(r["final"]["success"]["per_seed"]) == 2
        assert set(r["references"]) == {"prior", "random"}
    # both variants act on the same skills: one extraction, the same reference episodes
    assert study["rows"][0]["references"] == study["rows"][1]["references"]
    assert sorted(p.name for p in root.iterdir() if p.is_dir()) == ["base", "extract", "utd2"]
    assert list((tmp_path / "data").glob("pointmaze-medium-*.hdf5"))
    rows = (root / "study.md").read_text().splitlines()[2:]             # under header and rule
    assert [r.split(" | ")[0] for r in rows] == ["| base", "| utd2"]
    # a rerun with one more variant skips the finished two
    assert protocol_study.main([*argv[:-1], "base:;utd2:updates_per_episode=2;b:"]) == 0
    again = json.loads((root / "study.json").read_text())["rows"]
    assert [r["variant"] for r in again] == ["base", "utd2", "b"]
    assert [r["wall_s"] for r in again[:2]] == [r["wall_s"] for r in study["rows"]]


def test_pickplace_data_stats_counts_grasps_moves_and_success(tmp_path):
    """Two 4-step episodes: in the first the hand holds the object and lifts it 3 cm
    (a grasp, a move, success at the end); in the second nothing moves."""
    import h5py
    import numpy as np
    import pickplace_data_stats
    obs = np.zeros((8, 18), np.float32)
    obs[:, 4:7] = obs[:, 0:3] = [0.001, 0.61, 0.03]
    obs[2:4, 0:3] = obs[2:4, 4:7] = [0.001, 0.61, 0.07]
    success = np.array([0, 0, 0, 1, 0, 0, 0, 0], np.float32)
    with h5py.File(tmp_path / "d.hdf5", "w") as f:
        f["observations"], f["rewards"], f["infos/success"] = obs, np.ones(8), success
    stats = pickplace_data_stats.main(str(tmp_path / "d.hdf5"), episode_length=4)["all"]
    assert stats["episodes"] == 2 and stats["episodes_with_grasp"] == 0.5
    assert stats["steps_grasped"] == 2 / 8 and stats["episodes_object_moved"] == 0.5
    assert stats["success_any"] == 0.5 and stats["success_final"] == 0.5
    assert stats["return_mean"] == 4.0 and stats["object_voxels_2cm"] == 2
