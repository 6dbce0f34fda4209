"""The paper's comparisons in docs/paper_tables.md (dcsl_jax/paper/tables.py
comparison): per-seed differences of two methods' cells with a bootstrap CI of their mean,
and a claim only where that CI excludes 0."""
import json
from pathlib import Path

import pytest

from dcsl_jax.paper import tables as paper_tables
from dcsl_jax.paper.numbers import TABLES

ROOT = Path(__file__).resolve().parents[2]

PAPER = ROOT / "docs" / "bench_results" / "paper"
TIMESTEPS = next(t for t in TABLES if t.metric == "timesteps" and "pickplace-rp" in t.tasks)


def _cell(method: str, timesteps: list[float]) -> dict:
    r = json.loads((PAPER / f"pickplace-rp-{method}-sac.json").read_text())
    final = {**r["summary"]["final"], "timesteps": {"mean": sum(timesteps) / len(timesteps),
                                                   "std": 0.0, "per_seed": timesteps}}
    return {**r, "summary": {**r["summary"], "final": final}}


def _results(dcsl: list[float], spirl: list[float]) -> dict:
    return {("pickplace-rp", "dcsl", "sac"): _cell("dcsl", dcsl),
            ("pickplace-rp", "spirl", "sac"): _cell("spirl", spirl)}


def test_a_difference_whose_ci_excludes_zero_is_a_claim_in_the_right_direction():
    c = paper_tables.comparison(TIMESTEPS, "pickplace-rp", "DCSL-SAC", "SPiRL-SAC",
                                _results([100, 110, 90], [150, 160, 170]))
    assert c["diffs"] == [-50, -50, -80] and c["mean"] == pytest.approx(-60)
    assert c["ci95"][1] < 0 and c["stands"] and c["better"] == -1     # fewer timesteps
    assert c["paper"] == pytest.approx(64.4 - 130.6)                  # Table 2's numbers
    md = paper_tables.comparisons_markdown(_results([100, 110, 90], [150, 160, 170]))
    assert "| pickplace-rp | timesteps | DCSL-SAC − SPiRL-SAC | -66.2 |" in md
    assert md.count("DCSL-SAC − SPiRL-SAC") == 1 and "DCSL better" in md
    worse = paper_tables.comparisons_markdown(_results([150, 160, 170], [100, 110, 90]))
    assert "DCSL worse" in worse


def test_a_difference_whose_ci_holds_zero_is_no_claim_and_a_missing_cell_no_row():
    c = paper_tables.comparison(TIMESTEPS, "pickplace-rp", "DCSL-SAC", "SPiRL-SAC",
                                _results([100, 160, 130], [130, 130, 130]))
    assert c["ci95"][0] < 0 < c["ci95"][1] and not c["stands"]
    assert "not supported (the CI holds 0)" in paper_tables.comparisons_markdown(
        _results([100, 160, 130], [130, 130, 130]))
    assert paper_tables.comparison(TIMESTEPS, "pickplace-rp", "DCSL-SAC", "DCSL w/o relabel",
                                   _results([1], [2])) is None
