"""bench/ci_suite.py reads a .ci/run log: pytest's last summary line and its slowest
tests; a log without a summary (pytest never ran) is refused."""
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import ci_suite  # noqa: E402

LOG = """touch .venv/.installed
.venv/bin/python -m pytest tests -n 2 --dist loadfile
============================= slowest 15 durations =============================
226.13s call     tests/agents/test_downstream_learning.py::test_cem_beats[x]
152.72s setup    tests/extraction/test_baseline_experiments.py::test_quick_table
549 passed, 1 skipped, 13 warnings in 1748.88s (0:29:08)
"""


def test_the_summary_and_the_slowest_tests_are_read_off_the_log():
    out = ci_suite.parse_log(LOG)
    assert out["tests_s"] == 1748.88
    assert (out["passed"], out["skipped"], out["failed"], out["errors"]) == (549, 1, 0, 0)
    assert out["slowest"] == [
        {"test": "tests/agents/test_downstream_learning.py::test_cem_beats[x]",
         "when": "call", "s": 226.13},
        {"test": "tests/extraction/test_baseline_experiments.py::test_quick_table",
         "when": "setup", "s": 152.72}]
    failed = ci_suite.parse_log("==== 2 failed, 540 passed in 10.5s ====\n")
    assert failed["failed"] == 2 and failed["passed"] == 540 and failed["slowest"] == []


def test_a_log_where_pytest_never_ran_is_refused():
    with pytest.raises(ValueError, match="no pytest summary"):
        ci_suite.parse_log("make: *** [setup] Error 1\n")
