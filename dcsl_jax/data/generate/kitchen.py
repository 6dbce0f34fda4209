"""Kitchen "mixed" dataset from a scripted IK controller (no demonstrations are downloadable).

Controller (:class:`ScriptedKitchen`)
-------------------------------------
Each subtask is a short list of end-effector waypoints (position of MuJoCo's
``end_effector`` site, a gripper orientation, gripper open/closed), built from the
model's own site / joint positions at reset (never from hard-coded world coordinates):

* microwave -- fingers around the vertical door handle (``microhandle_site``), close,
  pull the handle along the door's arc about the hinge (the ``microwave`` joint's anchor,
  z axis) to -0.9 rad, open, back off;
* kettle -- gripper pointing down, fingers across the handle bar (``kettle_site``),
  close, lift, carry to the top-left burner (the goal's xy, ``OBS_ELEMENT_GOALS``), lower,
  open, lift away;
* bottom burner -- fingers around knob 2's bar (``knob2_site``), close, twist the wrist
  about the knob axis by :data:`KNOB_TWIST`, open, back off;
* light switch -- fingers closed, touch the switch lever (``light_site``) from its +x
  side and sweep it toward -x, back off.

Waypoints are reached with damped-least-squares IK on ``mj_jacSite`` (position and
orientation, 6 x 7 Jacobian of the arm, damping :data:`IK_DAMPING`), the Cartesian error
times a gain, capped in speed; the joint velocity / ``ACT_RNG`` is the arm action, the
two finger actions are +1 (open) or -1 (close). A waypoint is done when the site is
within its tolerance or after its step budget. Between subtasks the arm goes back to a
home pose. Per episode the gains and waypoint offsets are jittered (seeded) for
diversity.

"Mixed" data (D4RL's kitchen-mixed idea)
----------------------------------------
Episode e does a random ordering of a random subset of the four subtasks (2-3 of them,
:func:`episode_plan`). The evaluation task's full ordering (microwave, kettle, bottom
burner, light switch, :data:`HELD_OUT`) is never drawn (rejected), so it never appears as
a whole in the data; every pair/triple of it may. After its plan the arm stays at home.

Rows: ``observations`` = the env's 59-dim obs (D4RL's 30 first, envs/kitchen.py),
``actions`` (noisy, clipped, what the env executed), ``rewards`` (newly completed
subtasks), ``terminals`` False, ``timeouts`` True at each episode's last step (280
steps), ``infos/qpos``, ``infos/qvel``, ``infos/completed`` [N, 4] per-subtask flags.
Noise: ``N(0, noise^2)`` on every action dim (default :data:`ACTION_NOISE`), ``noise=0``
for clean runs. Episodes are seeded by ``(seed, episode index)``: identical for any
number of worker processes.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time

import numpy as np

VERSION = 1
DEFAULT_EPISODES = 600
ACTION_NOISE = 0.1
JITTER = 0.2               # per-episode relative jitter of IK gain, speed cap, approach point
IK_DAMPING = 0.05
INTEGRAL_GAIN = 20.0       # 1/s^2 on the accumulated Cartesian error (clipped 2 cm s)
KNOB_TWIST = 1.4           # rad of wrist twist on the knob (goal -0.88, threshold 0.3)
MICRO_GRASP_UP = 0.09     # grasp the handle this far above its centre (arm reach)
MICRO_GRASP_BACK = 0.015  # site this far in front of the handle axis (tips clear the door)
MICROWAVE_OPEN = -1.2      # rad the handle is pulled to (goal -0.75, threshold 0.3)
ROT_TOL = 0.08             # rad: a waypoint's orientation is reached within this
HELD_OUT = ("microwave", "kettle", "bottom burner", "light switch")
SUBSET_SIZES = (2, 3)     # subtasks per episode (4 do not fit in 280 steps, see docs)

# gripper frames (columns = site x, y, z axes in world): z is where the fingers point,
# y the direction the fingers open along.
R_FORWARD = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])  # z->+y, y->+x
R_DOWN = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])   # z->-z, y->+y


def rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_angle(r: np.ndarray, target: np.ndarray) -> float:
    """Angle (rad) of the rotation taking frame ``r`` to ``target``."""
    c = (np.trace(r.T @ target) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def episode_plan(rng: np.random.Generator, subtasks=HELD_OUT) -> tuple[str, ...]:
    """A random ordering of a random subset (size in SUBSET_SIZES) of ``subtasks``, never
    the held-out full ordering."""
    while True:
        k = int(rng.choice(SUBSET_SIZES))
        plan = tuple(subtasks[i] for i in rng.permutation(len(subtasks))[:k])
        if plan != HELD_OUT:
            return plan


class ScriptedKitchen:
    """Waypoint + DLS-IK controller on an env's model (its own scratch MjData)."""

    def __init__(self, env, rng: np.random.Generator | None = None, jitter: float = 0.0):
        import mujoco

        self.mujoco = mujoco
        self.env = env
        self.m = env.mj_model
        self.d = mujoco.MjData(self.m)
        self.site = self.m.site("end_effector").id
        self.arm = env.robot_dofs[:7]
        self.jacp = np.zeros((3, self.m.nv))
        self.jacr = np.zeros((3, self.m.nv))
        self.kp = self.m.actuator_gainprm[:7, 0].copy()  # arm position-actuator gains
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.jitter = float(jitter)
        self.gain = 5.0 * (1.0 + self.jitter * self.rng.uniform(-1, 1))
        self.vmax = 0.5 * (1.0 + self.jitter * self.rng.uniform(-1, 1))
        self.queue: list = []
        self.steps_in = 0
        self.integral = np.zeros(3)

    # ---------------------------------------------------------------- kinematics
    def _fk(self, qpos):
        mj, m, d = self.mujoco, self.m, self.d
        d.qpos[:] = qpos
        mj.mj_kinematics(m, d)
        mj.mj_comPos(m, d)
        return d.site_xpos[self.site].copy(), d.site_xmat[self.site].reshape(3, 3).copy()

    def _hold(self, qpos) -> np.ndarray:
        """Arm joint velocity whose position target holds the arm against gravity: the
        position actuators give kp (ctrl - q) = kp v dt, which must equal qfrc_bias at rest."""
        mj, m, d = self.mujoco, self.m, self.d
        d.qpos[:] = qpos
        d.qvel[:] = 0.0
        mj.mj_fwdPosition(m, d)
        mj.mj_fwdVelocity(m, d)
        return d.qfrc_bias[self.arm] / (self.kp * self.env.dt)

    def ik_action(self, qpos, target, rot, grip: float) -> np.ndarray:
        p, r = self._fk(qpos)
        self.mujoco.mj_jacSite(self.m, self.d, self.jacp, self.jacr, self.site)
        err = target - p
        self.integral = np.clip(self.integral + err * self.env.dt, -0.02, 0.02)
        v = self.gain * err + INTEGRAL_GAIN * self.integral
        speed = np.linalg.norm(v)
        if speed > self.vmax:
            v *= self.vmax / speed
        w = 0.5 * sum(np.cross(r[:, i], rot[:, i]) for i in range(3)) * self.gain
        wn = np.linalg.norm(w)
        if wn > 2.0:
            w *= 2.0 / wn
        jac = np.vstack([self.jacp[:, self.arm], self.jacr[:, self.arm]])
        dq = jac.T @ np.linalg.solve(jac @ jac.T + IK_DAMPING ** 2 * np.eye(6),
                                     np.concatenate([v, w]))
        a = np.zeros(9)
        a[:7] = np.clip((dq + self._hold(qpos)) / 2.0, -1.0, 1.0)
        a[7:] = grip
        return a

    def _jit(self, scale=1.0):
        return self.jitter * scale * self.rng.uniform(-1, 1, 3) * 0.01

    # ---------------------------------------------------------------- waypoints
    def waypoints(self, task: str, qpos) -> list:
        """[(position, rotation, grip, tolerance, max steps)] for ``task`` at ``qpos``."""
        self._fk(qpos)
        d, m = self.d, self.m
        site = lambda n: d.site_xpos[m.site(n).id].copy()
        OPEN, CLOSE = 1.0, -1.0
        if task == "microwave":
            h = site("microhandle_site") + np.array([0.0, 0.0, MICRO_GRASP_UP])
            j = m.joint("microwave").id
            anchor = d.xanchor[j].copy()
            rel = h - anchor
            pre = h + np.array([0.0, -0.12, 0.0]) + self._jit()
            grasp = h + np.array([0.0, -MICRO_GRASP_BACK, 0.0])
            out = [(pre, R_FORWARD, OPEN, 0.02, 40), (grasp, R_FORWARD, OPEN, 0.006, 25),
                   (grasp, R_FORWARD, CLOSE, 1.0, 10)]
            for ang in np.linspace(0.0, MICROWAVE_OPEN, 6)[1:]:  # arc about the hinge
                c, s = np.cos(ang), np.sin(ang)
                rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
                pt = anchor + rz @ (rel + np.array([0.0, -MICRO_GRASP_BACK, 0.0]))
                rot = rz @ R_FORWARD
                out.append((pt, rot, CLOSE, 0.02, 10))
            out.append((out[-1][0], out[-1][1], OPEN, 1.0, 3))
            out.append((out[-1][0] + np.array([0.0, -0.1, 0.0]), out[-1][1], OPEN, 0.03, 15))
            return out
        if task == "kettle":
            h = site("kettle_site")
            from dcsl_jax.envs.kitchen import subtask_spec
            goal = subtask_spec()[1]["kettle"]
            kettle_pos = d.xpos[m.body("kettle").id].copy()
            offset = np.array([goal[0], goal[1], goal[2]]) - kettle_pos
            above = h + np.array([0.0, 0.0, 0.12]) + self._jit()
            grasp = h + np.array([0.0, 0.0, -0.01])
            lift = grasp + np.array([0.0, 0.0, 0.08])
            carry = lift + np.array([offset[0], offset[1], 0.0])
            place = grasp + offset + np.array([0.0, 0.0, 0.01])
            return [(above, R_DOWN, OPEN, 0.02, 40), (grasp, R_DOWN, OPEN, 0.01, 25),
                    (grasp, R_DOWN, CLOSE, 1.0, 10), (lift, R_DOWN, CLOSE, 0.02, 20),
                    (carry, R_DOWN, CLOSE, 0.02, 40), (place, R_DOWN, CLOSE, 0.015, 20),
                    (place, R_DOWN, OPEN, 1.0, 4),
                    (place + np.array([0.0, 0.0, 0.15]), R_DOWN, OPEN, 0.03, 20)]
        if task == "bottom burner":
            k = site("knob2_site")
            pre = k + np.array([0.0, -0.12, 0.0]) + self._jit()
            grasp = k + np.array([0.0, -0.04, 0.0])
            twisted = R_FORWARD
            out = [(pre, R_FORWARD, OPEN, 0.02, 40), (grasp, R_FORWARD, OPEN, 0.01, 25),
                   (grasp, R_FORWARD, CLOSE, 1.0, 8)]
            for ang in np.linspace(0.0, KNOB_TWIST, 6)[1:]:
                twisted = rot_y(ang) @ R_FORWARD
                out.append((grasp, twisted, CLOSE, 0.02, 10))
            out += [(grasp, twisted, OPEN, 1.0, 4),
                    (pre, twisted, OPEN, 0.03, 15)]
            return out
        if task == "light switch":
            s = site("light_site")
            pre = s + np.array([0.10, -0.10, 0.0]) + self._jit()
            touch = s + np.array([0.06, -0.035, 0.0])
            sweep = s + np.array([-0.10, -0.035, 0.0])
            return [(pre, R_FORWARD, CLOSE, 0.02, 40), (touch, R_FORWARD, CLOSE, 0.01, 20),
                    (sweep, R_FORWARD, CLOSE, 0.01, 30),
                    (sweep + np.array([0.0, -0.12, 0.0]), R_FORWARD, CLOSE, 0.03, 15)]
        raise ValueError(f"unknown subtask {task!r}")

    def home(self) -> tuple:
        return (self.home_pos, R_FORWARD, 1.0, 0.03, 30)

    def reset(self, qpos, plan) -> None:
        self.home_pos, _ = self._fk(qpos)
        self.plan = list(plan)
        self.queue = []
        self.task = None

    def __call__(self, qpos) -> np.ndarray:
        while True:
            if not self.queue:
                if not self.plan:
                    return self.ik_action(qpos, self.home_pos, R_FORWARD, 1.0)
                self.task = self.plan.pop(0)
                self.queue = self.waypoints(self.task, qpos) + [self.home()]
                self.steps_in = 0
            pos, rot, grip, tol, budget = self.queue[0]
            p, r = self._fk(qpos)
            if self.steps_in >= budget or (tol < 1.0 and np.linalg.norm(pos - p) < tol
                                           and rot_angle(r, rot) < ROT_TOL
                                           and self.steps_in > 0):
                self.queue.pop(0)
                self.steps_in = 0
                self.integral[:] = 0.0
                continue
            self.steps_in += 1
            return self.ik_action(qpos, pos, rot, grip)


# --------------------------------------------------------------------------- rollout
def run_episode(seed: int, episode: int, noise: float = ACTION_NOISE,
                length: int | None = None, plan=None, jitter: float = JITTER, env=None) -> dict:
    """One seeded episode (rng = default_rng([seed, episode])) -> per-step arrays + stats."""
    from dcsl_jax.envs.kitchen import EPISODE_LENGTH, INFO_KEYS, SUBTASKS, Kitchen

    env = env if env is not None else _worker_env()
    length = EPISODE_LENGTH if length is None else int(length)
    rng = np.random.default_rng([seed, episode])
    plan = episode_plan(rng) if plan is None else tuple(plan)
    ctrl = ScriptedKitchen(env, rng, jitter=jitter)
    state = env.reset(None)
    ctrl.reset(state.data.qpos, plan)
    rows = {k: [] for k in ("observations", "actions", "rewards", "infos/qpos", "infos/qvel",
                            "infos/completed")}
    for _ in range(length):
        a = ctrl(state.data.qpos)
        if noise > 0:
            a = a + rng.normal(0.0, noise, 9)
        a = np.clip(a, -1.0, 1.0).astype(np.float32)
        rows["observations"].append(state.obs)
        rows["infos/qpos"].append(state.data.qpos.copy())
        rows["infos/qvel"].append(state.data.qvel.copy())
        rows["actions"].append(a)
        state = env.step(state, a)
        rows["rewards"].append(state.reward)
        rows["infos/completed"].append([state.info[k] for k in INFO_KEYS])
    out = {k: np.asarray(v) for k, v in rows.items()}
    done = out["infos/completed"][-1] > 0
    out["plan"] = plan
    out["attempted"] = np.array([t in plan for t in SUBTASKS])
    out["done"] = done
    out["finite"] = bool(np.isfinite(out["observations"]).all())
    return out


_ENV = None


def _worker_env():
    global _ENV
    if _ENV is None:
        from dcsl_jax.envs.kitchen import Kitchen
        _ENV = Kitchen(backend="mujoco", terminate_on_success=False)
    return _ENV


def _worker_run(job):
    seed, episode, noise, length = job
    return episode, run_episode(seed, episode, noise, length)


def completion_stats(results) -> dict:
    """Per-subtask completion rate among the episodes that attempted it (and counts)."""
    from dcsl_jax.envs.kitchen import SUBTASKS

    att = np.array([r["attempted"] for r in results])
    done = np.array([r["done"] for r in results])
    out = {}
    for i, t in enumerate(SUBTASKS):
        n = int(att[:, i].sum())
        out[t] = {"attempted": n, "completed": int((done[:, i] & att[:, i]).sum()),
                  "rate": float((done[:, i] & att[:, i]).sum() / n) if n else None,
                  "completed_unplanned": int((done[:, i] & ~att[:, i]).sum())}
    full = np.array([(d | ~a).all() for d, a in zip(done, att)])
    out["episodes_all_planned_done"] = float(full.mean()) if len(full) else 0.0
    return out


def generate(*, episodes: int | None = None, seed: int = 0, progress: bool = True,
             noise: float = ACTION_NOISE, episode_length: int | None = None,
             processes: int | None = None) -> tuple[dict, dict]:
    """A seeded kitchen-mixed-like dataset: (D4RL arrays, metadata). Parallel over
    processes (spawn), identical for any ``processes``."""
    from tqdm.auto import tqdm

    from dcsl_jax.envs.kitchen import EPISODE_LENGTH, SUBTASKS

    episodes = DEFAULT_EPISODES if episodes is None else int(episodes)
    length = EPISODE_LENGTH if episode_length is None else int(episode_length)
    if episodes < 1 or length < 2:
        raise ValueError("need episodes >= 1 and episode_length >= 2")
    processes = processes or min(os.cpu_count() or 1, episodes)
    jobs = [(seed, e, float(noise), length) for e in range(episodes)]
    results: list = [None] * episodes
    t0 = time.perf_counter()
    bar = tqdm(total=episodes, disable=not progress, unit="ep", desc="kitchen")
    if processes <= 1:
        for job in jobs:
            e, r = _worker_run(job)
            results[e] = r
            bar.update(1)
    else:
        with mp.get_context("spawn").Pool(processes) as pool:
            for e, r in pool.imap_unordered(_worker_run, jobs):
                results[e] = r
                bar.update(1)
    bar.close()
    seconds = time.perf_counter() - t0
    keys = ("observations", "actions", "rewards", "infos/qpos", "infos/qvel", "infos/completed")
    arrays = {k: np.concatenate([r[k] for r in results]) for k in keys}
    for k in ("observations", "actions", "rewards", "infos/completed"):
        arrays[k] = arrays[k].astype(np.float32)
    n = episodes * length
    arrays["terminals"] = np.zeros(n, bool)
    timeouts = np.zeros(n, bool)
    timeouts[length - 1::length] = True
    arrays["timeouts"] = timeouts
    plans = [list(r["plan"]) for r in results]
    meta = {"env": "kitchen", "episodes": episodes, "episode_length": length,
            "transitions": n, "steps": n, "obs_dim": 59, "paper_state_dims": "obs[:30]",
            "action_noise": float(noise), "subset_sizes": list(SUBSET_SIZES),
            "held_out_ordering": list(HELD_OUT), "subtasks": list(SUBTASKS),
            "plans": plans, "completion": completion_stats(results),
            "all_finite": bool(all(r["finite"] for r in results)),
            "processes": processes, "generation_seconds": round(seconds, 3),
            "steps_per_second": round(n / max(seconds, 1e-9), 1)}
    return arrays, meta


__all__ = ["generate", "run_episode", "episode_plan", "ScriptedKitchen", "completion_stats",
           "HELD_OUT", "ACTION_NOISE", "DEFAULT_EPISODES", "VERSION"]
