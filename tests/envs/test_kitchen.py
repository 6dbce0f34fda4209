"""Kitchen env (envs/kitchen.py): layout by joint names, subtask flags/reward, gym parity,
mjx refusal, AsyncVectorEnv adapter."""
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
