"""The execution rule of a method's SkillSet: fixed-length skills (SPiRL, SkiMo, BC) run
exactly H low-level steps, never fewer unless the episode ends; DCSL's end at the target."""
import jax
import jax.numpy as jnp
import numpy as np

from dcsl_jax.agents import skill_env as se
from dcsl_jax.agents.env_batch import HostBatch
from dcsl_jax.envs.pointmaze import PointMaze
from dcsl_jax.envs.wrappers import EpisodeWrapper, SuccessTermination
from dcsl_jax.extraction.dcsl.model import init_params
from dcsl_jax.extraction.skillset import SkillSet
from tests.extraction.method_configs import method_config

RANDOM = se.stateless(lambda obs, rng: jax.random.uniform(rng, (obs.shape[0], 3),
                                                          minval=-1, maxval=1))


def _skills(method, **overrides):
    cfg = method_config(method, **overrides)
    return SkillSet(params=init_params(jax.random.PRNGKey(0), cfg), cfg=cfg)


def _durations(skills, steps, goal_cell=(6, 6), n=3):
    env = HostBatch(EpisodeWrapper(SuccessTermination(
        PointMaze("medium", backend="mujoco", start_cell=(1, 1), goal_cell=goal_cell)), steps))
    keys = jax.random.split(jax.random.PRNGKey(4), n)
    carry, out = se.rollout(env, skills, RANDOM, keys, jax.random.PRNGKey(0), steps,
                            skills.max_skill_steps)
    valid = np.asarray(out.valid)
    rows = [np.asarray(out.transition.duration[:, i])[valid[:, i]].astype(int) for i in range(n)]
    return rows, carry, out


def test_fixed_skills_never_reach_a_target_and_stop_after_h_steps():
    for method in ("spirl", "skimo", "bc"):
        skills = _skills(method)
        h = skills.cfg.relabel.init_length
        assert skills.max_skill_steps == h
        # whatever the predicted target, fixed skills do not end on it
        obs = jnp.zeros((4, 4))
        assert not np.asarray(skills.reached(obs, obs)).any()
        rows, carry, _ = _durations(skills, 47)
        for durations in rows:     # 47 = 4 H + 7 (H = 10) or 23 H + 1 (BC, H = 2)
            np.testing.assert_array_equal(durations[:-1], h)
            assert durations[-1] == 47 - h * (len(durations) - 1) <= h
        assert not np.asarray(carry.alive).any()


def test_a_fixed_skill_is_cut_only_by_the_episode_end():
    """The goal cell next to the start: episodes end on success, mid-skill."""
    skills = _skills("spirl")
    rows, carry, out = _durations(skills, 200, goal_cell=(1, 2))
    stats = se.episode_stats(carry, 200)
    for i, durations in enumerate(rows):
        np.testing.assert_array_equal(durations[:-1], 10)
        if stats["success"][i]:
            assert durations.sum() == stats["timesteps"][i]
            terminal = np.asarray(out.transition.terminal[:, i])[np.asarray(out.valid[:, i])]
            assert terminal[-1] == 1.0 and (terminal[:-1] == 0).all()
    assert np.asarray(stats["success"]).any()          # some skill was cut by the success


def test_dcsl_skills_end_at_their_target_or_the_cap():
    skills = _skills("dcsl", data=dict(termination_threshold=10.0))   # every target counts as reached
    assert skills.max_skill_steps == skills.cfg.relabel.delta_max
    rows, _, _ = _durations(skills, 20)
    for durations in rows:
        np.testing.assert_array_equal(durations, 1)
