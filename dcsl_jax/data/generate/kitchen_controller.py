"""The kitchen generator's scripted controller: :class:`ScriptedKitchen` drives the kitchen
env's ``end_effector`` site through closed-loop :class:`Waypoint` phases per subtask, planned
from the model's own sites, bodies and joints at the subtask's start, with damped
least-squares IK (joint limits respected, gravity held), and goes home in joint space after
each subtask. Design and measured success: docs/data.md, "kitchen".
"""

from __future__ import annotations

import numpy as np

from dcsl_jax.envs.kitchen import SUBTASKS, subtask_spec

__all__ = ["ScriptedKitchen", "Waypoint", "RETRIES"]

IK_GAIN = 8.0              # 1/s Cartesian P gain (jitter +-5 %)
SPEED_CAP = 0.6            # m/s site speed cap in free space (jitter +-7.5 %)
IK_DAMPING = 0.05
INTEGRAL_GAIN = 20.0       # 1/s^2 on the accumulated Cartesian error (clipped 2 cm s)
KNOB_TWIST = 1.4           # rad of wrist twist on the knob (goal -0.88, threshold 0.3)
MICRO_GRASP_UP = 0.07      # grasp the handle this far above its centre (arm reach)
MICRO_GRASP_BACK = 0.005   # site this far in front of the handle axis (door coordinates)
MICROWAVE_OPEN = -1.0      # rad the door is pulled to (goal -0.75, threshold 0.3)
MICRO_YAW = 0.0            # fraction of the door's turn the gripper follows (0: reach)
MICRO_LEAD = 0.25          # rad the pull target leads the door's measured angle
SAFE_Y = 0.45              # m: retreat to this y (in front of the knob panel / burners)
KETTLE_SAFE_Z = 2.0        # m: site height where the gripper turns top-down for the kettle
LIMIT_MARGIN = 0.05        # rad: IK leaves a joint this close to its bound alone
KETTLE_PITCH = 0.4         # rad the top grasp tilts about the handle bar (x): wrist to -y
HOME_TOL = 0.08            # rad: back home when every arm joint is this close
JOINT_GAIN = 5.0           # 1/s joint-space P gain of the home move
RETRIES = 1                # re-plans of a subtask still not done after its waypoints
ROT_TOL = 0.12             # rad: a waypoint's orientation is reached within this

# gripper frames (columns = site x, y, z axes in world): z is where the fingers point,
# y the direction the fingers open along.
R_FORWARD = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])  # z->+y, y->+x
R_DOWN = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])   # z->-z, y->+y


def rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_angle(r: np.ndarray, target: np.ndarray) -> float:
    """Angle (rad) of the rotation taking frame ``r`` to ``target``."""
    c = (np.trace(r.T @ target) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


class Waypoint:
    """One controller phase: drive the ``end_effector`` site to ``pos`` / ``rot`` with the
    fingers at ``grip`` (+1 open, -1 closed). ``follow(qpos) -> (pos, rot)`` replaces the
    fixed target by one recomputed from the current object state every step (closed loop).
    Done when ``until(qpos)`` holds (object progress), else when the site is within ``tol``
    (and ``ROT_TOL``) of the target, else after ``budget`` steps. ``speed`` scales the
    speed cap (slow near contact)."""

    __slots__ = ("pos", "rot", "grip", "tol", "budget", "speed", "follow", "until", "joints")

    def __init__(self, pos, rot, grip, tol, budget, speed=1.0, follow=None, until=None,
                 joints=None):
        self.pos, self.rot, self.grip = pos, rot, grip
        self.tol, self.budget, self.speed = tol, budget, speed
        self.follow, self.until = follow, until
        self.joints = joints     # arm joint target: a joint-space move instead of IK

    def target(self, qpos):
        return self.follow(qpos) if self.follow is not None else (self.pos, self.rot)


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class ScriptedKitchen:
    """Waypoint + DLS-IK controller on an env's model (its own scratch MjData), with
    closed-loop phases (object state) and one retry per subtask (docs/data.md)."""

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
        self.q_lo, self.q_hi = env.pos_lo[:7], env.pos_hi[:7]
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.jitter = float(jitter)
        u = lambda: self.jitter * self.rng.uniform(-1.0, 1.0)
        # per-episode style (structured jitter, docs/data.md); drawn in a fixed order
        self.gain = IK_GAIN * (1.0 + 0.5 * u())
        self.vmax = SPEED_CAP * (1.0 + 0.75 * u())
        self.style = {
            "micro_up": MICRO_GRASP_UP + 0.1 * u(),          # +-1 cm grasp height
            "micro_open": MICROWAVE_OPEN + 0.5 * u(),        # +-0.05 rad pull target
            "knob_twist": KNOB_TWIST + 0.5 * u(),            # +-0.05 rad twist
            "kettle_xy": 0.05 * np.array([u(), u()]),        # +-5 mm place point
            "light_z": 0.05 * u(),                           # +-5 mm lever height
            "via": 0.15 * np.array([u(), u(), u()]),         # +-1.5 cm free-space via points
        }
        self.subtasks = SUBTASKS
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

    def ik_action(self, qpos, target, rot, grip: float, speed: float = 1.0) -> np.ndarray:
        p, r = self._fk(qpos)
        self.mujoco.mj_jacSite(self.m, self.d, self.jacp, self.jacr, self.site)
        err = target - p
        self.integral = np.clip(self.integral + err * self.env.dt, -0.02, 0.02)
        v = self.gain * err + INTEGRAL_GAIN * self.integral
        vmax = self.vmax * speed
        n = np.linalg.norm(v)
        if n > vmax:
            v *= vmax / n
        w = 0.5 * sum(np.cross(r[:, i], rot[:, i]) for i in range(3)) * self.gain
        wn = np.linalg.norm(w)
        if wn > 2.0:
            w *= 2.0 / wn
        jac = np.vstack([self.jacp[:, self.arm], self.jacr[:, self.arm]])
        twist = np.concatenate([v, w])
        q = np.asarray(qpos)[self.env.robot_qpos[:7]]
        free = np.ones(7)
        for _ in range(3):   # joints at a limit that would be pushed further drop out
            jf = jac * free
            dq = jf.T @ np.linalg.solve(jf @ jf.T + IK_DAMPING ** 2 * np.eye(6), twist)
            stuck = (((q - self.q_lo < LIMIT_MARGIN) & (dq < 0))
                     | ((self.q_hi - q < LIMIT_MARGIN) & (dq > 0))) & (free > 0)
            if not stuck.any():
                break
            free[stuck] = 0.0
        dq = dq * free
        a = np.zeros(9)
        a[:7] = np.clip((dq + self._hold(qpos)) / 2.0, -1.0, 1.0)
        a[7:] = grip
        return a

    # ---------------------------------------------------------------- waypoints
    def _obj(self, qpos, task):
        return np.asarray(qpos)[self.env.task_indices[self.subtasks.index(task)]]

    def _done(self, qpos, task) -> bool:
        return bool(self.env.subtask_status(qpos)[self.subtasks.index(task)])

    def waypoints(self, task: str, qpos) -> list:
        """The :class:`Waypoint` list of ``task``, planned from the state ``qpos``."""
        self._fk(qpos)
        d, m, st = self.d, self.m, self.style
        site = lambda n: d.site_xpos[m.site(n).id].copy()
        OPEN, CLOSE = 1.0, -1.0
        W = Waypoint
        if task == "microwave":
            # door frame now and its joint angle; the handle bar in door coordinates
            b = m.body("microdoorroot").id
            qadr = m.jnt_qposadr[m.joint("microwave").id]
            th0 = float(qpos[qadr])
            pb, rb = d.xpos[b].copy(), d.xmat[b].reshape(3, 3).copy()
            h_loc = rb.T @ (site("microhandle_site") - pb)
            h_loc = h_loc + np.array([0.0, -MICRO_GRASP_BACK, st["micro_up"]])

            def frame(th):      # site position / gripper frame with the door at angle th
                rz = rot_z(th - th0)     # (the gripper turns MICRO_YAW of the door's turn)
                return pb + rz @ rb @ h_loc, rot_z(MICRO_YAW * (th - th0)) @ rb @ R_FORWARD

            grasp, rg = frame(th0)
            normal = rg[:, 2]                           # into the door
            pre = grasp - 0.10 * normal + 0.01 * st["via"]
            goal = st["micro_open"]

            def pull(q):
                th = float(q[qadr])
                pos, _ = frame(max(th - MICRO_LEAD, goal))
                return pos, frame(th - 0.5 * MICRO_LEAD)[1]

            def back(q):
                pos, r = frame(float(q[qadr]))
                return pos - 0.12 * r[:, 2], r

            return [W(pre, rg, OPEN, 0.02, 30),
                    W(grasp, rg, OPEN, 0.006, 25, speed=0.4),
                    W(grasp, rg, CLOSE, 1.0, 6),
                    W(None, None, CLOSE, 1.0, 70, speed=0.5, follow=pull,
                      until=lambda q: q[qadr] < goal + 0.05),
                    W(None, None, OPEN, 1.0, 4, follow=lambda q: frame(float(q[qadr]))),
                    W(None, None, OPEN, 0.03, 15, follow=back)]
        if task == "kettle":
            h = site("kettle_site")
            RK = rot_x(KETTLE_PITCH) @ R_DOWN
            goal = subtask_spec()[1]["kettle"]
            kettle_pos = d.xpos[m.body("kettle").id].copy()
            offset = goal[:3] - kettle_pos
            offset[:2] += st["kettle_xy"]
            grasp = h + np.array([0.0, 0.0, -0.01])
            safe = np.array([grasp[0], min(grasp[1], SAFE_Y), KETTLE_SAFE_Z])
            above = grasp + np.array([0.0, 0.0, 0.10]) + 0.01 * st["via"]
            lift = grasp + np.array([0.0, 0.0, 0.08])
            carry = lift + np.array([offset[0], offset[1], 0.0])
            place = grasp + offset + np.array([0.0, 0.0, 0.01])
            kz = lambda q: q[self.m.jnt_qposadr[self.m.joint("kettle").id] + 2]
            z0 = float(kz(qpos))
            return [W(safe, RK, OPEN, 0.04, 30),            # turn top-down up here
                    W(above, RK, OPEN, 0.02, 30),
                    W(grasp, RK, OPEN, 0.008, 25, speed=0.4),
                    W(grasp, RK, CLOSE, 1.0, 7),
                    W(lift, RK, CLOSE, 0.02, 20, speed=0.6,
                      until=lambda q: kz(q) > z0 + 0.06),
                    W(carry, RK, CLOSE, 0.02, 35, speed=0.6),
                    W(place, RK, CLOSE, 0.012, 20, speed=0.4),
                    W(place, RK, OPEN, 1.0, 4),
                    W(place + np.array([0.0, 0.0, 0.05]), RK, OPEN, 0.03, 10),
                    # back out toward the robot below the knob panel, then up
                    W(np.array([place[0], SAFE_Y, place[2] + 0.05]), RK, OPEN, 0.04, 20)]
        if task == "bottom burner":
            k = site("knob2_site")
            pre = k + np.array([0.0, -0.12, 0.0]) + 0.01 * st["via"]
            grasp = k + np.array([0.0, -0.04, 0.0])
            tw = st["knob_twist"]
            knob = lambda q: self._obj(q, task)[0]
            out = [W(pre, R_FORWARD, OPEN, 0.02, 30), W(grasp, R_FORWARD, OPEN, 0.01, 20,
                                                          speed=0.4),
                   W(grasp, R_FORWARD, CLOSE, 1.0, 6)]
            for ang in np.linspace(0.0, tw, 5)[1:]:
                out.append(W(grasp, rot_y(ang) @ R_FORWARD, CLOSE, 0.02, 10,
                             until=lambda q, a=ang: knob(q) < -min(0.55 * a, 0.75)))
            tw_r = rot_y(tw) @ R_FORWARD
            out += [W(grasp, tw_r, OPEN, 1.0, 4), W(pre, tw_r, OPEN, 0.03, 15)]
            return out
        if task == "light switch":
            s = site("light_site") + np.array([0.0, 0.0, st["light_z"]])
            pre = s + np.array([0.10, -0.10, 0.0]) + 0.01 * st["via"]
            touch = s + np.array([0.06, -0.035, 0.0])
            sweep = s + np.array([-0.10, -0.035, 0.0])
            lever = lambda q: self._obj(q, task)[0]
            return [W(pre, R_FORWARD, CLOSE, 0.02, 30),
                    W(touch, R_FORWARD, CLOSE, 0.01, 20, speed=0.5),
                    W(sweep, R_FORWARD, CLOSE, 0.01, 30, speed=0.6,
                      until=lambda q: lever(q) < -0.6),
                    W(sweep + np.array([0.0, -0.12, 0.0]), R_FORWARD, CLOSE, 0.03, 15)]
        raise ValueError(f"unknown subtask {task!r}")

    def home(self) -> Waypoint:
        """Back to the reset arm configuration in joint space (resets the IK's redundancy,
        so every subtask starts from the same posture); done within HOME_TOL rad."""
        q = self.home_q
        return Waypoint(self.home_pos, R_FORWARD, 1.0, 1.0, 30, joints=q, until=lambda qp: bool(
            np.abs(np.asarray(qp)[self.env.robot_qpos[:7]] - q).max() < HOME_TOL))

    def joint_action(self, qpos, q_target, grip: float) -> np.ndarray:
        q = np.asarray(qpos)[self.env.robot_qpos[:7]]
        dq = np.clip(JOINT_GAIN * (q_target - q), -self.vmax * 3, self.vmax * 3)
        a = np.zeros(9)
        a[:7] = np.clip((dq + self._hold(qpos)) / 2.0, -1.0, 1.0)
        a[7:] = grip
        return a

    def reset(self, qpos, plan) -> None:
        self.home_pos, _ = self._fk(qpos)
        self.home_q = np.asarray(qpos)[self.env.robot_qpos[:7]].copy()
        self.plan = list(plan)
        self.queue = []
        self.task = None
        self.tries = 0

    def _next(self, qpos) -> None:
        """Queue the next subtask, or retry the current one (once) if it is not done."""
        if self.task is not None and not self._done(qpos, self.task) and self.tries < RETRIES:
            self.tries += 1
        else:
            self.task = self.plan.pop(0) if self.plan else None
            self.tries = 0
        if self.task is not None:
            self.queue = self.waypoints(self.task, qpos) + [self.home()]

    def __call__(self, qpos) -> np.ndarray:
        while True:
            if not self.queue:
                self._next(qpos)
                self.steps_in = 0
                if not self.queue:
                    return self.ik_action(qpos, self.home_pos, R_FORWARD, 1.0)
            wp = self.queue[0]
            pos, rot = wp.target(qpos)
            if self.steps_in > 0:
                p, r = self._fk(qpos)
                reached = (wp.until(qpos) if wp.until is not None else
                           wp.tol < 1.0 and np.linalg.norm(pos - p) < wp.tol
                           and rot_angle(r, rot) < ROT_TOL)
                if reached or self.steps_in >= wp.budget:
                    self.queue.pop(0)
                    self.steps_in = 0
                    self.integral[:] = 0.0
                    continue
            self.steps_in += 1
            if wp.joints is not None:
                return self.joint_action(qpos, wp.joints, wp.grip)
            return self.ik_action(qpos, pos, rot, wp.grip, wp.speed)
