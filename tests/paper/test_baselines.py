"""dcsl_jax/paper/baselines.py and random_skills.py in their --quick modes:
every row of the table, its references and extraction speed; one figure of 3 panels."""
import json
from pathlib import Path

import pytest

from dcsl_jax.paper import baselines as baselines_table
from dcsl_jax.paper import random_skills as random_skills_figure
from dcsl_jax.paper import skill_usage


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out, data = tmp_path_factory.mktemp("table"), tmp_path_factory.mktemp("data")
    assert baselines_table.main(["--quick", "--out", str(out), "--data-dir", str(data),
                                 "--no-progress"]) == 0
    return out, data


def test_the_quick_table_has_every_row_with_its_references(quick):
    out, _ = quick
    rows = json.loads((out / "baselines_table.json").read_text())
    assert [r["row"] for r in rows] == [label for label, _, _ in baselines_table.ROWS]
    for r in rows:
        assert r["seeds"] == 2 and set(r["references"]) == {"prior", "random"}
        assert 0.0 <= r["final"]["success"]["mean"] <= 1.0
        assert r["extraction"]["steps_per_s"] > 0
        # the runs' own wall times (their metrics.csv), not the time of this call's skip
        assert r["extraction"]["wall_s"] > 0 and r["downstream_wall_s"] > 0
        assert json.loads((Path(r["run_dir"]) / "config.json").read_text())["agent"] == r["agent"]
    by = {r["row"]: r for r in rows}
    assert by["DCSL-SAC"]["extraction"] == by["DCSL-CEM"]["extraction"]   # one extraction
    assert by["SPiRL-SAC"]["extraction"]["lengths"]["H_mean"] == 10.0
    text = (out / "baselines_table.md").read_text()
    assert text.count("| pointmaze-medium |") == len(rows)
    # the learning curves of every row and DCSL's relabeled lengths
    assert (out / "pointmaze-medium-curves.png").stat().st_size > 10_000
    assert (out / "lengths.png").stat().st_size > 5_000
    # a second call finds every run done and only redraws the table, with the same wall times
    assert baselines_table.main(["--quick", "--out", str(out), "--no-progress"]) == 0
    again = json.loads((out / "baselines_table.json").read_text())
    assert [r["downstream_wall_s"] for r in again] == [r["downstream_wall_s"] for r in rows]


def test_the_random_skills_figure_draws_three_methods(quick, tmp_path):
    out, data = quick
    fig = tmp_path / "fig.png"
    assert random_skills_figure.main(["--quick", "--runs", str(out), "--out", str(fig),
                                      "--skills", "8", "--data-dir", str(data)]) == 0
    assert fig.stat().st_size > 10_000
    stats = json.loads(fig.with_suffix(".json").read_text())["per_method"]
    assert set(stats) == {"SPiRL", "SkiMo", "DCSL"}
    assert stats["SPiRL"]["steps"] == 10.0 and stats["SkiMo"]["steps"] == 10.0


def test_the_skill_usage_figure_reads_the_finished_runs(quick, tmp_path):
    out, _ = quick
    fig = tmp_path / "usage.png"
    assert skill_usage.main(["--runs", str(out), "--out", str(fig), "--episodes", "2"]) == 0
    assert fig.stat().st_size > 10_000
    stats = json.loads(fig.with_suffix(".json").read_text())["methods"]
    assert set(stats) == {"SPiRL", "SkiMo", "DCSL"}
    assert all(len(v["success"]) == 2 and 0.0 < v["pc1_variance"] <= 1.0 for v in stats.values())
    # a run that is not there says which and what makes it
    assert skill_usage.main(["--runs", str(tmp_path), "--out", str(fig)]) == 2


def test_spread_measures_where_the_skills_end():
    import numpy as np
    # two skills from the origin: one ends at (1, 0) after 2 steps, one at (-1, 0) after 1
    xy = np.array([[[0, 0], [0.5, 0], [1, 0]], [[0, 0], [-1, 0], [7, 7]]], float)
    live = np.array([[1, 1, 1], [1, 1, 0]], bool)
    assert random_skills_figure.spread(xy, live) == {"reach": 1.0, "spread": 1.0, "steps": 1.5}
    same = random_skills_figure.spread(xy[:1].repeat(3, 0), live[:1].repeat(3, 0))
    assert same["spread"] == 0.0 and same["reach"] == 1.0


def test_a_method_of_the_method_table_joins_the_table_as_its_own_row(quick):
    out, data = quick
    assert baselines_table.main(["--quick", "--out", str(out), "--data-dir", str(data),
                                 "--no-progress", "--methods", "dcsl-eps-5",
                                 "--rows", "dcsl-eps-5"]) == 0
    rows = json.loads((out / "baselines_table.json").read_text())
    assert [r["row"] for r in rows] == [label for label, _, _ in baselines_table.ROWS] + \
        ["dcsl-eps-5"]
    extract_cfg = json.loads((out / "pointmaze-medium-dcsl-eps-5-extract" / "config.json")
                             .read_text())
    assert extract_cfg["relabel"]["eps"] == 5.0 and rows[-1]["agent"] == "sac"
