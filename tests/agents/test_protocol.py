"""The downstream protocol against the references: no task pays for avoiding success, the
high-level policy and critic see the task's goal, and pi equals the prior at
initialisation under every extraction switch."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcsl_jax.agents import sac
from dcsl_jax.agents.config import DownstreamConfig
from dcsl_jax.agents.env_batch import make_task_env
from dcsl_jax.agents.sac_agent import make_sac_agent, network_input
from dcsl_jax.agents.skill_env import high_level_obs, rollout, stateless
from dcsl_jax.agents.train import dcfg_envs, make_train
from dcsl_jax.presets import get_config
from dcsl_jax.data.generate.metaworld import scripted_policy
from dcsl_jax.data.normalize import ObsNorm
from dcsl_jax.envs.wrappers import EpisodeWrapper, SuccessTermination
from dcsl_jax.extraction.dcsl.model import init_params
from dcsl_jax.extraction.skillset import SkillSet
from dcsl_jax.tasks import TASKS
from tests.helpers import TINY, TINY_DOWNSTREAM, tiny_config

GAMMA = 0.99


def _value(rewards, dones, truncated) -> float:
    """What the critic learns an episode is worth from its start: the discounted return,
    plus, where the time limit (not the task) ended it, the bootstrap of staying in its
    last state (its last reward forever)."""
    value, disc = 0.0, 1.0
    for r in rewards:
        value += disc * r
        disc *= GAMMA
    if truncated:
        value += disc * rewards[-1] / (1.0 - GAMMA)
    return value


def _episode(env, goal_shift):
    """Meta-World's scripted pick-place policy, told a goal shifted by `goal_shift`
    (0: it succeeds; a shift: it carries the object there and hovers)."""
    policy = scripted_policy("pick-place-v3", xp=np)
    state = env.reset(jax.random.PRNGKey(3))
    rewards, success = [], []
    for _ in range(200):
        obs = np.asarray(state.obs).copy()
        obs[-3:] += goal_shift
        state = env.step(state, np.clip(policy(obs), -1, 1))
        rewards.append(float(state.reward))
        success.append(float(state.info["success"]))
        if float(state.done):
            break
    return rewards, success, float(state.info["truncation"]) > 0


def test_no_task_pays_more_for_hovering_near_the_goal_than_for_reaching_it():
    """Under the task's reward and termination, a scripted success is worth more than
    carrying the object to 12 cm above the goal and hovering there. The old reading (end
    the dense-reward episode at success) fails this: the check can fail."""
    env = make_task_env("pickplace-rp", "mujoco")
    assert not TASKS["pickplace-rp"].terminate_on_success
    win_r, win_s, win_trunc = _episode(env, 0.0)
    hover_r, hover_s, hover_trunc = _episode(env, np.array([0.0, 0.0, 0.12]))
    assert max(win_s) == 1.0 and max(hover_s) == 0.0 and np.mean(hover_r[-20:]) > 1.0
    assert _value(win_r, None, win_trunc) > _value(hover_r, None, hover_trunc)
    # success-terminated dense episodes: the episode ends, the hover bootstraps forever
    old = EpisodeWrapper(SuccessTermination(env.env), 200)
    old_win, _, old_trunc = _episode(old, 0.0)
    assert not old_trunc and _value(old_win, None, False) < _value(hover_r, None, hover_trunc)
    for name, task in TASKS.items():            # sparse tasks may end at success
        assert task.terminate_on_success or task.downstream_reward != "sparse: 1 at the goal", name


@pytest.fixture(scope="module")
def pick_skills():
    """Random-init skills at the pick-place preset's dims (18-dim view, skill dim 2)."""
    cfg = get_config("pickplace-rp", **{k: v for k, v in TINY.items() if k != "model.skill_dim"})
    return SkillSet(params=init_params(jax.random.PRNGKey(0), cfg), cfg=cfg)


def _pi_equals_prior(agent, skills, obs):
    state = agent.init(jax.random.PRNGKey(1))
    scfg = dataclasses.replace(TINY_SAC, policy_hidden=skills.cfg.model.hidden,
                               policy_layers=skills.cfg.model.mlp_layers)
    mean, log_std = sac.policy_dist(scfg, state.policy_params, network_input(skills, obs))
    p_mean, p_log_std = skills.prior(obs[..., :skills.obs_dim])
    np.testing.assert_allclose(mean, p_mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(log_std, p_log_std, rtol=1e-5, atol=1e-6)
    return state


TINY_SAC = sac.SACConfig(batch_size=8, critic_hidden=16)


def test_pi_equals_the_prior_at_init_with_the_goal_in_its_input(pick_skills):
    dcfg = DownstreamConfig.for_task("pickplace-rp", **TINY_DOWNSTREAM)
    assert dcfg.goal_dims == (36, 37, 38)
    agent = make_sac_agent(dcfg, pick_skills)
    obs = jax.random.normal(jax.random.PRNGKey(2), (5, 18 + 3))
    state = _pi_equals_prior(agent, pick_skills, obs)
    # the goal reaches the critic: Q changes when only the goal dims change
    z = jnp.zeros((5, pick_skills.skill_dim))
    q = sac.q_values(TINY_SAC, state.q_params, network_input(pick_skills, obs), z)
    moved = obs.at[:, 18:].add(1.0)
    q_moved = sac.q_values(TINY_SAC, state.q_params, network_input(pick_skills, moved), z)
    assert not np.allclose(q, q_moved)


def test_the_skill_transitions_carry_the_episodes_goal(pick_skills):
    """Pick-place (plain MuJoCo): each stored skill transition holds the goal its env's
    reset drew (obs[36:39]) after the skills' 18 dims, and the SAC buffer is that wide."""
    dcfg = DownstreamConfig.for_task("pickplace-rp", **TINY_DOWNSTREAM, backend="mujoco")
    envs = dcfg_envs(dcfg)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    random_z = lambda obs, rng: jax.random.uniform(rng, (obs.shape[0], 2), minval=-1, maxval=1)
    _, out = rollout(envs, pick_skills, stateless(random_z), keys, jax.random.PRNGKey(1), 12, 4,
                     goal_dims=dcfg.goal_dims)
    goals = np.asarray(envs.reset(keys).obs)[:, 36:39]
    valid = np.asarray(out.valid)
    for e in range(2):
        rows = np.asarray(out.transition.obs)[:, e][valid[:, e]]
        assert rows.shape[1] == 21 and len(rows) >= 3
        np.testing.assert_allclose(rows[:, 18:], np.broadcast_to(goals[e], (len(rows), 3)))
    assert goals[0].tolist() != goals[1].tolist()
    buffer = make_sac_agent(dcfg, pick_skills).init_buffer()
    assert buffer.data.obs.shape[1] == 21


def test_high_level_view_appends_only_the_goal_dims(pick_skills):
    env_obs = jnp.arange(39.0)[None]
    skills_view, view = high_level_obs(pick_skills, env_obs, (36, 37, 38))
    np.testing.assert_array_equal(skills_view, env_obs[:, :18])
    np.testing.assert_array_equal(view, jnp.concatenate([env_obs[:, :18], env_obs[:, 36:]], 1))


def test_pi_equals_the_prior_at_init_with_obs_norm():
    """Skills extracted with obs_norm: the prior normalises its input, so pi must too."""
    cfg = tiny_config(data=dict(obs_norm=True))
    norm = ObsNorm(mean=jnp.array([1.0, -2.0, 0.5, 3.0]), std=jnp.array([2.0, 0.5, 1.0, 4.0]))
    skills = SkillSet(params=init_params(jax.random.PRNGKey(0), cfg), obs_shift=norm.mean,
                      obs_scale=norm.std, cfg=cfg)
    dcfg = DownstreamConfig.for_task("pointmaze-medium", **TINY_DOWNSTREAM)
    obs = 3.0 * jax.random.normal(jax.random.PRNGKey(4), (6, 4)) + norm.mean
    _pi_equals_prior(make_sac_agent(dcfg, skills), skills, obs)


def test_beating_the_references_needs_every_seed_past_the_noise_margin():
    from dcsl_jax.agents.stage import beats_references
    refs = lambda p, r: {"prior": {"success": p}, "random": {"success": r}}
    assert not beats_references([0.0, 0.1875], refs(0.0, 0.0), 32)    # 0.094 +- 0.094
    assert not beats_references([0.0625, 0.5], refs(0.0, 0.0), 32)    # 2 of 32: within noise
    assert beats_references([0.09375, 0.5], refs(0.0, 0.0), 32)       # 3 of 32 on every seed
    assert not beats_references([0.5, 0.55], refs(0.44, 0.1), 32)     # margin 0.175 at 0.44
    assert beats_references([0.7, 0.8], refs(0.44, 0.1), 32)


def test_cem_runs_on_a_task_whose_observations_carry_a_goal(pick_skills):
    """The CEM agent's latent model reads the skills' 18 dims of the 21-dim high-level
    observations (plain MuJoCo pick-place, tiny planner)."""
    from tests.agents.test_cem_agent import TINY_CEM, TINY_MODEL
    dcfg = DownstreamConfig.for_task("pickplace-rp", agent="cem", backend="mujoco",
                                     **{**TINY_DOWNSTREAM, "sac": {}, "num_envs": 2,
                                        "episodes": 2, "eval_every": 2, "eval_episodes": 2,
                                        "episode_length": 12},
                                     cem={**TINY_CEM, "warmup_episodes": 0}, model=TINY_MODEL)
    init, chunk, _ = make_train(dcfg, pick_skills, dcfg_envs(dcfg))
    state, metrics = chunk(init(jax.random.PRNGKey(0)), 2)
    assert state.buffer.data.obs.shape[-1] == 21 and np.isfinite(float(metrics["eval_return"]))


def test_a_flat_bc_policy_is_refused_skill_level_training_and_allowed_evaluation():
    from dcsl_jax.agents.stage import check_skills
    from dcsl_jax.extraction.methods import get_method
    bc = SkillSet(params={}, cfg=get_config("pointmaze-medium", method="bc"))
    with pytest.raises(ValueError, match="--method bc"):
        check_skills(bc, DownstreamConfig.for_task("pointmaze-medium"))
    check_skills(bc, DownstreamConfig.for_task("pointmaze-medium",
                                               **get_method("bc").downstream))
    check_skills(SkillSet(params={}, cfg=tiny_config()),
                 DownstreamConfig.for_task("pointmaze-medium"))
