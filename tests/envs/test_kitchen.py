"""Kitchen env (envs/kitchen.py): layout by joint names, subtask flags/reward, D4RL's
subtask order (and the any-order switch), gym parity, mjx refusal, AsyncVectorEnv adapter,
the task row's downstream settings and the summary's subtasks out of 4."""
import mujoco
import numpy as np
import pytest

pytest.importorskip("gymnasium_robotics")

from dcsl_jax import tasks  # noqa: E402
from dcsl_jax.envs import make_env  # noqa: E402
from dcsl_jax.envs import kitchen as K  # noqa: E402


@pytest.fixture(scope="module")
def env():
    return make_env("kitchen", backend="mujoco")


def test_registry_and_sizes(env):
    assert tasks.ENVS["kitchen"].episode_length == 280
    assert (env.observation_size, env.action_size) == (59, 9)


def test_obs_layout_by_joint_names(env):
    m = env.mj_model
    qpos = np.arange(m.nq, dtype=np.float64) * 0.001 - 0.01
    s = env.reset_to(qpos)
    obs = s.obs
    # robot joints first (D4RL qp), then every object joint's qpos (D4RL obj_qp)
    for i, name in enumerate(K.ROBOT_JOINTS):
        j = m.joint(name)
        assert obs[i] == np.float32(qpos[j.qposadr[0]])
    assert [m.joint(n).qposadr[0] for n in K.OBJECT_JOINTS][0] == 9
    k = m.joint("kettle").qposadr[0]
    np.testing.assert_array_equal(obs[23:30], qpos[k:k + 7].astype(np.float32))
    mw = m.joint("microwave").qposadr[0]
    assert obs[22] == np.float32(qpos[mw])
    # every object qpos column appears exactly once in obs[9:30]
    assert len(env.object_qpos) == 21 and sorted(env.object_qpos) == list(range(9, 30))


def test_matches_gymnasium_robotics_without_noise(env):
    import gymnasium as gym
    import gymnasium_robotics
    gym.register_envs(gymnasium_robotics)
    g = gym.make("FrankaKitchen-v1", robot_noise_ratio=0.0, object_noise_ratio=0.0,
                 tasks_to_complete=list(K.SUBTASKS)).unwrapped
    o, _ = g.reset(seed=0)
    s = env.reset(None)
    rng = np.random.default_rng(0)
    for _ in range(10):
        a = rng.uniform(-1, 1, 9)
        o, r, *_ = g.step(a)
        s = env.step(s, a)
    np.testing.assert_allclose(s.obs, o["observation"][K.GYM_TO_OURS].astype(np.float32),
                               atol=1e-6)
    g.close()


def _at_goals(names, base=None):
    idx, goals, _ = K.subtask_spec()
    q = (K.INIT_QPOS if base is None else base).copy()
    for t in names:
        q[idx[t]] = goals[t]
    return q


def _step_to(env, s, qpos):
    return env.step(s.replace(data=s.data.replace(qpos=qpos)), np.zeros(9))


def test_subtask_flags_and_reward_on_hand_set_states(env):
    s = env.reset(None)
    assert set(K.INFO_KEYS) <= set(s.info) and s.info["completed"] == 0
    idx, goals, thr = K.subtask_spec()
    assert thr == 0.3
    q = K.INIT_QPOS.copy()
    q[idx["microwave"]] = goals["microwave"]
    s = env.reset_to(K.INIT_QPOS)
    # step from a state whose microwave is at its goal: reward 1, flag set, once
    s = s.replace(data=s.data.replace(qpos=q))
    s2 = env.step(s, np.zeros(9))
    assert s2.info["task_microwave"] == 1 and s2.reward == 1
    assert s2.info["task_light_switch"] == 0 and s2.info["completed"] == 1
    s3 = env.step(s2, np.zeros(9))
    assert s3.reward == 0 and s3.info["task_microwave"] == 1   # sticky, not re-rewarded
    # all four at their goals -> success, done
    for t in K.SUBTASKS:
        q[idx[t]] = goals[t]
    s4 = env.step(s3.replace(data=s3.data.replace(qpos=q)), np.zeros(9))
    assert s4.info["success"] == 1 and s4.info["completed"] == 4 and s4.done == 1
    assert s4.reward == 3


def _d4rl_credit(remaining, at_goal, in_order):
    """Oracle, D4RL's loop (kitchen_envs.py KitchenBase._get_reward_n_score): walk the
    remaining subtasks in order; credit one at its goal while all walked so far were."""
    credited, all_so_far = [], True
    for t in remaining:
        if at_goal[t] and (all_so_far or not in_order):
            credited.append(t)
        all_so_far = all_so_far and at_goal[t]
    return credited


@pytest.mark.parametrize("in_order", [True, False])
def test_completed_subtasks_equals_d4rls_loop(in_order):
    rng = np.random.default_rng(0)
    for _ in range(300):
        remaining = list(K.SUBTASKS)
        done = np.zeros(4, bool)
        for _ in range(6):
            at_goal = rng.random(4) < 0.5
            credited = _d4rl_credit(remaining, dict(zip(K.SUBTASKS, at_goal)), in_order)
            remaining = [t for t in remaining if t not in credited]
            done = K.completed_subtasks(done, at_goal, in_order)
            assert [t for t, d in zip(K.SUBTASKS, done) if not d] == remaining


def test_subtasks_count_only_in_kitchen_mixeds_order(env):
    """D4RL's ENFORCE_TASK_ORDER: the light switch (last) done first earns nothing; once
    microwave, kettle and burner are done it counts if it is still on."""
    s = env.reset(None)
    s = _step_to(env, s, _at_goals(["light switch"]))
    assert s.reward == 0 and s.info["task_light_switch"] == 0 and s.info["completed"] == 0
    s = _step_to(env, s, _at_goals(["light switch", "microwave"]))
    assert s.reward == 1 and s.info["task_microwave"] == 1 and s.info["completed"] == 1
    s = _step_to(env, s, _at_goals(["microwave", "kettle", "bottom burner"]))  # light off
    assert s.reward == 2 and s.info["task_light_switch"] == 0 and s.done == 0
    s = _step_to(env, s, _at_goals(list(K.SUBTASKS)))
    assert s.reward == 1 and s.info["success"] == 1 and s.done == 1
    # at reset the same rule: the kettle at its goal without the microwave is not done
    assert env.reset_to(_at_goals(["kettle"])).info["completed"] == 0
    assert env.reset_to(_at_goals(["microwave", "kettle"])).info["completed"] == 2


def test_any_order_switch():
    free = K.Kitchen(enforce_task_order=False)
    s = free.reset(None)
    s = _step_to(free, s, _at_goals(["light switch"]))
    assert s.reward == 1 and s.info["task_light_switch"] == 1
    assert free.reset_to(_at_goals(["kettle"])).info["completed"] == 1


def test_downstream_env_enforces_the_order_and_the_table_can_switch_it():
    from dcsl_jax.agents.env_batch import make_task_env
    assert tasks.TASKS["kitchen"].downstream_env_kwargs == {"enforce_task_order": True}
    assert tasks.TASKS["kitchen"].num_subtasks == len(K.SUBTASKS)
    inner = lambda e: e.env.env
    assert inner(make_task_env("kitchen", "mujoco")).enforce_task_order
    assert not inner(make_task_env("kitchen", "mujoco", enforce_task_order=False)
                     ).enforce_task_order


def test_mjx_backend_refused_with_reason():
    assert not tasks.ENVS["kitchen"].mjx
    with pytest.raises(ValueError, match="'kitchen' does not run under MJX.*backend='mujoco'"):
        make_env("kitchen", backend="mjx")
    from mujoco import mjx
    with pytest.raises(NotImplementedError, match="CYLINDER.*MESH"):
        mjx.put_model(mujoco.MjModel.from_xml_path(K.model_path()))


def test_gymnasium_adapter_vector_env():
    import gymnasium
    from dcsl_jax.envs.gym import GymnasiumEnv
    from dcsl_jax.envs.wrappers import EpisodeWrapper
    length = tasks.ENVS["kitchen"].episode_length
    fn = lambda: GymnasiumEnv(lambda: EpisodeWrapper(make_env("kitchen", "mujoco"), length))
    venv = gymnasium.vector.SyncVectorEnv([fn, fn])
    obs, info = venv.reset(seed=0)
    obs, r, term, trunc, info = venv.step(np.zeros((2, 9), np.float32))
    assert obs.shape == (2, 59) and "task_kettle" in info
    venv.close()


def test_task_table_names_the_kitchen_env_and_minari_layout():
    spec = tasks.ENVS["kitchen"]
    assert tasks.TASKS["kitchen"].minari_obs_keys == K.MINARI_OBS_KEYS
    assert spec.module == K.__name__ and getattr(K, spec.attr) is K.Kitchen


def test_summary_reports_subtasks_completed_out_of_four():
    """The paper's kitchen number reads as subtasks completed of the 4: the summary and its
    text carry 4 x the fraction (the metrics keep the fraction)."""
    from dcsl_jax.agents.config import DownstreamConfig
    from dcsl_jax.agents.stage import format_summary, summarize
    dcfg = DownstreamConfig.for_task("kitchen", seeds=2)
    row = {"episode": 4000, **{f"eval_{k}/s{i}": v for i, vals in enumerate(
        [dict(success=0.5, timesteps=200.0, **{"return": 3.0}, subtasks=0.75),
         dict(success=0.0, timesteps=280.0, **{"return": 2.0}, subtasks=0.5)])
        for k, v in vals.items()}}
    refs = {name: {"success": 0.0, "timesteps": 280.0, "return": 1.0, "subtasks": 0.25}
            for name in ("prior", "random")}
    summary = summarize(dcfg, [row], refs, 1.0, None)
    assert summary["final"]["subtasks"]["per_seed"] == [0.75, 0.5]
    done = summary["final"]["subtasks_completed"]
    # the sample std over the 2 seeds (ddof 1), the bootstrap CI of their mean
    assert done["per_seed"] == [3.0, 2.0] and (done["mean"], done["of"]) == (2.5, 4)
    assert done["std"] == pytest.approx(np.std([3.0, 2.0], ddof=1)) and done["ci95"] == [2.0, 3.0]
    assert summary["final"]["success"]["ci95"] == [0.0, 0.5]
    assert summary["references"]["prior"]["subtasks_completed"] == 1.0
    assert ("subtasks completed (of 4): 2.500 ± 0.707; references: prior 1.000, random 1.000"
            in format_summary(summary).splitlines()[2])
