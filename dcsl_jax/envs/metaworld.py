"""Meta-World pick-place-v3 and peg-insert-side-v3 as functional (MJX / plain-MuJoCo) envs.

Everything here reproduces metaworld 3.1.1 (``metaworld/sawyer_xyz_env.py``,
``envs/sawyer_pick_place_v3.py``, ``envs/sawyer_peg_insertion_side_v3.py``) on metaworld's
own MJCF, with the collision changes below. docs/envs_metaworld.md records the evidence.

What is identical to metaworld
------------------------------
* Action: ``a`` in [-1, 1]^4 (clipped). The mocap ("mocap" body, welded to "hand") moves by
  ``a[:3] * 0.01`` and is clipped to the task's ``hand_low``/``hand_high``; its quat is
  metaworld's ``[1, 0, 1, 0]`` (normalised here; MuJoCo and MJX normalise mocap quats
  internally, so the physics is the same). Gripper ``ctrl = [a3, -a3]`` on the two
  position actuators, frame_skip 5 at timestep 0.0025 (one env step = 12.5 ms).
  The weld's ``eq_data`` is reset as metaworld's ``reset_mocap_welds`` does.
* Observation (39): ``[hand xyz, gripper opening/0.1 clipped to [0,1], obj xyz, obj quat
  (x,y,z,w; scipy's sign convention), 7 zeros | the same 18 of the previous step | goal]``,
  clipped to metaworld's observation space. Obs is computed after a kinematics pass on the
  new state, as metaworld's ``mj_forward`` after ``mj_step``. The goal is visible (MT1
  tasks set ``partially_observable=False``; ML1 would zero it; the scripted policies read
  it). At reset the previous-frame block equals the current one (metaworld's ``reset``).
* Reward: metaworld's "v2" reward of each task, ported term by term (``_tolerance``,
  ``_hamacher``, ``_rect_prism_tolerance`` mirror ``metaworld.utils.reward_utils``).
* Success: ``obj_to_target <= 0.07`` per step (pick-place: ``|obj - goal|``; peg:
  ``|(pegHead - goal) * [1, 2, 2]|``). Episode success (what the benchmarks count) is
  "success at any step", as metaworld's evaluation with ``terminate_on_success``.
* Tasks: the 50 seeded tasks of ``metaworld.MT1(task, seed=task_seed)`` (object and goal
  positions, i.e. each task's ``rand_vec``); ``reset(rng)`` picks one uniformly.
  ``reset_to_task(rand_vec)`` starts a given one. Episodes are 200 steps (the paper's data
  source); wrap with ``EpisodeWrapper(env, 200)`` (the task table's episode length).
* Reset state: metaworld's reset runs 50 "hand reset" env steps with the object at its
  default pose, then teleports the object (qpos[9:12]) to the task position. The hand
  reset does not depend on the task (the peg-insert box is far from the hand), so it is
  simulated once with plain MuJoCo on *our* model at construction and reused, including
  ``qacc_warmstart``. Metaworld quirks kept on purpose: peg-insert's ``peg_head_pos_init``
  is the peg head at the *default* peg pose (not the task's), and the object quaternion
  is not reset (it stays as settled during the hand reset).

What is changed (and why)
-------------------------
1. pick-place: the puck ``objGeom`` is a cylinder (r = 0.02, half-height 0.02). MJX 3.3.0
   has no cylinder-box collision (``NotImplementedError`` at ``put_model``), and the puck
   touches only boxes (pads, claws, table, walls). It becomes a *box* with half-sizes
   0.02 x 0.02 x 0.02: same width along the grasp (y) axis, same height, same contact
   parameters (condim 4, solref, solimp, friction) and the same explicit inertial (mass
   0.75, unchanged: the body has an ``<inertial>``). The visual shape is a box too.
   Differences: corners reach 0.028 from the axis in the xy diagonal (vs 0.02) and the
   puck cannot roll. Measured effect: docs/envs_metaworld.md.
2. Contacts are restricted by ``contype``/``conaffinity`` bit masks to the pairs that a
   census of metaworld's own env under its scripted policy showed (plus a few that
   noisy/random data can reach): object-gripper, object-table, object-walls,
   gripper-table, and for peg-insert peg-box, gripper-box, hand(mesh)-box. Dropped: the
   floor (z = -0.91, unreachable), hand mesh vs table/object/walls (never in contact: the
   mocap's z floor 0.05 keeps the palm above the puck), gripper vs walls (outside the
   mocap range). MJX has no broadphase: every listed pair is computed every substep, so
   the unpruned peg model has 348 contact slots / 1299 constraint rows; pruned: see docs.
   ``contacts="original"`` keeps metaworld's masks (peg-insert only; pick-place needs the
   stand-in anyway, and then keeps all its original pairs).
3. peg-insert: the hole block ("box") is a static body whose position metaworld writes
   into the *model* per task (``model.body("box").pos``). A per-env model does not batch,
   so the box is made a *mocap* body (same pose, no dofs), positioned through
   ``data.mocap_pos`` at reset. Physics is identical (a mocap body is immovable). Its
   geoms and sites live in an unnamed static child body, which is flattened into the box
   body: MJX 3.3.0 does not move the children of a mocap body (C does), so without this
   the MJX hole stayed at the default box position in every task.

4. MJX only: boxes collide with MuJoCo C's box-box algorithm, not MJX's
   (:func:`install_c_box_box`, process-wide, mujoco-mjx 3.3.x). MJX 3.3.0's own box-box
   gives other contacts than C on the pad/claw-peg grasp (full vs C's halved face depth,
   other points), which made the scripted peg insertion fail in MJX where C succeeds.
   ``box_box="mjx"`` keeps MJX's collider (in a process where the C one was never
   installed). The plain-MuJoCo backend is unchanged.

Solver: metaworld's options (Newton, 50 iterations, 50 line-search iterations, tolerance
1e-10, elliptic cones). The plain-MuJoCo backend keeps them. MJX only (decision,
2026-12-14): with ``None`` the iterations are capped at :data:`MJX_SOLVER` = 10 Newton /
20 line-search. Why: float32 MJX never meets tolerance 1e-10, so without a cap every
substep runs all 50 x 50, and under ``vmap`` the batch pays the slowest env's count.
Evidence that the cap changes nothing: plain MuJoCo capped at (10, 20) gives observations
identical (max |diff| 0.0) to metaworld's settings on all 50 MT1 tasks of each env x 200
steps under the scripted policy with action noise 0, 0.3 and 1.0 (N(0, sigma^2), clipped);
(8, 20) differs by 7.5e-9 and (6, 20) by up to 0.12 (pick-place, noise 1.0), so fewer is not
exact (test ``test_mjx_solver_cap_is_exact_in_plain_mujoco``). ``tolerance`` is kept.
Explicit ``solver_iterations`` / ``ls_iterations`` / ``tolerance`` apply to both backends.
"""

from __future__ import annotations

import dataclasses
import os
import pickle

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from dcsl_jax.envs.backends import MjxBackend, MujocoBackend, solver_iterations_for
from dcsl_jax.envs.core import MjEnv, State
from dcsl_jax.envs.mjx_box_box import box_box_collider, c_box_box_installed, install_c_box_box

__all__ = ["MetaWorld", "build_model", "mt1_rand_vecs", "TASKS", "MJX_SOLVER",
           "OBS_SIZE", "install_c_box_box", "box_box_collider"]

MJX_SOLVER = (10, 20)  # MJX caps (Newton, line-search iterations); module docstring "Solver"
OBS_SIZE = 39
FRAME_SKIP = 5
ACTION_SCALE = 1.0 / 100
HAND_INIT_POS = np.array([0.0, 0.6, 0.2])
HAND_RESET_STEPS = 50
MOCAP_QUAT = np.array([1.0, 0.0, 1.0, 0.0]) / np.sqrt(2.0)
# metaworld SawyerXYZEnv._HAND_SPACE: the bounds the observation's hand xyz is clipped to.
HAND_SPACE_LOW = np.array([-0.525, 0.348, -0.0525])
HAND_SPACE_HIGH = np.array([0.525, 1.025, 0.7])
# reset_mocap_welds: metaworld overwrites every weld's eq_data with this.
WELD_EQ_DATA = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0])

# contact groups (bits) and which groups collide (symmetric)
OBJECT, GRIPPER, TABLE, WALLS, HAND, BOX = 1, 2, 4, 8, 16, 32
PARTNERS = {
    OBJECT: GRIPPER | TABLE | WALLS | BOX,
    GRIPPER: OBJECT | TABLE | BOX,
    TABLE: OBJECT | GRIPPER,
    WALLS: OBJECT,
    HAND: BOX,
    BOX: OBJECT | GRIPPER | HAND,
}
HAND_COLLISION_MESH = "eGripperBase"  # the hand's colliding mesh (build_model's hand_hull)
GRIPPER_GEOMS = ("rightclaw_it", "rightpad_geom", "leftclaw_it", "leftpad_geom")


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """Per-task constants copied from the metaworld env class."""

    name: str
    xml: str  # relative to metaworld/assets/sawyer_xyz
    obj_body: str
    hand_low: tuple
    hand_high: tuple
    min_obj_goal_dist: float  # reset_model's rejection distance between obj and goal xy


TASKS = {
    "pick-place-v3": TaskSpec("pick-place-v3", "sawyer_pick_place_v3.xml", "obj",
                              (-0.5, 0.40, 0.05), (0.5, 1.0, 0.5), 0.15),
    "peg-insert-side-v3": TaskSpec("peg-insert-side-v3", "sawyer_peg_insertion_side.xml",
                                   "peg", (-0.5, 0.40, 0.05), (0.5, 1.0, 0.5), 0.1),
}
PEG_GOAL_OFFSET = np.array([0.03, 0.0, 0.13])


# --------------------------------------------------------------------------- model
def _xml_path(spec: TaskSpec) -> str:
    import metaworld

    return os.path.join(os.path.dirname(metaworld.__file__), "assets", "sawyer_xyz", spec.xml)


def _geom_group(m: mujoco.MjModel, g: int) -> int:
    """Contact group of geom ``g`` of metaworld's compiled model (0: no contacts)."""
    if not (m.geom_contype[g] or m.geom_conaffinity[g]):
        return 0
    name = m.geom(g).name
    body = m.body(m.geom_bodyid[g]).name
    if name in GRIPPER_GEOMS:
        return GRIPPER
    if name in ("objGeom", "peg"):
        return OBJECT
    if body == "tablelink":
        return TABLE
    if body == "RetainingWall":
        return WALLS
    if body == "right_hand" and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
        return HAND
    b = m.geom_bodyid[g]
    while b != 0:
        if m.body(b).name == "box":
            return BOX
        b = m.body_parentid[b]
    return 0  # floor, right_l6 (its masks match nothing) -> off


def build_model(task: str, *, contacts: str = "pruned", solver_iterations: int | None = None,
                ls_iterations: int | None = None, tolerance: float | None = None,
                peg_vs_box: str = "box", hand_hull: int | None = None) -> mujoco.MjModel:
    """Metaworld's MJCF for ``task`` with the MJX changes of the module docstring.

    contacts: "pruned" (default, masks from the contact census) or "original"
    (metaworld's masks; pick-place still gets the box stand-in).
    hand_hull: EXPERIMENT, off by default (None = metaworld's mesh): limit the collision
    hull of the hand mesh ("eGripperBase", 883 hull vertices) to this many vertices
    (MuJoCo's ``maxhullvert``; both backends). Its 7 pairs with the peg-insert hole block
    are ~80 % of that env's MJX collision time on the CPU. Not exact: plain MuJoCo with 64
    or 128 vertices changed no episode's success on 50 tasks x noise 0 / 0.3 / 1.0, but
    moved observations by up to 1.8e-3 in 10-40 of 50 episodes (docs/envs_metaworld.md).
    """
    spec_t = TASKS[task]
    spec = mujoco.MjSpec.from_file(_xml_path(spec_t))
    if hand_hull is not None:
        spec.mesh(HAND_COLLISION_MESH).maxhullvert = int(hand_hull)
    if task == "pick-place-v3":
        g = spec.geom("objGeom")
        g.type = mujoco.mjtGeom.mjGEOM_BOX
        g.size = [0.02, 0.02, 0.02]
    if task == "peg-insert-side-v3":
        box = spec.body("box")
        box.mocap = True
        # The hole block's geoms and sites sit in an unnamed child body (pos 0, quat 1, no
        # joints). MJX 3.3.0's kinematics moves a mocap body but not its children, so they
        # would stay at the default box pose in every task; C moves them. Flatten the child
        # into the mocap body (MjsBody.to_frame): same poses in C, and MJX then moves them.
        while (child := box.first_body()) is not None:
            assert not child.first_joint(), "static hole-block body expected"
            child.to_frame()
        if peg_vs_box == "capsule":
            # EXPERIMENT (not default): the peg meets the hole block through a capsule of
            # the peg's length and half-width; the box peg keeps gripper/table contacts.
            # The body's explicit <inertial> keeps mass and inertia unchanged.
            spec.body("peg").add_geom(name="peg_hole_proxy", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                                      size=[0.015, 0.105, 0], quat=[0.70738827, 0, 0.70682518, 0],
                                      rgba=[0, 0, 0, 0], contype=1, conaffinity=1)
    if solver_iterations is not None:
        spec.option.iterations = int(solver_iterations)
    if ls_iterations is not None:
        spec.option.ls_iterations = int(ls_iterations)
    if tolerance is not None:
        spec.option.tolerance = float(tolerance)
    m = spec.compile()
    for i in range(m.neq):
        if m.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
            m.eq_data[i] = WELD_EQ_DATA
    if contacts == "pruned":
        for g in range(m.ngeom):
            grp = _geom_group(m, g)
            m.geom_contype[g] = grp
            m.geom_conaffinity[g] = PARTNERS.get(grp, 0)
        if peg_vs_box == "capsule":
            peg = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "peg")
            proxy = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "peg_hole_proxy")
            m.geom_conaffinity[peg] = PARTNERS[OBJECT] & ~BOX
            m.geom_contype[proxy], m.geom_conaffinity[proxy] = OBJECT, BOX
    elif contacts != "original":
        raise ValueError(f"contacts must be 'pruned' or 'original', got {contacts!r}")
    return m


def mt1_rand_vecs(task: str, seed: int = 0) -> np.ndarray:
    """The ``rand_vec`` (obj xyz, goal-or-box xyz) of metaworld's 50 MT1 tasks, [50, 6].

    ``metaworld.MT1`` seeds and restores numpy's *global* RNG: not thread-safe (two
    threads building MT1 at once get wrong tasks or its "48 unique goals" assertion).
    Build envs in threads with ``MetaWorld(..., rand_vecs=...)`` computed beforehand.
    """
    import metaworld

    mt = metaworld.MT1(task, seed=seed)
    return np.stack([pickle.loads(t.data)["rand_vec"] for t in mt.train_tasks]).astype(np.float64)


# --------------------------------------------------------------------------- maths
def _tolerance(xp, x, lower, upper, margin):
    """reward_utils.tolerance with sigmoid="long_tail", value_at_margin=0.1 (margin>=0)."""
    in_bounds = (lower <= x) & (x <= upper)
    safe = xp.where(margin > 0, margin, 1.0)
    d = xp.where(x < lower, lower - x, x - upper) / safe
    scale = np.sqrt(1.0 / 0.1 - 1.0)
    sig = 1.0 / ((d * scale) ** 2 + 1.0)
    return xp.where(in_bounds, 1.0, xp.where(margin > 0, sig, 0.0))


def _hamacher(xp, a, b):
    denom = a + b - a * b
    return xp.where(denom > 0, a * b / xp.where(denom > 0, denom, 1.0), 0.0)


def _rect_prism_tolerance(xp, curr, zero, one):
    lo = xp.minimum(zero, one)
    hi = xp.maximum(zero, one)
    inside = xp.all((lo <= curr) & (curr <= hi))
    scale = xp.prod((curr - zero) / (one - zero))
    return xp.where(inside, scale, 1.0)


def _scipy_quat(xp, wxyz):
    """MuJoCo (w,x,y,z) -> scipy ``Rotation.from_matrix(...).as_quat()`` (x,y,z,w).

    scipy picks the largest of [m00, m11, m22, trace] and makes that quaternion component
    positive; with m from a unit quaternion those are [2x²+2w²-1, 2y²+2w²-1, 2z²+2w²-1,
    4w²-1], reproduced here so the sign matches metaworld's observation.
    """
    w, x, y, z = wxyz[0], wxyz[1], wxyz[2], wxyz[3]
    q = xp.stack([x, y, z, w])
    dec = xp.stack([2 * x * x + 2 * w * w - 1, 2 * y * y + 2 * w * w - 1,
                    2 * z * z + 2 * w * w - 1, 4 * w * w - 1])
    k = xp.argmax(dec)
    s = xp.where(q[k] < 0, -1.0, 1.0)
    return q * s / xp.sqrt(xp.sum(q * q))


def _set_row(xp, arr, i, row):
    if xp is jnp:
        return arr.at[i].set(row)
    arr = np.array(arr, copy=True)
    arr[i] = row
    return arr


# --------------------------------------------------------------------------- backends
class _KinematicMjx(MjxBackend):
    """MJX step followed by ``mjx.kinematics``: obs read positions of the *new* state.

    (``mjx.step`` leaves xpos etc. at the pre-integration state.) Kinematics, not
    ``forward``: MJX's forward would also overwrite ``qacc_warmstart`` and change the
    next step, while metaworld's ``mj_forward`` does not. Boxes collide with C's box-box
    algorithm (:func:`install_c_box_box`) unless ``box_box="mjx"``.
    """

    def __init__(self, mj_model, frame_skip, box_box="c"):
        if box_box == "c":
            install_c_box_box()
        elif box_box == "mjx":
            if c_box_box_installed():
                raise RuntimeError("box_box='mjx': C's box-box collider is already installed in "
                                   "this process (process-wide); use a fresh process")
        else:
            raise ValueError(f"box_box must be 'c' or 'mjx', got {box_box!r}")
        super().__init__(mj_model, frame_skip)

    def step(self, data, ctrl, **kw):
        return self._mjx.kinematics(self.model, super().step(data, ctrl, **kw))


class _KinematicMujoco(MujocoBackend):
    """Plain-MuJoCo twin of :class:`_KinematicMjx` (``mj_kinematics`` after ``mj_step``)."""

    def step(self, data, ctrl, **kw):
        super().step(data, ctrl, **kw)
        self._mujoco.mj_kinematics(self.mj_model, self._data)
        return self._snapshot()


# --------------------------------------------------------------------------- env
class MetaWorld(MjEnv):
    """pick-place-v3 / peg-insert-side-v3 (see module docstring).

    ``State.info``: ``success``, ``goal`` [3], ``obj_init_pos`` [3], ``prev_obs`` [18]
    (metaworld's frame stack), ``obj_to_target``, ``near_object``, ``grasp_reward``,
    ``in_place_reward``, ``task_index`` (-1 for ``reset_to_task``).
    """

    def __init__(self, task: str = "pick-place-v3", backend: str = "mjx", *,
                 contacts: str = "pruned", task_seed: int = 0,
                 rand_vecs: np.ndarray | None = None, solver_iterations: int | None = None,
                 ls_iterations: int | None = None, tolerance: float | None = None,
                 peg_vs_box: str = "box", box_box: str = "c", hand_hull: int | None = None):
        if task not in TASKS:
            raise ValueError(f"unknown metaworld task {task!r}; known: {', '.join(TASKS)}")
        self.task = task
        self.spec = TASKS[task]
        solver_iterations, ls_iterations = solver_iterations_for(  # module docstring, "Solver"
            backend, MJX_SOLVER, solver_iterations, ls_iterations)
        m = build_model(task, contacts=contacts, solver_iterations=solver_iterations,
                        ls_iterations=ls_iterations, tolerance=tolerance, peg_vs_box=peg_vs_box,
                        hand_hull=hand_hull)
        # MjEnv.__init__ would build the stock backend; ours adds the kinematics pass.
        self.mj_model = m
        self.frame_skip = FRAME_SKIP
        if backend == "mjx":
            self._backend = _KinematicMjx(m, FRAME_SKIP, box_box=box_box)
        elif backend == "mujoco":
            self._backend = _KinematicMujoco(m, FRAME_SKIP)
        else:
            raise ValueError(f"unknown backend {backend!r}")
        self.rand_vecs = np.asarray(rand_vecs if rand_vecs is not None
                                    else mt1_rand_vecs(task, task_seed), np.float64)
        self._ids(m)
        self._precompute_reset(m)

    # ---- static ids and reset constants
    def _ids(self, m):
        b = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)
        s = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n)
        self.hand_id, self.obj_id = b("hand"), b(self.spec.obj_body)
        self.rclaw_id, self.lclaw_id = b("rightclaw"), b("leftclaw")
        self.lpad_id, self.rpad_id = b("leftpad"), b("rightpad")
        self.reff_id, self.leff_id = s("rightEndEffector"), s("leftEndEffector")
        self.hand_mocap = int(m.body_mocapid[b("mocap")])
        self.obj_qpos = int(m.jnt_qposadr[m.body_jntadr[self.obj_id]])
        self.obj_dof = int(m.jnt_dofadr[m.body_jntadr[self.obj_id]])
        if self.task == "peg-insert-side-v3":
            self.box_mocap = int(m.body_mocapid[b("box")])
            self.grasp_site, self.head_site = s("pegGrasp"), s("pegHead")
            self.corner_sites = tuple(s(n) for n in (
                "bottom_right_corner_collision_box_1", "top_left_corner_collision_box_1",
                "bottom_right_corner_collision_box_2", "top_left_corner_collision_box_2"))
            assert np.allclose(m.site_quat[self.grasp_site], [1, 0, 0, 0])
        else:
            g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "objGeom")
            assert np.allclose(m.geom_quat[g], [1, 0, 0, 0]) and np.allclose(m.geom_pos[g], 0)
        assert self.obj_qpos == 9 and self.obj_dof == 9  # metaworld's _set_obj_xyz indices

    def _precompute_reset(self, m):
        """Metaworld's ``_reset_hand`` (50 env steps, ctrl [-1, 1]) once, in plain MuJoCo."""
        d = mujoco.MjData(m)
        mujoco.mj_resetData(m, d)
        mujoco.mj_forward(m, d)
        for _ in range(HAND_RESET_STEPS):
            d.mocap_pos[self.hand_mocap] = HAND_INIT_POS
            d.mocap_quat[self.hand_mocap] = MOCAP_QUAT
            d.ctrl[:] = [-1.0, 1.0]
            mujoco.mj_step(m, d, nstep=FRAME_SKIP)
        mujoco.mj_forward(m, d)
        self.reset_qpos = d.qpos.copy()
        self.reset_qvel = d.qvel.copy()
        self.reset_ctrl = d.ctrl.copy()
        self.reset_mocap_pos = d.mocap_pos.copy()
        self.reset_mocap_quat = d.mocap_quat.copy()
        self.reset_warmstart = d.qacc_warmstart.copy()
        self.init_tcp = (d.site_xpos[self.reff_id] + d.site_xpos[self.leff_id]) / 2
        self.init_left_pad = d.xpos[self.lpad_id].copy()
        self.init_right_pad = d.xpos[self.rpad_id].copy()
        if self.task == "peg-insert-side-v3":
            self.peg_head_pos_init = d.site_xpos[self.head_site].copy()

    # ---- API
    @property
    def observation_size(self) -> int:
        return OBS_SIZE

    @property
    def action_size(self) -> int:
        return 4

    def reset(self, rng) -> State:
        """Start one of the MT1 tasks, chosen uniformly with ``rng``."""
        idx = jax.random.randint(rng, (), 0, self.rand_vecs.shape[0])
        if self.backend == "mjx":
            rv = jnp.asarray(self.rand_vecs)[idx]
        else:
            idx = int(idx)
            rv = self.rand_vecs[idx]
        return self.reset_to_task(rv, task_index=idx)

    def reset_to_task(self, rand_vec, task_index=-1) -> State:
        """Reset to the task with metaworld ``rand_vec`` = (obj xyz, goal / box xyz)."""
        xp = self.xp
        rand_vec = xp.asarray(rand_vec)
        obj_pos, second = rand_vec[:3], rand_vec[3:]
        qpos = xp.asarray(self.reset_qpos)
        qpos = xp.concatenate([qpos[:9], obj_pos, qpos[12:]])
        qvel = xp.asarray(self.reset_qvel)
        qvel = xp.concatenate([qvel[:9], xp.zeros(6), qvel[15:]])
        mocap_pos = xp.asarray(self.reset_mocap_pos)
        if self.task == "peg-insert-side-v3":
            mocap_pos = _set_row(xp, mocap_pos, self.box_mocap, second)
            goal = second + xp.asarray(PEG_GOAL_OFFSET)
        else:
            goal = second
        data = self.pipeline_init(qpos, qvel, ctrl=xp.asarray(self.reset_ctrl),
                                  mocap_pos=mocap_pos,
                                  mocap_quat=xp.asarray(self.reset_mocap_quat))
        data = data.replace(qacc_warmstart=xp.asarray(self.reset_warmstart,
                                                     dtype=data.qacc_warmstart.dtype))
        curr = self._curr_obs(data)
        obs = xp.concatenate([curr, curr, goal]).astype(xp.float32)
        f = lambda v: xp.asarray(v, xp.float32)
        info = {"success": f(0.0), "goal": f(goal), "obj_init_pos": f(obj_pos),
                "prev_obs": f(curr), "obj_to_target": f(0.0), "near_object": f(0.0),
                "grasp_reward": f(0.0), "in_place_reward": f(0.0),
                "task_index": f(task_index)}
        return State(data=data, obs=obs, reward=f(0.0), done=f(0.0), info=info)

    def step(self, state: State, action) -> State:
        xp = self.xp
        a = xp.clip(xp.asarray(action, xp.float32), -1.0, 1.0)
        data = state.data
        hand = data.mocap_pos[self.hand_mocap] + a[:3] * ACTION_SCALE
        hand = xp.clip(hand, xp.asarray(self.spec.hand_low), xp.asarray(self.spec.hand_high))
        mocap_pos = _set_row(xp, data.mocap_pos, self.hand_mocap, hand)
        mocap_quat = _set_row(xp, data.mocap_quat, self.hand_mocap, xp.asarray(MOCAP_QUAT))
        ctrl = xp.stack([a[3], -a[3]])
        data = self.pipeline_step(data, ctrl, mocap_pos=mocap_pos, mocap_quat=mocap_quat)
        curr = self._curr_obs(data)
        goal = state.info["goal"]
        obs = self._clip_obs(xp, xp.concatenate([curr, state.info["prev_obs"], goal]))
        reward, terms = self._reward(xp, data, obs, a, state.info)
        success = (terms["obj_to_target"] <= 0.07).astype(xp.float32)
        f = lambda v: xp.asarray(v, xp.float32)
        info = dict(state.info, success=success, prev_obs=f(curr),
                    **{k: f(v) for k, v in terms.items()})
        return state.replace(data=data, obs=f(obs), reward=f(reward), done=f(0.0), info=info)

    # ---- observation
    def _obj_pos_quat(self, data):
        xp = self.xp
        quat = _scipy_quat(xp, data.xquat[self.obj_id])
        if self.task == "peg-insert-side-v3":
            return data.site_xpos[self.grasp_site], quat
        return data.xpos[self.obj_id], quat

    def _curr_obs(self, data):
        """metaworld ``_get_curr_obs_combined_no_goal`` (18 values)."""
        xp = self.xp
        hand = data.xpos[self.hand_id]
        gap = xp.linalg.norm(data.xpos[self.rclaw_id] - data.xpos[self.lclaw_id])
        gap = xp.clip(gap / 0.1, 0.0, 1.0)
        pos, quat = self._obj_pos_quat(data)
        return xp.concatenate([hand, gap[None], pos, quat, xp.zeros(7, dtype=hand.dtype)])

    @staticmethod
    def _clip_obs(xp, obs):
        lo = np.concatenate([HAND_SPACE_LOW, [-1.0], np.full(14, -np.inf)])
        hi = np.concatenate([HAND_SPACE_HIGH, [1.0], np.full(14, np.inf)])
        lo = np.concatenate([lo, lo, np.full(3, -np.inf)])
        hi = np.concatenate([hi, hi, np.full(3, np.inf)])
        return xp.clip(obs, xp.asarray(lo), xp.asarray(hi))

    # ---- reward ("v2")
    def _tcp(self, data):
        return (data.site_xpos[self.reff_id] + data.site_xpos[self.leff_id]) / 2

    def _reward(self, xp, data, obs, a, info):
        if self.task == "peg-insert-side-v3":
            return self._reward_peg(xp, data, obs, a, info)
        return self._reward_pick_place(xp, data, obs, a, info)

    def _reward_pick_place(self, xp, data, obs, a, info):
        tcp, obj, tcp_opened = self._tcp(data), obs[4:7], obs[3]
        target, obj_init = info["goal"], info["obj_init_pos"]
        obj_to_target = xp.linalg.norm(obj - target)
        tcp_to_obj = xp.linalg.norm(obj - tcp)
        in_place = _tolerance(xp, obj_to_target, 0.0, 0.05, xp.linalg.norm(obj_init - target))
        # SawyerPickPlaceEnvV3._gripper_caging_reward
        left_pad, right_pad = data.xpos[self.lpad_id], data.xpos[self.rpad_id]
        r_margin = xp.abs(xp.abs(obj[1] - self.init_right_pad[1]) - 0.05)
        l_margin = xp.abs(xp.abs(obj[1] - self.init_left_pad[1]) - 0.05)
        right = _tolerance(xp, obj[1] - right_pad[1], 0.015, 0.05, r_margin)
        left = _tolerance(xp, left_pad[1] - obj[1], 0.015, 0.05, l_margin)
        y_caging = _hamacher(xp, left, right)
        xz = np.array([0, 2])
        xz_dist = xp.linalg.norm(tcp[xz] - obj[xz])
        xz_margin = xp.linalg.norm(obj_init[xz] - xp.asarray(self.init_tcp)[xz]) - 0.005
        x_z_caging = _tolerance(xp, xz_dist, 0.0, 0.005, xz_margin)
        gripper_closed = xp.clip(a[3], 0.0, 1.0)
        caging = _hamacher(xp, y_caging, x_z_caging)
        gripping = xp.where(caging > 0.97, gripper_closed, 0.0)
        grasped = (_hamacher(xp, caging, gripping) + caging) / 2
        reward = _hamacher(xp, grasped, in_place)
        lifted = (tcp_to_obj < 0.02) & (tcp_opened > 0) & (obj[2] - 0.01 > obj_init[2])
        reward = xp.where(lifted, reward + 1.0 + 5.0 * in_place, reward)
        reward = xp.where(obj_to_target < 0.05, 10.0, reward)
        return reward, {"obj_to_target": obj_to_target, "near_object": tcp_to_obj <= 0.03,
                        "grasp_reward": grasped, "in_place_reward": in_place}

    def _reward_peg(self, xp, data, obs, a, info):
        tcp, obj, tcp_opened = self._tcp(data), obs[4:7], obs[3]
        target, obj_init = info["goal"], info["obj_init_pos"]
        head = data.site_xpos[self.head_site]
        tcp_to_obj = xp.linalg.norm(obj - tcp)
        scale = xp.asarray([1.0, 2.0, 2.0])
        obj_to_target = xp.linalg.norm((head - target) * scale)
        margin = xp.linalg.norm((xp.asarray(self.peg_head_pos_init) - target) * scale)
        in_place = _tolerance(xp, obj_to_target, 0.0, 0.07, margin)
        brc1, tlc1, brc2, tlc2 = (data.site_xpos[i] for i in self.corner_sites)
        box1 = _rect_prism_tolerance(xp, head, brc1, tlc1)
        box2 = _rect_prism_tolerance(xp, head, brc2, tlc2)
        in_place = _hamacher(xp, in_place, _hamacher(xp, box2, box1))
        # SawyerXYZEnv._gripper_caging_reward(obj_radius=0.0075, pad_success_thresh=0.03,
        #                                      object_reach_radius=0.01, xz_thresh=0.005,
        #                                      high_density=True)
        pad_y = xp.stack([data.xpos[self.lpad_id][1], data.xpos[self.rpad_id][1]])
        pad_to_obj = xp.abs(pad_y - obj[1])
        lr_margin = xp.abs(xp.abs(pad_y - obj_init[1]) - 0.03)
        c0 = _tolerance(xp, pad_to_obj[0], 0.0075, 0.03, lr_margin[0])
        c1 = _tolerance(xp, pad_to_obj[1], 0.0075, 0.03, lr_margin[1])
        caging_y = _hamacher(xp, c0, c1)
        xz = np.array([0, 2])
        xz_margin = xp.linalg.norm(obj_init[xz] - xp.asarray(self.init_tcp)[xz]) - 0.005
        caging_xz = _tolerance(xp, xp.linalg.norm(tcp[xz] - obj[xz]), 0.0, 0.005, xz_margin)
        gripper_closed = xp.clip(a[3], 0.0, 1.0)
        caging = _hamacher(xp, caging_y, caging_xz)
        gripping = xp.where(caging > 0.97, gripper_closed, 0.0)
        grasped = (_hamacher(xp, caging, gripping) + caging) / 2
        lifted = (tcp_to_obj < 0.08) & (tcp_opened > 0) & (obj[2] - 0.01 > obj_init[2])
        grasped = xp.where(lifted, 1.0, grasped)
        reward = _hamacher(xp, grasped, in_place)
        reward = xp.where(lifted, reward + 1.0 + 5.0 * in_place, reward)
        reward = xp.where(obj_to_target <= 0.07, 10.0, reward)
        return reward, {"obj_to_target": obj_to_target, "near_object": tcp_to_obj <= 0.03,
                        "grasp_reward": grasped, "in_place_reward": in_place}
