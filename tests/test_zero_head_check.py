"""The zero-head check's rule (experiments/zero_head_check.py): health, one pooled
standard error against LayerNorm + clip, DCSL's seeds above the prior-drawn reference,
and the record it writes from run folders."""
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import zero_head_check as zh  # noqa: E402

from tests.test_learner_study import _arm


def _runs(root: Path, head_dcsl, base_dcsl=((0.6, 0.6), (0.65, 0.65), (0.7, 0.7)),
          head_q=1e4):
    """Run folders of both methods; each curve is (success at 400, at 800) per seed; the
    SPiRL arms are equal, so the DCSL arms decide."""
    q = lambda v: [[v, v]] * 3
    _arm(root / "dcsl-head0", head_dcsl, [[1e3, head_q], [1e3, 1e3], [1e3, 1e3]])
    _arm(root / "dcsl-lnclip", base_dcsl, q(1e3))
    for arm in ("head0", "lnclip"):
        _arm(root / f"spirl-{arm}", base_dcsl, q(1e3))


def test_a_healthy_zero_head_within_a_pooled_se_passes_and_the_record_says_so(tmp_path):
    _runs(tmp_path, ((0.57, 0.57), (0.62, 0.62), (0.67, 0.67)))   # 3 points below, SE 4.1
    assert zh.main(["--out", str(tmp_path)]) == 0
    rec = json.loads((tmp_path / "zero_head_check.json").read_text())
    assert rec["verdicts"]["dcsl"]["passes"] and rec["zero_head_for_every_task"]
    assert rec["picked_on_selection_episodes"] and set(rec["runs"]) == {
        "dcsl-head0", "dcsl-lnclip", "spirl-head0", "spirl-lnclip"}
    assert rec["verdicts"]["dcsl"]["pooled_se"] == pytest.approx(2 ** 0.5 * 0.05 / 3 ** 0.5)


@pytest.mark.parametrize("head, head_q, failed", [
    (((0.3, 0.3), (0.35, 0.35), (0.4, 0.4)), 1e4, "b_within_pooled_se"),  # 30 points below
    (((0.6, 0.6), (0.65, 0.65), (0.7, 0.7)), 5e4, "a_healthy"),           # past the 3e4 bound
    (((0.05, 0.05), (0.95, 0.95), (0.95, 0.95)), 1e4, "c_above_prior"),   # a seed under 0.1
])
def test_the_zero_head_fails_on_each_condition_alone(tmp_path, head, head_q, failed):
    _runs(tmp_path, head, head_q=head_q)
    zh.main(["--out", str(tmp_path)])
    verdict = json.loads((tmp_path / "zero_head_check.json").read_text())["verdicts"]["dcsl"]
    assert not verdict["passes"] and not verdict[failed]
    assert all(v for k, v in verdict.items() if k not in (failed, "passes", "pooled_se"))


def test_a_missing_run_is_named(tmp_path):
    _runs(tmp_path, ((0.6, 0.6),) * 3)
    (tmp_path / "spirl-head0" / "summary.json").unlink()
    with pytest.raises(SystemExit, match="no finished run for spirl-head0"):
        zh.main(["--out", str(tmp_path)])
