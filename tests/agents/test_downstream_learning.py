"""Downstream learning on an easy PointMaze goal: skills from a short extraction on the
generated pointmaze-medium data; skill-prior SAC and the CEM agent each beat the
prior-drawn and random-skill references (agents/). Apart from test_downstream.py's
mechanics so that xdist's workers can take the two files at once (--dist loadfile)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcsl_jax.agents.config import DownstreamConfig
from dcsl_jax.agents.env_batch import make_task_env
from dcsl_jax.agents.stage import downstream
from dcsl_jax.extraction.skillset import SkillSet
from dcsl_jax.extraction.stage import extract
from dcsl_jax.presets import get_config
from tests.xla_cache import optimized


def _leaves_close(a, b, **tol):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), **tol)


@pytest.fixture(scope="module")
def pointmaze_skills(tmp_path_factory):
    """Skills from a short extraction on the generated pointmaze-medium data."""
    cfg = get_config("pointmaze-medium", model=dict(hidden=64, rep_hidden=32, state_latent=32), train=dict(steps=2000, batch_size=128, scan_steps=250, checkpoint_every=2000))
    run = tmp_path_factory.mktemp("extract")
    with optimized():   # run-bound: 2000 steps
        state, _ = extract(cfg, run, progress=False)
    return cfg, state, run


def test_skillset_loads_from_an_extraction_run(pointmaze_skills):
    cfg, state, run = pointmaze_skills
    loaded = SkillSet.load(run)
    assert loaded.cfg == cfg
    _leaves_close(loaded.params, state.params, rtol=0, atol=0)
    obs = jnp.ones((3, 4))
    z = jnp.zeros((3, cfg.model.skill_dim))
    np.testing.assert_array_equal(loaded.target(obs, z), SkillSet.from_state(cfg, state).target(obs, z))
    with pytest.raises(FileNotFoundError, match="not an extraction run"):
        SkillSet.load(run / "nowhere")


@pytest.mark.optimized   # run-bound: 256 episodes
@pytest.mark.slow
def test_sac_beats_the_prior_and_random_skill_references(pointmaze_skills, tmp_path):
    """Easy goal (the cell right of the fixed start), 100-step episodes, 256 episodes.
    Measured 2026-12-15 on the 2-core CPU: SAC 0.69 vs prior 0.06 / random 0.44."""
    cfg, state, _ = pointmaze_skills
    skills = SkillSet.from_state(cfg, state)
    dcfg = DownstreamConfig.for_task("pointmaze-medium", episodes=256, num_envs=16,
                                        eval_every=64, updates_per_episode=4,
                                        episode_length=100)
    env = make_task_env("pointmaze-medium", "mjx", 100, goal_cell=(1, 2))
    _, summary = downstream(dcfg, tmp_path / "sac", skills=skills, env=env, progress=False)
    learned = summary["final"]["success"]["mean"]
    refs = summary["references"]
    assert learned >= max(refs["prior"]["success"], refs["random"]["success"]) + 0.15, summary
    assert summary["beats_references"]
    rows = (tmp_path / "sac" / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + 256 // 64


@pytest.mark.optimized   # run-bound; and the CEM agent's -O0 code turns NaN
@pytest.mark.slow
def test_cem_beats_the_prior_and_random_skill_references(pointmaze_skills, tmp_path):
    """The CEM agent (SkiMo's planner, shrunk: 64 + 8 sequences x 3 iterations, horizon 3)
    on the same easy goal; 64 episodes (32 of them warm-up with pi), scored on 16 fixed
    episodes (the plan's evaluation costs as much as its training: half of them halves
    it). Measured on the 2-core CPU, on 32 episodes: 0.97 after 64 episodes
    (0.81 after 256) vs prior 0.06 / random 0.44."""
    cfg, state, _ = pointmaze_skills
    dcfg = DownstreamConfig.for_task(
        "pointmaze-medium", agent="cem", episodes=64, num_envs=16, eval_every=64,
        eval_episodes=16, updates_per_episode=4, episode_length=100,
        cem=dict(iterations=3, num_samples=64, num_policy=8, num_elites=8, horizon=3,
                 warmup_episodes=32),
        model=dict(horizon=3, distill_steps=200, batch_size=64))
    env = make_task_env("pointmaze-medium", "mjx", 100, goal_cell=(1, 2))
    _, summary = downstream(dcfg, tmp_path / "cem", skills=SkillSet.from_state(cfg, state),
                            env=env, progress=False)
    refs = summary["references"]
    learned = summary["final"]["success"]["mean"]
    assert learned >= max(refs["prior"]["success"], refs["random"]["success"]) + 0.15, summary
