"""Meta-World's MJCF for our functional envs: ``build_model`` loads metaworld's own model of
a task and applies what MJX needs (pick-place's box stand-in for the cylinder puck, contact
masks pruned to the pairs that can touch, peg-insert's hole block as a mocap body, the weld
data of ``reset_mocap_welds``); ``mt1_rand_vecs`` gives the 50 MT1 tasks. Why each change and
its measured effect: docs/envs_metaworld.md.
"""

from __future__ import annotations

import dataclasses
import os
import pickle

import mujoco
import numpy as np

__all__ = ["TaskSpec", "TASKS", "PARTNERS", "build_model", "mt1_rand_vecs"]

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
    """Metaworld's MJCF for ``task`` with the MJX changes (docs/envs_metaworld.md).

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
