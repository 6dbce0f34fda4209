"""The learner study's rule (experiments/learner_study.py): which arms are eligible, who
wins a tie, and `select` over finished and over cut arms."""
import csv
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import learner_study as ls  # noqa: E402

from dcsl_jax.agents.config import DownstreamConfig


def _record(finals, eligible=True, sd=None):
    mean = sum(finals) / len(finals)
    sd = 0.05 if sd is None else sd
    return {"mean_final": mean, "sd_final": sd, "sem_final": sd / len(finals) ** 0.5,
            "eligible": eligible}


def test_the_winner_is_the_best_eligible_arm_and_an_earlier_one_within_a_pooled_se_wins_ties():
    names = list(ls.ARMS)
    results = {names[0]: _record([0.9, 0.9, 0.9], eligible=False),   # best, but unhealthy
               names[1]: _record([0.40, 0.42, 0.44]),
               names[4]: _record([0.60, 0.62, 0.64])}
    assert ls.choose(results) == names[4]          # 0.18 apart: far beyond a pooled SE
    results[names[1]] = _record([0.58, 0.60, 0.62])      # 0.02 below: within one pooled SE
    assert ls.choose(results) == names[1]          # the earlier (cheaper) arm
    assert ls.choose({names[0]: _record([0.5], eligible=False)}) is None


def _arm(folder: Path, curves, q_abs_max, seeds=3, summary=True):
    """An arm's run folder: config.json, metrics.csv (per-seed columns every 400
    episodes), and, when finished, summary.json with the health the stage writes."""
    folder.mkdir(parents=True)
    dcfg = DownstreamConfig.for_task("pickplace-rp", seeds=seeds, eval_seed=ls.SELECT_SEED)
    (folder / "config.json").write_text(dcfg.to_json())
    rows = []
    for i, (succ, q) in enumerate(zip(zip(*curves), zip(*q_abs_max))):
        row = {"episode": 400 * (i + 1)}
        for k in range(seeds):
            row.update({f"eval_success/s{k}": succ[k], f"q_abs_max/s{k}": q[k],
                        f"halted/s{k}": -1.0, f"td_rel/s{k}": 0.01})
        rows.append(row)
    with (folder / "metrics.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    if summary:
        healthy = [all(v <= 3e4 for v in qs) for qs in q_abs_max]
        (folder / "summary.json").write_text(json.dumps({
            "seeds": seeds, "eval_episodes": dcfg.num_eval, "episodes": rows[-1]["episode"],
            "references": {"prior": {"success": 0.1}, "random": {"success": 0.0}},
            "health": {"per_seed": [{"healthy": h, "first_unhealthy": None if h else
                                     {"episode": 800, "reasons": ["max |Q|"]}}
                                    for h in healthy]}}))


def test_select_over_finished_arms_writes_the_table_and_the_winners_settings(tmp_path, capsys):
    ok = [[0.3, 0.5, 0.6]] * 3
    _arm(tmp_path / "stream256", ok, [[1e4, 5e4, 9e4]] + [[1e3] * 3] * 2)   # seed 0 runs away
    _arm(tmp_path / "stream256-ln", ok, [[1e3] * 3] * 3)
    _arm(tmp_path / "stream256-clip", [[0.3, 0.6, 0.1]] * 3, [[1e3] * 3] * 3)  # unlearns
    assert ls.main(["select", "--out", str(tmp_path)]) == 0
    record = json.loads((tmp_path / "study.json").read_text())
    assert record["winner"] == "stream256-ln"
    arms = record["arms"]
    assert not arms["stream256"]["eligible"] and not arms["stream256"]["per_seed"][0]["healthy"]
    assert arms["stream256-clip"]["per_seed"][0]["unlearned"]
    assert arms["stream256-ln"]["mean_final"] == pytest.approx(0.6)
    out = capsys.readouterr().out
    assert "settings: --set collect=stream --set num_envs=256 --set sac.critic_norm=layer" in out
    assert "| stream256 |" in (tmp_path / "study.md").read_text()


def test_select_at_an_episode_judges_cut_arms_on_their_rows_up_to_it(tmp_path, monkeypatch):
    monkeypatch.setattr(ls, "arm_bound", lambda folder, skills: (3e4, 10.0))
    _arm(tmp_path / "sync200", [[0.5, 0.4, 0.0]] * 3, [[1e3, 4e4, 1e6]] + [[1e3] * 3] * 2,
         summary=False)                                  # past the bound at 800
    _arm(tmp_path / "stream256-ln", [[0.4, 0.5, 0.5]] * 3, [[1e3, 2e3, 5e4]] * 3,
         summary=False)                                  # past it only after 800
    _arm(tmp_path / "sync16", [[0.4]] * 3, [[1e3]] * 3, summary=False)      # only to 400
    assert ls.main(["select", "--out", str(tmp_path), "--at", "800",
                    "--skills", str(tmp_path)]) == 0
    record = json.loads((tmp_path / "study_at_800.json").read_text())
    assert record["at_episode"] == 800 and "sync16" in record["arms_short_of_it"]
    assert record["winner"] == "stream256-ln"
    bad = record["arms"]["sync200"]["per_seed"][0]["first_unhealthy"]
    assert bad["episode"] == 800 and "bound" in bad["reasons"][0]
    assert record["arms"]["stream256-ln"]["episodes"] == 800
    with pytest.raises(SystemExit, match="--skills"):
        ls.main(["select", "--out", str(tmp_path), "--at", "800"])
