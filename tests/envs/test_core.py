"""Tests of the functional env core on a tiny pendulum-like model (fast on CPU)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from dcsl_jax.envs.core import MjEnv, State
from dcsl_jax.envs.gym import GymnasiumEnv
from dcsl_jax.envs.wrappers import (AutoResetWrapper, EpisodeWrapper, VmapWrapper,
                                    wrap_for_training)

XML = """
<mujoco>
  <option timestep="0.01"/>
  <worldbody>
    <body name="pole" pos="0 0 1">
      <joint name="hinge" type="hinge" axis="0 1 0" damping="0.1"/>
      <geom type="capsule" fromto="0 0 0 0 0 -0.5" size="0.05" mass="1"/>
    </body>
  </worldbody>
  <actuator><motor joint="hinge" gear="1" ctrlrange="-1 1"/></actuator>
</mujoco>
"""


class Pendulum(MjEnv):
    """Toy task: success when the pole angle exceeds 0.5 rad; terminates then."""

    def __init__(self, backend="mjx"):
        super().__init__(mujoco.MjModel.from_xml_string(XML), backend=backend, frame_skip=2)

    observation_size = 2
    action_size = 1

    def reset(self, rng):
        xp = self.xp
        q0 = xp.asarray(np.asarray(jax.random.uniform(rng, (1,), minval=-0.1, maxval=0.1))
                        if xp is np else jax.random.uniform(rng, (1,), minval=-0.1, maxval=0.1))
        data = self.pipeline_init(q0, xp.zeros(1))
        return State(data=data, obs=self._obs(data), reward=xp.float32(0), done=xp.float32(0),
                     info={"success": xp.float32(0)})

    def _obs(self, data):
        return self.xp.concatenate([data.qpos, data.qvel]).astype(self.xp.float32)

    def step(self, state, action):
        xp = self.xp
        data = self.pipeline_step(state.data, action)
        success = (xp.abs(data.qpos[0]) > 0.5).astype(xp.float32)
        return state.replace(data=data, obs=self._obs(data), reward=success, done=success,
                             info={"success": success})


def _rollout(env, actions, rng):
    s = env.reset(rng)
    obs = [np.asarray(s.obs)]
    for a in actions:
        s = env.step(s, a)
        obs.append(np.asarray(s.obs))
    return np.stack(obs), s


def test_mjx_matches_mujoco_and_step_is_pure():
    actions = np.full((20, 1), 0.3, np.float32)
    rng = jax.random.PRNGKey(0)
    o_mjx, _ = _rollout(Pendulum("mjx"), actions, rng)
    cpu = Pendulum("mujoco")
    o_cpu, s = _rollout(cpu, actions, rng)
    np.testing.assert_allclose(o_mjx, o_cpu, atol=1e-4)
    # purity: stepping an older state again gives the same result as the first time
    s0 = cpu.reset(rng)
    s1 = cpu.step(s0, actions[0])
    cpu.step(s1, actions[0])
    s1b = cpu.step(s0, actions[0])
    np.testing.assert_array_equal(s1.obs, s1b.obs)


@pytest.mark.parametrize("backend", ["mjx", "mujoco"])
def test_episode_and_autoreset(backend):
    env = AutoResetWrapper(EpisodeWrapper(Pendulum(backend), episode_length=3))
    step = env.step if backend == "mujoco" else jax.jit(env.step)
    s = env.reset(jax.random.PRNGKey(1))
    dones, truncs, steps = [], [], []
    for _ in range(7):
        s = step(s, np.zeros(1, np.float32))
        dones.append(float(s.done)); truncs.append(float(s.info["truncation"]))
        steps.append(float(s.info["steps"]))
    assert dones == [0, 0, 1, 0, 0, 1, 0]
    assert truncs == dones
    assert steps == [1, 2, 3, 1, 2, 3, 1]


def test_vmap_batch_and_first_mode():
    env = wrap_for_training(Pendulum("mjx"), episode_length=2, batch_size=4, auto_reset="first")
    s = jax.jit(env.reset)(jax.random.PRNGKey(2))
    assert s.obs.shape == (4, 2)
    first = np.asarray(s.obs)
    step = jax.jit(env.step)
    for _ in range(3):  # 2 steps end the episode, 3rd starts from the first state again
        s = step(s, jnp.zeros((4, 1)))
    assert np.all(np.asarray(s.info["steps"]) == 1)
    assert not np.allclose(first[:, 0], first[0, 0])  # per-env randomness
    with pytest.raises(ValueError):
        VmapWrapper(Pendulum("mujoco"))


def test_gymnasium_adapter():
    genv = GymnasiumEnv(lambda: EpisodeWrapper(Pendulum("mujoco"), 5), seed=0)
    obs, info = genv.reset(seed=3)
    assert obs.shape == (2,) and "success" in info
    for t in range(5):
        obs, r, term, trunc, info = genv.step(genv.action_space.sample() * 0)
    assert trunc and not term


def test_with_mjx_numerics_adds_once_and_refuses_existing_numerics():
    import mujoco

    from dcsl_jax.envs.backends import with_mjx_numerics
    xml = "<mujoco><worldbody><geom type='plane' size='1 1 1'/></worldbody></mujoco>"
    assert with_mjx_numerics(xml, max_contact_points=None) == xml
    m = mujoco.MjModel.from_xml_string(with_mjx_numerics(xml, max_contact_points=7, max_geom_pairs=3))
    assert m.numeric("max_contact_points").data[0] == 7 and m.numeric("max_geom_pairs").data[0] == 3
    with pytest.raises(ValueError, match="already has numerics"):
        with_mjx_numerics(with_mjx_numerics(xml, max_geom_pairs=3), max_contact_points=2)
    with pytest.raises(ValueError, match="unknown"):
        with_mjx_numerics(xml, max_contacts=2)
