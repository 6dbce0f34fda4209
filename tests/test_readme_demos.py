"""bench/readme_demos.py keeps a failed command out of the record the README cites: the
earlier measurement of that command stays, the failure is reported."""
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import readme_demos  # noqa: E402


def test_a_failed_command_is_not_recorded_and_its_earlier_record_stays(tmp_path):
    earlier = {"meta": {"date": "2026-12-24", "runs": [
        {"command": "make extract", "wall_s": 88.0, "rc": 0, "date": "2026-12-24"}]}}
    path = tmp_path / "readme_demos_cpu.json"
    path.write_text(json.dumps(earlier))
    rows = [{"command": "make extract", "wall_s": 2.6, "rc": 2, "date": "2026-12-25"},
            {"command": "make downstream", "wall_s": 366.2, "rc": 0, "date": "2026-12-25"}]
    failed, kept = readme_demos.failed_and_kept(rows)
    assert [r["command"] for r in failed] == ["make extract"]
    runs = readme_demos.merged(path, kept)
    assert [(r["command"], r["wall_s"]) for r in runs] == [("make extract", 88.0),
                                                           ("make downstream", 366.2)]
