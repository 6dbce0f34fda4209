"""The spread over seeds every summary and table reports (dcsl_jax/stats.py): the sample
std, the bootstrap CI of the mean over seeds, and the paper tables reading both afresh
from the per-seed values of results written before either."""
import itertools

import numpy as np
import pytest

from dcsl_jax.stats import bootstrap_ci, sample_std, seed_spread, spread


def test_sample_std_is_ddof_one_and_zero_for_one_seed():
    assert sample_std([3.0, 2.0]) == pytest.approx(np.std([3.0, 2.0], ddof=1)) == \
        pytest.approx(0.5 ** 0.5)
    values = [0.40625, 0.15625, 0.0, 0.03125, 0.40625]
    assert sample_std(values) == pytest.approx(np.std(values, ddof=1), rel=1e-12)
    assert sample_std(values) > float(np.std(values))          # not the population std
    assert sample_std([0.7]) == 0.0
    assert spread([0.7]) == {"mean": 0.7, "std": 0.0, "per_seed": [0.7]}


def test_bootstrap_ci_of_seeds_that_agree_has_zero_width():
    lo, hi = bootstrap_ci([0.2] * 5)
    assert lo == hi and lo == pytest.approx(0.2)
    assert bootstrap_ci([0.7]) == [0.7, 0.7]


def test_bootstrap_ci_is_the_bootstrap_distributions_quantiles_and_fixed():
    """Against the exact bootstrap distribution of 3 seeds (all 27 resamples equally
    likely): 1/27 = 3.7 % of them draw seed 0 three times, so the 2.5 % quantile of the
    mean is its smallest value 0 and the 97.5 % one its largest, 2. And the fixed seed
    of the resampling gives the same interval on every call (NumPy's PCG64 stream)."""
    values = [0.0, 1.0, 2.0]
    exact = np.array([np.mean(c) for c in itertools.product(values, repeat=3)])
    quantiles = np.quantile(exact, [0.025, 0.975], method="inverted_cdf")
    assert bootstrap_ci(values) == pytest.approx(list(quantiles))
    assert bootstrap_ci(values) == [0.0, 2.0]
    real = [0.40625, 0.15625, 0.0, 0.03125, 0.40625]      # a 5-seed success column
    assert bootstrap_ci(real) == bootstrap_ci(real) == pytest.approx([0.04375, 0.35625])
    lo, hi = bootstrap_ci(real)
    assert min(real) <= lo < np.mean(real) < hi <= max(real)


def test_seed_spread_recomputes_an_old_results_population_std_and_adds_the_ci():
    old = {"mean": 2.5, "std": 0.5, "per_seed": [2.0, 3.0], "of": 4}   # np.std, ddof 0
    new = seed_spread(old)
    assert new["std"] == pytest.approx(0.5 ** 0.5) and new["ci95"] == [2.0, 3.0]
    assert new["of"] == 4 and new["mean"] == 2.5
    assert seed_spread({"mean": 0.2, "std": 0.1}) == {"mean": 0.2, "std": 0.1}


def test_paper_table_cell_shows_the_sample_std_and_ci_of_an_old_result():
    """A result JSON written with the population std and no ci95: the cell reads both
    afresh from the per-seed values."""
    from dcsl_jax.paper import tables as paper_tables
    table = paper_tables.TABLES[0]
    task, label = table.tasks[0], "DCSL-SAC"
    method, agent = paper_tables.METHOD_OF[label]
    per_seed = [0.40625, 0.15625, 0.0, 0.03125, 0.40625]
    result = {"task": task, "method": method, "agent": agent, "complete": True,
              "device": "cpu", "date": "d", "extract_config": {"steps": 10},
              "downstream_config": {"seeds": 5, "num_envs": 2, "agent": agent, "updates_per_episode": 22,
                                    "sac": {"critic_norm": "layer", "clip_q_target": True}},
              "summary": {"episodes": 4, "beats_references": False,
                          "final": {"success": {"mean": 0.2, "std": float(np.std(per_seed)),
                                                "per_seed": per_seed}},
                          "references": {"prior": {"success": 0.0}, "random": {"success": 0.0}}}}
    row = paper_tables.cell_row(table, task, label, {(task, method, agent): result})
    assert "| 20.0 ± 19.7 % (95 % CI 4.4–35.6) | 40.6, 15.6, 0.0, 3.1, 40.6 |" in row


def test_metrics_rows_std_column_is_the_sample_std():
    from dcsl_jax.runner import seed_row
    row = seed_row({"eval_success": np.array([0.5, 0.0, 0.25])})
    assert row["eval_success_std"] == pytest.approx(np.std([0.5, 0.0, 0.25], ddof=1))
    assert "eval_success_std" not in seed_row({"eval_success": np.array([0.5])})
