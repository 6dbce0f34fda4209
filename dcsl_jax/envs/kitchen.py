"""Franka Kitchen (gymnasium-robotics 1.4.2 ``FrankaKitchen-v1``) as a functional env.

Plain MuJoCo only (MJX 3.3.0 cannot load the model; the task table's ``mjx`` column says so).
gymnasium-robotics' model and dynamics with its observation noise off, so ``step`` is pure; a
59-dim observation re-ordered so obs[:30] is D4RL's kitchen state (robot qpos, object qpos);
kitchen-mixed's four subtasks (microwave, kettle, bottom burner, light switch), credited in
that order by default as D4RL's (`completed_subtasks`), sticky flags, reward = subtasks
newly completed, done when all four are. Facts and decisions: docs/envs_kitchen.md.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET

import mujoco
import numpy as np

from dcsl_jax.envs.core import MjEnv, State

__all__ = ["Kitchen", "SUBTASKS", "INFO_KEYS", "ROBOT_JOINTS",
           "OBJECT_JOINTS", "INIT_QPOS", "OBS_SIZE", "GYM_TO_OURS", "MINARI_OBS_KEYS",
           "model_path", "subtask_spec", "completed_subtasks"]

FRAME_SKIP = 40          # franka_env.py FrankaRobot.__init__(frame_skip=40)
ACT_RNG = 2.0            # franka_env.py: act_mid 0, act_rng 2 (action -> rad/s or m/s)
OBS_SIZE = 59
# D4RL KitchenMicrowaveKettleBottomBurnerLightV0.TASK_ELEMENTS (kitchen-mixed-v0), in order
SUBTASKS = ("microwave", "kettle", "bottom burner", "light switch")
INFO_KEYS = tuple("task_" + t.replace(" ", "_") for t in SUBTASKS)
ROBOT_JOINTS = tuple(f"robot:panda0_joint{i}" for i in range(1, 8)) + (
    "robot:panda0_finger_joint1", "robot:panda0_finger_joint2")
OBJECT_JOINTS = ("knob_Joint_1", "bottom_right_burner", "knob_Joint_2", "bottom_left_burner",
                 "knob_Joint_3", "top_right_burner", "knob_Joint_4", "top_left_burner",
                 "light_switch", "light_joint", "slide_cabinet", "left_hinge_cabinet",
                 "right_hinge_cabinet", "microwave", "kettle")
# kitchen_env.py KitchenEnv.__init__: robot_env.init_qpos (gymnasium-robotics 1.4.2)
INIT_QPOS = np.array([
    1.48388023e-01, -1.76848573e00, 1.84390296e00, -2.47685760e00, 2.60252026e-01,
    7.12533105e-01, 1.59515394e00, 4.79267505e-02, 3.71350919e-02, -2.66279850e-04,
    -5.18043486e-05, 3.12877220e-05, -4.51199853e-05, -3.90842156e-06, -4.22629655e-05,
    6.28065475e-05, 4.04984708e-05, 4.62730939e-04, -2.26906415e-04, -4.65501369e-04,
    -6.44129196e-03, -1.77048263e-03, 1.08009684e-03, -2.69397440e-01, 3.50383255e-01,
    1.61944683e00, 1.00618764e00, 4.06395120e-03, -6.62095997e-03, -2.68278933e-04])
# gym 59-dim observation column for each of our 59 columns (docs/envs_kitchen.md)
GYM_TO_OURS = np.concatenate([np.arange(0, 9), np.arange(18, 39), np.arange(9, 18),
                              np.arange(39, 59)])
# Minari kitchen datasets: observations/observation is gym's 59 dims; these keys (with
# column slices, see data/minari.py) give our layout, so obs_slice=30 keeps D4RL's 30.
MINARI_OBS_KEYS = ("observation[0:9]", "observation[18:39]", "observation[9:18]",
                   "observation[39:59]")


def _assets_dir() -> str:
    import gymnasium_robotics

    return os.path.join(os.path.dirname(gymnasium_robotics.__file__), "envs", "assets",
                        "kitchen_franka")


def model_path() -> str:
    """gymnasium-robotics' kitchen MJCF (the file ``FrankaKitchen-v1`` loads)."""
    return os.path.join(_assets_dir(), "kitchen_assets", "kitchen_env_model.xml")


def franka_bounds(nv: int) -> tuple[np.ndarray, np.ndarray]:
    """(pos_bound [9, 2], vel_bound [9, 2]) of the robot dofs from ``franka_config.xml``
    (``FrankaRobot._read_specs_from_config``: entry ``qpos<i>`` for dof i)."""
    root = ET.parse(os.path.join(_assets_dir(), "franka_assets", "franka_config.xml")).getroot()
    pos = np.array([[float(v) for v in root.find(f"qpos{i}").get("pos_bound").split()]
                    for i in range(9)])
    vel = np.array([[float(v) for v in root.find(f"qpos{i}").get("vel_bound").split()]
                    for i in range(9)])
    return pos, vel


def subtask_spec() -> tuple[dict, dict, float]:
    """(qpos indices, goals, threshold) of the four subtasks, from gymnasium-robotics'
    ``kitchen_env.py`` (``OBS_ELEMENT_INDICES``, ``OBS_ELEMENT_GOALS``, ``BONUS_THRESH``)."""
    from gymnasium_robotics.envs.franka_kitchen import kitchen_env as k

    return ({t: np.asarray(k.OBS_ELEMENT_INDICES[t]) for t in SUBTASKS},
            {t: np.asarray(k.OBS_ELEMENT_GOALS[t], np.float64) for t in SUBTASKS},
            float(k.BONUS_THRESH))


def completed_subtasks(before, at_goal, in_order: bool = True) -> np.ndarray:
    """[4] bool: the subtasks completed after a step, from those completed before it and
    those at their goal now (both [4] bool, SUBTASKS order).

    in_order (D4RL's kitchen envs, SPiRL's and SkiMo's ``kitchen-mixed-v0``: KitchenBase
    ``ENFORCE_TASK_ORDER = True``, d4rl/kitchen/kitchen_envs.py ``_get_reward_n_score``):
    going through the subtasks not yet completed, in order, one is credited only if it and
    every uncompleted one before it are at their goal now; so a subtask done early is
    credited once the ones before it are done, if it is still at its goal then. False:
    any subtask at its goal is credited (gymnasium-robotics' FrankaKitchen). Completed
    subtasks stay completed (``REMOVE_TASKS_WHEN_COMPLETE``)."""
    before, at_goal = np.asarray(before, bool), np.asarray(at_goal, bool)
    credit = ~before & at_goal
    if in_order:
        missing = ~before & ~at_goal
        credit &= np.cumsum(missing) == 0      # no uncompleted one before it is missing
    return before | credit


def joint_addresses(m: mujoco.MjModel, names) -> tuple[np.ndarray, np.ndarray]:
    """(qpos addresses, dof addresses) of the joints ``names``, in that order."""
    qpos, dofs = [], []
    for name in names:
        j = m.joint(name).id
        nq = {0: 7, 1: 4, 2: 1, 3: 1}[int(m.jnt_type[j])]
        nd = {0: 6, 1: 3, 2: 1, 3: 1}[int(m.jnt_type[j])]
        qpos += range(m.jnt_qposadr[j], m.jnt_qposadr[j] + nq)
        dofs += range(m.jnt_dofadr[j], m.jnt_dofadr[j] + nd)
    return np.array(qpos), np.array(dofs)


class Kitchen(MjEnv):
    """Functional FrankaKitchen-v1 with kitchen-mixed's four subtasks (docs/envs_kitchen.md);
    `enforce_task_order` (default True, D4RL's): credit them only in SUBTASKS order
    (`completed_subtasks`), False: in any order."""

    def __init__(self, backend: str = "mujoco", terminate_on_success: bool = True,
                 enforce_task_order: bool = True):
        model = mujoco.MjModel.from_xml_path(model_path())
        super().__init__(model, backend=backend, frame_skip=FRAME_SKIP)
        self.terminate_on_success = bool(terminate_on_success)
        self.enforce_task_order = bool(enforce_task_order)
        self.robot_qpos, self.robot_dofs = joint_addresses(model, ROBOT_JOINTS)
        self.object_qpos, self.object_dofs = joint_addresses(model, OBJECT_JOINTS)
        pos, vel = franka_bounds(model.nv)
        self.pos_lo, self.pos_hi = pos[:, 0], pos[:, 1]
        self.vel_lo, self.vel_hi = vel[:, 0], vel[:, 1]
        idx, goals, self.threshold = subtask_spec()
        self.task_indices = [idx[t] for t in SUBTASKS]
        self.task_goals = [goals[t] for t in SUBTASKS]

    @property
    def observation_size(self) -> int:
        return OBS_SIZE

    @property
    def action_size(self) -> int:
        return 9

    # ------------------------------------------------------------------ task
    def subtask_status(self, qpos) -> np.ndarray:
        """[4] bool: is each subtask's element within the threshold of its goal now."""
        qpos = np.asarray(qpos)
        return np.array([np.linalg.norm(qpos[i] - g) < self.threshold
                         for i, g in zip(self.task_indices, self.task_goals)])

    def _info(self, flags: np.ndarray) -> dict:
        info = {k: np.float32(f) for k, f in zip(INFO_KEYS, flags)}
        info["completed"] = np.float32(flags.sum())
        info["success"] = np.float32(flags.all())
        return info

    def _obs(self, data) -> np.ndarray:
        return np.concatenate([data.qpos[self.robot_qpos], data.qpos[self.object_qpos],
                               data.qvel[self.robot_dofs], data.qvel[self.object_dofs]]
                              ).astype(np.float32)

    # ------------------------------------------------------------------ API
    def reset(self, rng=None) -> State:
        return self.reset_to(INIT_QPOS)

    def reset_to(self, qpos, qvel=None) -> State:
        """Start from ``qpos`` (30) / ``qvel`` (29, default 0); subtasks already at their
        goal count as completed at reset (no reward for them), under the same order rule."""
        qvel = np.zeros(self.mj_model.nv) if qvel is None else np.asarray(qvel)
        data = self.pipeline_init(np.asarray(qpos, np.float64), qvel)
        flags = completed_subtasks(np.zeros(len(SUBTASKS), bool),
                                   self.subtask_status(data.qpos), self.enforce_task_order)
        return State(data=data, obs=self._obs(data), reward=np.float32(0),
                     done=np.float32(0), info=self._info(flags))

    def control(self, qpos, action) -> np.ndarray:
        """FrankaRobot.step's position target for joint-velocity ``action`` at ``qpos``."""
        a = np.clip(np.asarray(action, np.float64), -1.0, 1.0) * ACT_RNG
        v = np.clip(a, self.vel_lo, self.vel_hi)
        target = np.asarray(qpos)[self.robot_qpos] + v * self.dt
        return np.clip(target, self.pos_lo, self.pos_hi)

    def step(self, state: State, action) -> State:
        data = self.pipeline_step(state.data, self.control(state.data.qpos, action))
        before = np.array([state.info[k] > 0 for k in INFO_KEYS])
        flags = completed_subtasks(before, self.subtask_status(data.qpos),
                                   self.enforce_task_order)
        info = dict(state.info, **self._info(flags))
        reward = np.float32((flags & ~before).sum())
        done = np.float32(flags.all() and self.terminate_on_success)
        return state.replace(data=data, obs=self._obs(data), reward=reward, done=done,
                             info=info)


def make(name: str = "kitchen", backend: str = "mujoco", **kwargs) -> Kitchen:
    return Kitchen(backend=backend, **kwargs)
