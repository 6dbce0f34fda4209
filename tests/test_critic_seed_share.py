"""experiments/critic_seed_share.py: the unpaired share difference, Fisher's exact p and
the per-seed reading of a run's files."""
import csv
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import critic_seed_share as css  # noqa: E402


def test_arms_that_all_agree_give_a_zero_width_interval():
    assert css.share_difference_ci([1, 1, 1, 1], [0, 0, 0, 0]) == [1.0, 1.0]


def test_equal_arms_give_an_interval_around_0():
    low, high = css.share_difference_ci([1, 0, 1, 0, 1, 0], [0, 1, 0, 1, 0, 1])
    assert low < 0 < high and low == pytest.approx(-high)


def test_the_interval_moves_with_the_first_arm():
    """first − second: a better first arm lifts both ends."""
    base = css.share_difference_ci([1, 0, 0, 0], [1, 0, 0, 0])
    better = css.share_difference_ci([1, 1, 1, 0], [1, 0, 0, 0])
    assert better[0] > base[0] and better[1] > base[1]


@pytest.mark.parametrize("table, p", [((4, 4, 0, 4), 0.028571), ((5, 5, 2, 5), 0.166667),
                                      ((2, 4, 2, 4), 1.0), ((3, 8, 1, 8), 0.569231)])
def test_fisher_exact_p_of_known_tables(table, p):
    """Values of scipy.stats.fisher_exact(..., alternative='two-sided')."""
    assert css.fisher_exact_p(*table) == pytest.approx(p, abs=1e-6)


def _run(folder: Path, success, train, seed=3):
    folder.mkdir()
    refs = {"prior": {"success": 0.0}, "random": {"success": 0.1}}
    (folder / "summary.json").write_text(json.dumps({
        "final": {"success": {"per_seed": success}}, "references": refs,
        "health": {"per_seed": [{"healthy": True}] * len(success)}}))
    (folder / "config.json").write_text(json.dumps({"seed": seed, "extraction": {"step": 1}}))
    with (folder / "metrics.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, ["episode", "train_success/s0", "train_success/s1"])
        w.writeheader()
        for episode, (s0, s1) in zip((400, 800), train):
            w.writerow({"episode": episode, "train_success/s0": s0, "train_success/s1": s1})
    return folder


def test_an_arm_reads_success_against_the_better_reference_and_the_first_success(tmp_path):
    arm = css.read_arm(_run(tmp_path / "a", [0.5, 0.1], [(0.0, 0.0), (0.2, 0.0)]))
    s0, s1 = arm["seeds"]
    assert (s0["seed"], s0["learns"], s0["first_success_episode"]) == (3, True, 800)
    # 0.1 equals the better reference: not above it
    assert (s1["seed"], s1["learns"], s1["first_success_episode"]) == (4, False, None)
    c = css.compare("a", arm, "b", css.read_arm(_run(tmp_path / "b", [0.0, 0.0], [(0, 0), (0, 0)])))
    assert c["learning_seeds"] == [1, 0] and c["share_difference"] == 0.5
