"""The curves figure (dcsl_jax/paper/results.py plot_curves, which baselines.py and
tables.py draw with): every evaluation is drawn, a success of 0 included, and its
shaded spread is the sample std over seeds."""

import numpy as np
import pytest

from dcsl_jax.paper import results as make_results


def _json_row(episode, success):
    """A curve row of a row.py result JSON (what tables.py draws): numbers."""
    return {"episode": episode, "eval_success": success, "eval_success_std": 0.0}


def _csv_row(episode, success, std=""):
    """A metrics.csv row as csv.DictReader gives it: strings, "" where not evaluated."""
    return {"episode": str(episode), "eval_success": success, "eval_success_std": std}


def test_plot_curves_draws_every_evaluation_zeros_included(tmp_path):
    """A method at 0 % at 9 of its 10 evaluations (SkiMo-SAC on pick-place) is a line of
    10 points, not one dot, and one that falls back to 0 (SPiRL) does not stop early; a
    row without an evaluation ("" or no key) is the only one left out."""
    skimo = [_json_row(100 * k, 0.0) for k in range(1, 10)] + [_json_row(1000, 0.1)]
    spirl = [_json_row(100 * k, v) for k, v in enumerate([0.0, 0.2, 0.4, 0.0, 0.0], start=1)]
    gaps = [_csv_row(1, "0"), _csv_row(2, ""), {"episode": "3"}, _csv_row(4, "0.5")]
    drawn = make_results.plot_curves(
        [("SkiMo-SAC", skimo), ("SPiRL-SAC", spirl), ("gaps", gaps)],
        [("best reference", 0.05)], tmp_path / "curves.png", "pick-place")
    assert (tmp_path / "curves.png").stat().st_size > 5_000
    x, mean = drawn["SkiMo-SAC"]
    np.testing.assert_array_equal(x, [100 * k for k in range(1, 11)])
    np.testing.assert_array_equal(mean, [0.0] * 9 + [0.1])
    x, mean = drawn["SPiRL-SAC"]
    np.testing.assert_array_equal(x, [100, 200, 300, 400, 500])
    np.testing.assert_array_equal(mean, [0.0, 0.2, 0.4, 0.0, 0.0])
    x, mean = drawn["gaps"]
    np.testing.assert_array_equal(x, [1, 4])
    np.testing.assert_array_equal(mean, [0.0, 0.5])


def test_curve_spread_is_the_sample_std_of_the_seed_columns():
    row = {"eval_success": 0.25, "eval_success_std": float(np.std([0.5, 0.0])),
           "eval_success/s0": "0.5", "eval_success/s1": "0.0"}
    assert make_results.seed_std(row, "eval_success") == pytest.approx(np.std([0.5, 0.0],
                                                                             ddof=1))
    assert make_results.seed_std({"eval_success_std": "0.1"}, "eval_success") == 0.1
    assert make_results.seed_std({"eval_success": 0.3}, "eval_success") == 0.0


def test_the_health_panels_largest_seed_counts_a_zero():
    """A seed at 0 (no update yet) is a value, not a gap: the largest |value| over the
    seeds is the other seed's, and a row without any is nan."""
    rows = [{"alpha/s0": 0.0, "alpha/s1": 0.5}, {"alpha/s0": "", "alpha/s1": "-2"},
            {"alpha/s0": "", "alpha/s1": ""}]
    largest = make_results._largest(rows, "alpha")
    np.testing.assert_array_equal(largest[:2], [0.5, 2.0])
    assert np.isnan(largest[2])


def test_health_panels_use_a_log_axis_only_where_the_values_span_decades():
    """A fixed alpha (3.0, with float rounding below it) is a flat line on a linear axis
    from 0; a critic whose max |Q| grows from 1e2 to 1e4 is drawn on a log one; a mean Q
    that crosses 0 stays linear (dcsl_jax/plots.py scale_health_axis, which both the run's
    learning_curves.png and the tables' curves use)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from dcsl_jax.plots import scale_health_axis
    fig, (flat, growing, crossing) = plt.subplots(1, 3)
    flat.plot([1, 2, 3], [3.0, 3.0, 2.9999998])
    growing.plot([1, 2, 3], [1e2, 1e3, 1e4])
    growing.axhline(3e4)
    crossing.plot([1, 2, 3], [-0.7, 0.2, 0.8])
    for ax in (flat, growing, crossing):
        scale_health_axis(ax)
    assert flat.get_yscale() == "linear" and flat.get_ylim()[0] == 0.0
    assert flat.get_ylim()[1] > 3.0
    assert growing.get_yscale() == "log"
    assert crossing.get_yscale() == "linear" and crossing.get_ylim()[0] < -0.7
    plt.close(fig)


def test_eval_series_cuts_the_success_band_to_a_rate_and_keeps_each_seed():
    """Two seeds at 0 and 1: the mean ± std band is cut to [0, 1] for success, not for
    timesteps; each seed's curve comes in seed order (s10 after s2)."""
    from dcsl_jax.plots import eval_series
    rows = [{"eval_success": 0.5, "eval_success_std": 0.7, "eval_success/s0": 0.0,
             "eval_success/s1": 1.0, "eval_timesteps": 300.0, "eval_timesteps_std": 400.0}]
    mean, low, high, per_seed = eval_series(rows, "success")
    assert (mean[0], low[0], high[0]) == (0.5, 0.0, 1.0)
    assert [s[0] for s in per_seed] == [0.0, 1.0]
    _, low, high, per_seed = eval_series(rows, "timesteps")
    assert (low[0], high[0], per_seed) == (-100.0, 700.0, [])
    many = [{"eval_success": 0.0, **{f"eval_success/s{k}": float(k) for k in range(11)}}]
    assert [s[0] for s in eval_series(many, "success")[3]] == [float(k) for k in range(11)]
