"""The experiment scripts' plumbing: named variants of Config overrides and the results
tables drawn from run directories (no training here: the runs are written by hand)."""
import json
from pathlib import Path

import pytest

from dcsl_jax.overrides import parse_variants

from dcsl_jax.paper import results as make_results


def test_parse_variants_reads_names_and_typed_values():
    got = parse_variants("paper:; norm:data.obs_norm=True,relabel.eps=-5.0 ;neg:negatives=episode")
    assert got == {"paper": {}, "norm": {"data.obs_norm": True, "relabel.eps": -5.0},
                   "neg": {"negatives": "episode"}}
    assert list(got) == ["paper", "norm", "neg"]          # order kept: run order


@pytest.mark.parametrize("bad", ["nocolon", ":eps=1", "a:eps=1;a:eps=2", "a:eps", "../up:eps=1"])
def test_parse_variants_refuses_malformed_text(bad):
    with pytest.raises(ValueError):
        parse_variants(bad)


def _fake_run(root: Path, name: str, task: str, success: float, lengths=None):
    run = root / name
    run.mkdir(parents=True)
    stat = lambda m: {"mean": m, "std": 0.1}
    summary = {"task": task, "agent": "sac", "seeds": 3, "episodes": 64, "device": "cpu",
               "final": {"success": stat(success), "timesteps": stat(300.0)},
               "references": {"prior": {"success": 0.1, "timesteps": 900.0},
                              "random": {"success": 0.0, "timesteps": 1000.0}}}
    (run / "summary.json").write_text(json.dumps(summary))
    (run / "metrics.csv").write_text("episode,eval_success,eval_success_std\n32,0.2,0.1\n"
                                     f"64,{success},0.1\n")
    if lengths:
        (run / "extract").mkdir()
        (run / "extract" / "summary.json").write_text(json.dumps({"lengths": lengths}))


def test_results_table_names_variants_and_their_lengths(tmp_path):
    L = {"H_mean": 12.34, "H_p5": 4.0, "H_p50": 11.0, "H_p95": 28.0}
    _fake_run(tmp_path / "runs", "pointmaze-medium-sac", "pointmaze-medium", 0.5)
    _fake_run(tmp_path / "runs", "pointmaze-medium-sac-norm", "pointmaze-medium", 0.75, L)
    assert make_results.main([str(tmp_path / "runs"), "--docs", str(tmp_path / "docs")]) == 0
    text = (tmp_path / "docs" / "results_tables.md").read_text()
    rows = [line for line in text.splitlines() if line.startswith("| pointmaze")]
    assert len(rows) == 2
    assert "| preset |" in rows[0] and "| — |" in rows[0]
    assert "| norm |" in rows[1] and "12.3 (4/11/28)" in rows[1] and "75.0 ± 10.0 %" in rows[1]
    assert (tmp_path / "docs" / "figures" / "pointmaze-medium-sac-norm-success.png").exists()
