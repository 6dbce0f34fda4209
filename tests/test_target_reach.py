"""experiments/target_reach.py's reading of the per-dim gaps to a skill's predicted target."""
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import target_reach  # noqa: E402


def test_the_reading_of_two_known_skills():
    gaps = np.zeros((2, 30, 2))
    gaps[0, :, 0] = 0.5
    gaps[0, 9] = (0.01, 0.0)          # skill 0: closest at step 10, within the threshold
    gaps[1, :, 1] = 0.3               # skill 1: never closer than 0.1 (= 5x)
    gaps[1, 29, 1] = 0.1
    r = target_reach.reading(gaps, threshold=0.02, dims=[0, 3])
    assert r["skills"] == 2
    assert r["ever_under_1x"] == 0.5 and r["ever_under_5x"] == 0.5
    np.testing.assert_allclose(r["closest_median"], (0.01 + 0.1) / 2)
    assert r["closest_step_median"] == (10 + 30) / 2
    np.testing.assert_allclose(r["at_cap_median"], (0.5 + 0.1) / 2)
    np.testing.assert_allclose(r["per_dim_gap_at_closest_median"]["3"], 0.05)
