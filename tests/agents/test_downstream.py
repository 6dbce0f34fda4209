"""Downstream RL's mechanics at tiny sizes: seeds, resume, evaluation episodes, the
termination threshold, the CLI (agents/). The learning tests (SAC and CEM beat the
references) are in test_downstream_learning.py."""
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcsl_jax.agents.config import DownstreamConfig
from dcsl_jax.agents.stage import downstream, make_stage
from dcsl_jax.agents.train import dcfg_envs, executed_skills, make_train, references
from dcsl_jax.extraction.dcsl.model import init_params
from dcsl_jax.runner import RunDirError, run
from dcsl_jax.extraction.skillset import SkillSet
from tests.helpers import TINY_DOWNSTREAM, tiny_config
from tests.test_cli import _cli, _tiny_sets


def _leaves_close(a, b, **tol):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), **tol)


# ------------------------------------------------------------------ mechanics, tiny


def _tiny(**overrides):
    kw = {**TINY_DOWNSTREAM, **overrides}
    return DownstreamConfig.for_task("pointmaze-medium", **kw)


@pytest.fixture(scope="module")
def random_skills():
    cfg = tiny_config(relabel=dict(delta_max=12))
    return SkillSet(params=init_params(jax.random.PRNGKey(0), cfg), cfg=cfg)


def test_config_defaults_follow_the_task_table():
    pick = DownstreamConfig.for_task("pickplace-rp")
    kitchen = DownstreamConfig.for_task("kitchen")
    assert pick.sac.batch_size == 128 and kitchen.sac.batch_size == 256   # table C.2
    assert kitchen.sac.target_kl == 5.0 and pick.sac.target_kl == 1.0      # SPiRL
    assert pick.episodes == 4000                                           # paper's budget
    # RP's temperature is held (the variant rule's winner); the other tasks tune it
    assert pick.sac.fixed_alpha == 3.0 and kitchen.sac.fixed_alpha is None
    assert DownstreamConfig.for_task("pickplace-mr").sac.fixed_alpha is None
    # Meta-World's critic is bounded (LayerNorm, clipped target); the mazes keep SPiRL's
    for task in ("pickplace-rp", "pickplace-me", "peginsert-mr"):
        s = DownstreamConfig.for_task(task).sac
        assert (s.critic_norm, s.clip_q_target) == ("layer", True)
    for task in ("pointmaze-medium", "antmaze-large", "kitchen"):
        s = DownstreamConfig.for_task(task).sac
        assert (s.critic_norm, s.clip_q_target) == ("none", False)
    again = DownstreamConfig.from_json(pick.to_json())
    assert again == pick and hash(again) == hash(pick)
    with pytest.raises(ValueError, match="multiple of num_envs"):
        DownstreamConfig(eval_every=10, num_envs=4)


def test_seed_k_of_a_vmapped_sweep_equals_the_single_seed_run(random_skills):
    dcfg = _tiny()
    _, _, train = make_train(dcfg, random_skills)
    keys = jnp.stack([jax.random.PRNGKey(k) for k in (3, 4)])
    swept, swept_metrics = jax.jit(jax.vmap(train))(keys)
    single, single_metrics = jax.jit(train)(jax.random.PRNGKey(4))
    assert int(single.updates) > 0 and int(single.episodes) == dcfg.episodes
    _leaves_close(jax.tree_util.tree_map(lambda x: x[1], swept.agent), single.agent,
                  rtol=2e-5, atol=2e-6)
    for key in ("eval_success", "train_return", "critic_loss"):
        np.testing.assert_allclose(swept_metrics[key][1], single_metrics[key], rtol=1e-4,
                                   atol=1e-6)
    # the two seeds really differ
    leaf = np.asarray(jax.tree_util.tree_leaves(swept.agent.q_params)[0])
    assert not np.allclose(leaf[0], leaf[1])


def _rows(run):
    import csv
    with (run / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("backend,collect", [("mjx", "sync"), ("mujoco", "sync")])
def test_kill_and_resume_ends_equal_to_an_uninterrupted_run(tmp_path, random_skills, backend,
                                                            collect):
    """Both env batches (MJX: the seeds vmapped; plain MuJoCo on the host: one after
    another): killed after the first chunk and resumed, a 2-seed run ends bit-equal to the
    uninterrupted one, and on the host its seed 1 is the single-seed run with seed + 1. Streaming
    collection (the envs' states carried across a kill) is killed and resumed as a
    population in tests/paper/test_row.py, the same Stage. The three runs share one Stage
    (built once, so its chunk is traced once), as a process that resumes builds its own:
    the runner's restore, not the Stage's identity, is what is tested."""
    dcfg = _tiny(episodes=8, seeds=2, backend=backend, collect=collect, stream_steps=10)
    stage = make_stage(dcfg, random_skills)
    full, full_summary = run(stage, tmp_path / "full", progress=False)

    def kill(count, state):
        if count == 4:
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        run(stage, tmp_path / "cut", progress=False, on_chunk=kill)
    with pytest.raises(RunDirError, match="already holds a run"):
        downstream(dcfg, tmp_path / "cut", skills=random_skills, progress=False)
    resumed, resumed_summary = run(stage, tmp_path / "cut", progress=False, resume=True)
    _leaves_close(full, resumed, rtol=0, atol=0)
    assert int(full.updates[1]) > 0
    assert full_summary["final"] == resumed_summary["final"]
    rows = _rows(tmp_path / "cut")
    assert [int(float(r["episode"])) for r in rows] == [4, 8]
    assert "eval_success/s1" in rows[0]
    # the runner's and the Stage's files (summary.txt is downstream()'s: the CLI tests)
    for name in ("learning_curves.png", "summary.json", "config.json"):
        assert (tmp_path / "cut" / name).exists(), name
    if backend == "mjx":
        return   # the vmapped sweep's seed k = the single run: test_seed_k_of_a_vmapped_sweep_...
    # seed 1 of the host sweep (the members one after another) is exactly the single-seed
    # run with seed + 1
    downstream(dataclasses.replace(dcfg, seeds=1, seed=1, episodes=4),
               tmp_path / "one", skills=random_skills, progress=False)
    one, swept = _rows(tmp_path / "one")[0], _rows(tmp_path / "full")[0]
    for key in ("critic_loss", "eval_return", "eval_skills", "train_skills", "q"):
        assert float(swept[f"{key}/s1"]) == float(one[key]), key
    assert float(swept["q/s0"]) != float(swept["q/s1"])


def test_evaluation_episodes_are_fixed_and_shared_by_the_references(random_skills):
    dcfg = _tiny()
    envs = dcfg_envs(dcfg)
    a = references(dcfg, random_skills, envs)
    b = references(dataclasses.replace(dcfg, seed=7, seeds=2), random_skills, envs)
    assert a == b                     # neither the training seed nor the sweep changes them
    assert set(a) == {"prior", "random"} and set(a["prior"]) >= {"success", "timesteps", "return"}


def test_termination_threshold_override_reaches_training_evaluation_and_references(
        random_skills):
    """None keeps the skills' own threshold; a threshold no step can miss ends every skill
    at its first step (or the episode's end), in the references, the evaluation and the
    training rollouts."""
    dcfg = _tiny()
    assert executed_skills(dcfg, random_skills) is random_skills
    wide = _tiny(termination_threshold=1e6)
    assert float(executed_skills(wide, random_skills).rule.threshold) == 1e6
    assert float(random_skills.rule.threshold) == pytest.approx(random_skills.cfg.data.termination_threshold)
    envs = dcfg_envs(dcfg)
    own, every = references(dcfg, random_skills, envs), references(wide, random_skills, envs)
    for name in ("prior", "random"):
        # every skill ends at its target, but for each episode's last (its end comes first)
        assert every[name]["ended_target"] + every[name]["ended_episode_end"] == pytest.approx(1.0)
        assert every[name]["ended_cap"] == 0.0 and every[name]["skill_duration"] == 1.0
        assert own[name]["ended_target"] < 0.5
    _, _, train = make_train(wide, random_skills)
    _, metrics = jax.jit(train)(jax.random.PRNGKey(0))
    np.testing.assert_allclose(metrics["eval_skill_duration"], 1.0)
    np.testing.assert_allclose(metrics["train_skill_duration"], 1.0)
    with pytest.raises(ValueError, match="termination_threshold"):
        _tiny(termination_threshold=0.0)


def test_downstream_cli_end_to_end(tmp_path):
    """`downstream` on a fresh run directory runs the extraction first, then SAC."""
    run = tmp_path / "run"
    args = ["downstream", "--env", "pointmaze-medium", "--run", str(run), "--episodes", "4",
            "--num-envs", "2", "--extract-steps", "10", "--data-dir", str(tmp_path / "data"),
            "--no-progress", "--set", "eval_every=2", "--set", "episode_length=20",
            "--set", "eval_episodes=2", "--set", "sac.batch_size=4",
            "--set", "buffer_capacity=256",
            "--extract-set", "data.generator_episodes=6",
            *[a.replace("--set", "--extract-set") for a in _tiny_sets(**{"train.steps": 10})]]
    out = _cli(*args, "--set", "seeds=2")
    assert out.returncode == 0, out.stderr[-2000:]
    assert "beats both references" in out.stdout
    summary = json.loads((run / "summary.json").read_text())
    assert summary["seeds"] == 2 and len(summary["final"]["success"]["per_seed"]) == 2
    assert (run / "extract" / "summary.json").exists() and (run / "learning_curves.png").exists()
    # provenance: the generated data's settings and fingerprint, the skills' run and step
    data = json.loads((run / "extract" / "config.json").read_text())["dataset"]
    assert data["source"] == "generated" and data["transitions"] == 6 * 500
    assert data["generator"] == {"name": "pointmaze-medium", "episodes": 6, "seed": 0,
                                 "backend": None}
    skills = json.loads((run / "config.json").read_text())["extraction"]
    assert skills["run"] == str((run / "extract").resolve()) and skills["step"] == 10
    # its refusals (an occupied run folder, an unknown setting) are one line each:
    # tests/reliability/test_bad_input.py and test_run_folders.py


def test_evaluation_reads_q_against_the_discounted_return_on_terminating_tasks(random_skills):
    """pointmaze ends at success, so every evaluation carries SAC's readings; their
    overestimation is Q(s0, z0) minus the discounted return, and the health rule reads
    them."""
    from dcsl_jax.agents import health
    _, _, train = make_train(_tiny(), random_skills)
    _, metrics = jax.jit(train)(jax.random.PRNGKey(0))
    q0, ret, over = (np.asarray(metrics[f"eval_{k}"])
                     for k in ("q0", "discounted_return", "q_overestimation"))
    assert np.all(np.isfinite(q0)) and np.all(ret >= 0.0)
    np.testing.assert_allclose(over, q0 - ret, rtol=1e-5, atol=1e-5)
    row = {k: float(np.asarray(v)[-1]) for k, v in metrics.items()}
    row["td_rel"] = 0.0     # a critic a few updates old need not fit yet; not read here
    assert health.member_health(row, bound=1e9, r_max=1.0)["healthy"]
    row["eval_q_overestimation"] = 10.0 * (abs(row["eval_discounted_return"]) + 1.0)
    assert not health.member_health(row, bound=1e9, r_max=1.0)["healthy"]


def test_a_halted_seed_counts_as_a_failure_with_a_mark():
    """Seed 1 went non-finite at episode 800 and was still evaluated at 0.9: the summary
    counts it as 0 % at the episode cap, names it, and the paper tables mark it."""
    from dcsl_jax.agents.stage import format_summary, summarize
    from dcsl_jax.paper import tables as paper_tables
    dcfg = DownstreamConfig.for_task("pointmaze-medium", seeds=2)
    row = {"episode": 1600, "halted/s0": -1.0, "halted/s1": 800.0,
           **{f"eval_{k}/s{i}": v for i, vals in enumerate(
               [dict(success=0.5, timesteps=300.0, **{"return": 1.0}),
                dict(success=0.9, timesteps=100.0, **{"return": 2.0})])
              for k, v in vals.items()}}
    refs = {name: {"success": 0.0, "timesteps": 600.0, "return": 0.0}
            for name in ("prior", "random")}
    summary = summarize(dcfg, [row], refs, 1.0, None)
    assert summary["flagged"] == {1: 800}
    assert summary["final"]["success"]["per_seed"] == [0.5, 0.0]
    assert summary["final"]["timesteps"]["per_seed"] == [300.0, dcfg.steps_per_episode]
    assert summary["final"]["return"]["per_seed"] == [1.0, 2.0]      # as evaluated
    assert "seed 1 at episode 800" in format_summary(summary)
    summary["health"] = {"per_seed": [{"healthy": True}, {"healthy": False}]}
    loaded = json.loads(json.dumps(summary))            # as a cell's JSON holds it
    assert [paper_tables.seed_mark(loaded, k) for k in (0, 1)] == ["", "†*"]
