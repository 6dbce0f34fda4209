"""AntMaze medium / large: D4RL's ``antmaze-*-diverse-v2`` ant and maps, MJX or plain MuJoCo.

Our own code, with the dynamics read from D4RL's source (model, reset, v2 goal noise, sparse
reward, termination at the goal). The MJX-side design is switchable and exact by default:
``walls`` (how the maze walls collide: D4RL's static boxes, or mocap proxies on the wall cells
the ant can reach, default "quadrant"), ``wall_colliders``, and MJX's solver iteration cap
(:data:`MJX_SOLVER`) and contact slots (:data:`MJX_MAX_CONTACTS`). The D4RL facts, the
exactness arguments and the measurements behind each default: docs/envs_antmaze.md.
"""

from __future__ import annotations

import math

import jax
import mujoco
import numpy as np

from dcsl_jax.envs.backends import solver_iterations_for, with_mjx_numerics
from dcsl_jax.envs.core import MjEnv, State

R, G = "r", "g"

# d4rl/locomotion/maze_env.py BIG_MAZE_TEST and HARDEST_MAZE_TEST (evaluation maps of the
# registered -diverse-v2 envs) and the training maps BIG_MAZE / HARDEST_MAZE whose G cells
# are the goals of D4RL's -diverse datasets (same walls, several G cells).
MAZES: dict[str, list[list]] = {
    "medium": [[1, 1, 1, 1, 1, 1, 1, 1],
               [1, R, 0, 1, 1, 0, 0, 1],
               [1, 0, 0, 1, 0, 0, 0, 1],
               [1, 1, 0, 0, 0, 1, 1, 1],
               [1, 0, 0, 1, 0, 0, 0, 1],
               [1, 0, 1, 0, 0, 1, 0, 1],
               [1, 0, 0, 0, 1, 0, G, 1],
               [1, 1, 1, 1, 1, 1, 1, 1]],
    "large": [[1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1],
              [1, R, 0, 0, 0, 1, 0, 0, 0, 0, 0, 1],
              [1, 0, 1, 1, 0, 1, 0, 1, 0, 1, 0, 1],
              [1, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1],
              [1, 0, 1, 1, 1, 1, 0, 1, 1, 1, 0, 1],
              [1, 0, 0, 1, 0, 1, 0, 0, 0, 0, 0, 1],
              [1, 1, 0, 1, 0, 1, 0, 1, 0, 1, 1, 1],
              [1, 0, 0, 1, 0, 0, 0, 1, 0, G, 0, 1],
              [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1]],
}
# G cells of D4RL's dataset-generation maps BIG_MAZE / HARDEST_MAZE (row, col).
DATASET_GOAL_CELLS: dict[str, tuple[tuple[int, int], ...]] = {
    "medium": ((2, 6), (5, 1), (6, 5)),
    "large": ((1, 6), (3, 5), (3, 10), (5, 2), (7, 4), (7, 6), (7, 9)),
}

MAZE_SIZE_SCALING = 4.0
MAZE_HEIGHT = 0.5
FRAME_SKIP = 5
ACTION_SCALE = 30.0          # NormalizedBoxEnv: a in [-1, 1] -> 30 a
GOAL_RADIUS = 0.5
ANT_REACH = 1.22             # m: the farthest an ant geom reaches from the torso centre
OBS_SIZE = 29
PARK_Z = -50.0               # parked proxy boxes: far below the floor, out of reach
WALL_MODES = ("full", "neighbors", "quadrant", "halfspace", "none")
N_PROXY = {"full": 0, "neighbors": 8, "quadrant": 3, "halfspace": 3, "none": 0}
MJX_SOLVER = (6, 10)           # MJX caps (Newton, line search); exact: C capped = D4RL's
MJX_MAX_CONTACTS = 16          # MJX contact slots kept (deepest first); C never had > 5
COLLIDER_MODES = ("all", "torso_ankles")

# Joint order in qpos[7:15]: hip_1, ankle_1, hip_2, ankle_2, hip_3, ankle_3, hip_4, ankle_4.
# Actuator order (ctrl): hip_4, ankle_4, hip_1, ankle_1, hip_2, ankle_2, hip_3, ankle_3.
CTRL_TO_QPOS_JOINT = (6, 7, 0, 1, 2, 3, 4, 5)  # ctrl k drives joint CTRL_TO_QPOS_JOINT[k]

_LEGS = (  # (body name, aux dir, leg geom, ankle geom, ankle axis, ankle range)
    ("front_left_leg", (1, 1), "left_leg_geom", "left_ankle_geom", "-1 1 0", "30 70"),
    ("front_right_leg", (-1, 1), "right_leg_geom", "right_ankle_geom", "1 1 0", "-70 -30"),
    ("back_leg", (-1, -1), "back_leg_geom", "third_ankle_geom", "-1 1 0", "-70 -30"),
    ("right_back_leg", (1, -1), "rightback_leg_geom", "fourth_ankle_geom", "1 1 0", "30 70"),
)


def maze_walls(maze: str) -> np.ndarray:
    """[rows, cols] bool array, True where the cell is a wall."""
    return np.array([[c == 1 for c in row] for row in MAZES[maze]], bool)


def _find_cell(maze: str, marker, name: str) -> tuple[int, int]:
    for i, row in enumerate(MAZES[maze]):
        for j, c in enumerate(row):
            if c == marker:
                return i, j
    raise ValueError(f"maze {maze!r} has no {name} cell")


def reset_cell(maze: str) -> tuple[int, int]:
    """(row, col) of the R cell: the origin of the world frame."""
    return _find_cell(maze, R, "R")


def goal_cell(maze: str) -> tuple[int, int]:
    """(row, col) of the evaluation G cell."""
    return _find_cell(maze, G, "G")


def cell_to_xy(maze: str, rowcol, xp=np):
    """World xy of a cell's centre (D4RL's ``_rowcol_to_xy`` without noise)."""
    r0, c0 = reset_cell(maze)
    rowcol = xp.asarray(rowcol)
    return xp.stack([(rowcol[..., 1] - c0) * MAZE_SIZE_SCALING,
                     (rowcol[..., 0] - r0) * MAZE_SIZE_SCALING], -1).astype(xp.float32)


def xy_to_cell(maze: str, xy, xp=np):
    """(row, col) of the cell containing ``xy`` (nearest cell centre).

    Decision: D4RL's ``_xy_to_rowcol`` floors ``1 + xy / s``, which is offset by half a
    cell from the cell boxes; we round to the cell that actually contains the point.
    """
    r0, c0 = reset_cell(maze)
    xy = xp.asarray(xy)
    col = xp.round(xy[..., 0] / MAZE_SIZE_SCALING).astype(xp.int32) + c0
    row = xp.round(xy[..., 1] / MAZE_SIZE_SCALING).astype(xp.int32) + r0
    return xp.stack([row, col], -1)


def _fmt(v) -> str:
    return " ".join(f"{x:.6g}" for x in v)


def ant_maze_xml(maze: str, walls: str = "quadrant", wall_colliders: str = "all",
                 solver_iterations: int | None = None, ls_iterations: int | None = None,
                 max_contacts: int | None = None) -> str:
    """MJCF of D4RL's ant in ``maze`` with the chosen wall design (docs/envs_antmaze.md).

    Collision bits: floor contype 1 / conaffinity 1 (D4RL); ant geoms contype 1,
    conaffinity 0 (D4RL: no self-collision) plus bit 2 in contype for wall colliders;
    walls contype 0 / conaffinity 2 -- so walls touch only the chosen ant geoms. In
    "full" mode with "all" colliders this is D4RL's filter exactly (walls contype 1 /
    conaffinity 1 made walls-floor pairs too, but both are static, so MuJoCo drops them).
    """
    if walls not in WALL_MODES:
        raise ValueError(f"walls must be one of {WALL_MODES}, got {walls!r}")
    if wall_colliders not in COLLIDER_MODES:
        raise ValueError(f"wall_colliders must be one of {COLLIDER_MODES}, got {wall_colliders!r}")
    wall_geoms = ({"torso_geom"} | {leg[3] for leg in _LEGS}
                  if wall_colliders == "torso_ankles" else None)

    def ct(name):  # contype for an ant geom
        return 3 if (wall_geoms is None or name in wall_geoms) else 1

    s, h = MAZE_SIZE_SCALING, MAZE_HEIGHT
    opt = ['timestep="0.02"', 'integrator="RK4"']
    if solver_iterations is not None:
        opt.append(f'iterations="{int(solver_iterations)}"')
    if ls_iterations is not None:
        opt.append(f'ls_iterations="{int(ls_iterations)}"')
    legs = []
    for body, (dx, dy), leg_geom, ankle_geom, axis, rng in _LEGS:
        i = len(legs) + 1
        aux = (0.2 * dx, 0.2 * dy, 0.0)
        legs.append(f"""
      <body name="{body}" pos="0 0 0">
        <geom name="aux_{i}_geom" type="capsule" size="0.08" fromto="0 0 0 {_fmt(aux)}" contype="{ct(f'aux_{i}_geom')}"/>
        <body name="aux_{i}" pos="{_fmt(aux)}">
          <joint name="hip_{i}" type="hinge" pos="0 0 0" axis="0 0 1" range="-30 30"/>
          <geom name="{leg_geom}" type="capsule" size="0.08" fromto="0 0 0 {_fmt(aux)}" contype="{ct(leg_geom)}"/>
          <body pos="{_fmt(aux)}">
            <joint name="ankle_{i}" type="hinge" pos="0 0 0" axis="{axis}" range="{rng}"/>
            <geom name="{ankle_geom}" type="capsule" size="0.08" fromto="0 0 0 {0.4 * dx:.6g} {0.4 * dy:.6g} 0" contype="{ct(ankle_geom)}"/>
          </body>
        </body>
      </body>""")
    wall_mask = maze_walls(maze)
    r0, c0 = reset_cell(maze)
    static = []
    collide_static = walls == "full"
    for i, j in zip(*np.nonzero(wall_mask)):
        pos = ((j - c0) * s, (i - r0) * s, h / 2 * s)
        bits = 'contype="0" conaffinity="2"' if collide_static else 'contype="0" conaffinity="0"'
        static.append(f'    <geom name="block_{i}_{j}" type="box" pos="{_fmt(pos)}" '
                      f'size="{_fmt((s / 2, s / 2, h / 2 * s))}" {bits} rgba="0.7 0.5 0.3 1"/>')
    proxies = []
    plane_slots = 2 if walls == "halfspace" else 0
    for k in range(plane_slots):  # planes' own size only matters for rendering
        proxies.append(f"""    <body name="proxy_{k}" mocap="true" pos="0 0 {PARK_Z}">
      <geom name="proxy_wall_{k}" type="plane" size="{_fmt((s / 2, h / 2 * s, 0.1))}" contype="0" conaffinity="2" rgba="0.9 0.2 0.2 0.3"/>
    </body>""")
    for k in range(plane_slots, N_PROXY[walls]):
        proxies.append(f"""    <body name="proxy_{k}" mocap="true" pos="0 0 {PARK_Z}">
      <geom name="proxy_wall_{k}" type="box" size="{_fmt((s / 2, s / 2, h / 2 * s))}" contype="0" conaffinity="2" rgba="0.9 0.2 0.2 0.3"/>
    </body>""")
    return with_mjx_numerics(f"""<mujoco model="d4rl_ant_maze_{maze}_{walls}">
  <compiler inertiafromgeom="true" angle="degree" coordinate="local"/>
  <option {' '.join(opt)}/>
  <default>
    <joint limited="true" armature="1" damping="1"/>
    <geom condim="3" conaffinity="0" margin="0.01" friction="1 0.5 0.5" solref=".02 1" solimp=".8 .8 .01" rgba="0.8 0.6 0.4 1" density="5.0"/>
  </default>
  <worldbody>
    <light directional="true" diffuse="1 1 1" specular=".1 .1 .1" pos="0 0 1.3" dir="0 0 -1.3"/>
    <geom name="floor" pos="0 0 0" size="40 40 40" type="plane" contype="1" conaffinity="1" condim="3" rgba="0.8 0.9 0.8 1"/>
{chr(10).join(static)}
{chr(10).join(proxies)}
    <body name="torso" pos="0 0 0.75">
      <geom name="torso_geom" type="sphere" size="0.25" pos="0 0 0" contype="{ct('torso_geom')}" rgba="0.3 0.9 0.5 1"/>
      <joint name="root" type="free" limited="false" pos="0 0 0" axis="0 0 1" margin="0.01" armature="0" damping="0"/>{''.join(legs)}
    </body>
  </worldbody>
  <actuator>
    <motor joint="hip_4" ctrlrange="-30 30" ctrllimited="true"/>
    <motor joint="ankle_4" ctrlrange="-30 30" ctrllimited="true"/>
    <motor joint="hip_1" ctrlrange="-30 30" ctrllimited="true"/>
    <motor joint="ankle_1" ctrlrange="-30 30" ctrllimited="true"/>
    <motor joint="hip_2" ctrlrange="-30 30" ctrllimited="true"/>
    <motor joint="ankle_2" ctrlrange="-30 30" ctrllimited="true"/>
    <motor joint="hip_3" ctrlrange="-30 30" ctrllimited="true"/>
    <motor joint="ankle_3" ctrlrange="-30 30" ctrllimited="true"/>
  </actuator>
</mujoco>
""", max_contact_points=max_contacts or None)  # MJX-only; plain MuJoCo ignores it


def _proxy_offsets(walls: str) -> np.ndarray:
    if walls == "neighbors":
        return np.array([(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1)
                         if (dr, dc) != (0, 0)], np.int32)
    return np.zeros((0, 2), np.int32)


_C45 = math.sqrt(0.5)


def proxy_poses(maze: str, walls: str, xy, xp=np):
    """(mocap_pos [n_proxy, 3], mocap_quat [n_proxy, 4]) of the proxy walls for a torso at ``xy``.

    Pure (numpy or jnp via ``xp``). Unused proxies are parked at ``PARK_Z`` (below the
    floor, > ANT_REACH from the ant) so shapes stay static.
    """
    if walls == "halfspace":
        return _halfspace_poses(maze, xy, xp)
    pos = _proxy_box_positions(maze, walls, xy, xp)
    quat = xp.tile(xp.asarray([[1.0, 0.0, 0.0, 0.0]], xp.float32), (pos.shape[0], 1))
    return pos, quat


def _quadrant(maze: str, xy, xp):
    """The torso's cell, its centre and the quadrant signs (sx, sy) in {-1, +1}."""
    cell = xy_to_cell(maze, xy, xp)
    center = cell_to_xy(maze, cell, xp)
    sign = xp.where(xp.asarray(xy) >= center, 1, -1).astype(xp.int32)
    return cell, center, sign


def _halfspace_poses(maze: str, xy, xp):
    wall_mask = xp.asarray(maze_walls(maze))
    (r, c), center, (sx, sy) = _quadrant(maze, xy, xp)
    wx, wy, wd = wall_mask[r, c + sx], wall_mask[r + sy, c], wall_mask[r + sy, c + sx]
    half = MAZE_SIZE_SCALING / 2
    f32 = lambda v: xp.asarray(v, xp.float32)  # noqa: E731
    z = f32(MAZE_HEIGHT / 2 * MAZE_SIZE_SCALING)
    park_pos, up = f32([0.0, 0.0, PARK_Z]), f32([1.0, 0.0, 0.0, 0.0])
    # plane normals (-sx, 0, 0) and (0, -sy, 0): the plane's z axis turned about y / x by 90 deg
    on_x, on_y = wx & (wy | wd), wy & (wx | wd)
    plane_x = xp.where(on_x, xp.stack([center[0] + sx * half, center[1], z]), park_pos)
    quat_x = xp.where(on_x, f32([_C45, 0, 0, 0]) + f32([0, 0, -_C45, 0]) * sx, up)
    plane_y = xp.where(on_y, xp.stack([center[0], center[1] + sy * half, z]), park_pos)
    quat_y = xp.where(on_y, f32([_C45, 0, 0, 0]) + f32([0, _C45, 0, 0]) * sy, up)
    alone = (wx.astype(xp.int32) + wy.astype(xp.int32) + wd.astype(xp.int32)) == 1
    dr = xp.where(wx, 0, sy)  # the one wall cell: X = (0, sx), Y = (sy, 0), D = (sy, sx)
    dc = xp.where(wy, 0, sx)
    box_xy = cell_to_xy(maze, xp.stack([r + dr, c + dc]), xp)
    box = xp.where(alone, xp.concatenate([box_xy, z[None]]), park_pos)
    return (xp.stack([plane_x, plane_y, box]).astype(xp.float32),
            xp.stack([quat_x, quat_y, up]).astype(xp.float32))


def _proxy_box_positions(maze: str, walls: str, xy, xp):
    wall_mask = xp.asarray(maze_walls(maze))
    rows, cols = wall_mask.shape
    cell, _, sign = _quadrant(maze, xy, xp)
    if walls == "quadrant":
        offsets = xp.stack([xp.stack([0 * sign[1], sign[0]]),      # side in x: (row, col+sx)
                            xp.stack([sign[1], 0 * sign[0]]),      # side in y: (row+sy, col)
                            xp.stack([sign[1], sign[0]])])         # diagonal
    else:
        offsets = xp.asarray(_proxy_offsets(walls))
    nb = cell[None, :] + offsets
    nb = xp.stack([xp.clip(nb[:, 0], 0, rows - 1), xp.clip(nb[:, 1], 0, cols - 1)], -1)
    is_wall = wall_mask[nb[:, 0], nb[:, 1]]
    nb_xy = cell_to_xy(maze, nb, xp)
    z = xp.where(is_wall, MAZE_HEIGHT / 2 * MAZE_SIZE_SCALING, PARK_Z)
    return xp.concatenate([nb_xy, z[:, None].astype(xp.float32)], -1)


class AntMaze(MjEnv):
    """D4RL ``antmaze-{medium,large}-diverse-v2`` as a functional env.

    Args:
      maze: "medium" | "large".
      backend: "mjx" | "mujoco".
      walls, wall_colliders, solver_iterations, ls_iterations, max_contacts: physics
        design switches (docs/envs_antmaze.md); ``None`` = D4RL's settings in plain MuJoCo,
        :data:`MJX_SOLVER` and :data:`MJX_MAX_CONTACTS` in MJX.
      terminate_on_success: D4RL's eval envs end the episode when the goal is reached
        (``done``); False keeps going (data generation, D4RL's ``eval=False``).
      goal_noise: True = v2 per-episode goal noise; False = the G cell centre exactly.

    State.info: ``success`` (1.0 within 0.5 m), ``goal`` [2] (this episode's goal).
    Actions are in [-1, 1] (D4RL dataset convention) and scaled by 30 to motor torques.
    """

    def __init__(self, maze: str = "large", backend: str = "mjx", *, walls: str = "quadrant",
                 wall_colliders: str = "all", solver_iterations: int | None = None,
                 ls_iterations: int | None = None, max_contacts: int | None = None,
                 terminate_on_success: bool = True, goal_noise: bool = True):
        if maze not in MAZES:
            raise ValueError(f"maze must be one of {tuple(MAZES)}, got {maze!r}")
        # None = the MJX caps, exact on this model (docs/envs_antmaze.md)
        solver_iterations, ls_iterations = solver_iterations_for(
            backend, MJX_SOLVER, solver_iterations, ls_iterations)
        if backend == "mjx" and max_contacts is None:
            max_contacts = MJX_MAX_CONTACTS
        xml = ant_maze_xml(maze, walls, wall_colliders, solver_iterations, ls_iterations,
                           max_contacts)
        super().__init__(mujoco.MjModel.from_xml_string(xml), backend=backend,
                         frame_skip=FRAME_SKIP)
        self.maze, self.walls, self.wall_colliders = maze, walls, wall_colliders
        self.terminate_on_success = bool(terminate_on_success)
        self.goal_noise = bool(goal_noise)
        self.init_qpos = np.array(self.mj_model.qpos0, np.float32)  # gym: qpos0, not the numeric
        self.eval_goal_cell = goal_cell(maze)
        self.n_proxy = N_PROXY[walls]
        assert self.mj_model.nq == 15 and self.mj_model.nv == 14 and self.mj_model.nu == 8

    observation_size = OBS_SIZE
    action_size = 8

    # ---- pieces (pure; xp-generic) ----
    def _obs(self, data):
        xp = self.xp
        return xp.concatenate([data.qpos[:15], data.qvel[:14]]).astype(xp.float32)

    def _mocap(self, xy):
        if self.n_proxy == 0:
            return {}
        pos, quat = proxy_poses(self.maze, self.walls, xy, self.xp)
        return {"mocap_pos": pos, "mocap_quat": quat}

    def sample_goal(self, rng):
        """v2 goal: G cell + U(0, s/4) + U(0, 0.5) s/4 per coordinate, then max(., 0)."""
        xp = self.xp
        base = cell_to_xy(self.maze, np.array(self.eval_goal_cell), np)
        if not self.goal_noise:
            return xp.asarray(base)
        k1, k2 = jax.random.split(rng)
        noise = (jax.random.uniform(k1, (2,), maxval=MAZE_SIZE_SCALING * 0.25)
                 + jax.random.uniform(k2, (2,), maxval=0.5) * 0.25 * MAZE_SIZE_SCALING)
        return xp.maximum(xp.asarray(base) + xp.asarray(noise), 0).astype(xp.float32)

    def reset(self, rng) -> State:
        """D4RL reset at the origin (qpos0 + U(-.1,.1), qvel 0.1 N(0,1)) and a v2 goal."""
        k_goal, k_pos, k_vel = jax.random.split(rng, 3)
        qpos = self.init_qpos + jax.random.uniform(k_pos, (15,), minval=-0.1, maxval=0.1)
        qvel = 0.1 * jax.random.normal(k_vel, (14,))
        return self.reset_to(qpos, qvel, self.sample_goal(k_goal))

    def reset_to(self, qpos, qvel, goal) -> State:
        """Start from a given state and goal (generators place the ant in any cell)."""
        xp = self.xp
        qpos, qvel, goal = (xp.asarray(qpos, xp.float32), xp.asarray(qvel, xp.float32),
                            xp.asarray(goal, xp.float32))
        # D4RL adds U(-.1,.1) to the quaternion too. Plain MuJoCo's mj_forward normalises
        # it in place, MJX does not: normalise here so both backends (and the recorded
        # observation) start from the same, valid state.
        quat = qpos[3:7] / xp.sqrt(xp.sum(qpos[3:7] ** 2))
        qpos = xp.concatenate([qpos[:3], quat, qpos[7:]])
        data = self.pipeline_init(qpos, qvel, **self._mocap(qpos[:2]))
        success = self._success(data, goal)
        return State(data=data, obs=self._obs(data), reward=xp.float32(0), done=xp.float32(0),
                     info={"success": success, "goal": goal})

    def _success(self, data, goal):
        xp = self.xp
        dist = xp.sqrt(xp.sum((data.qpos[:2] - goal) ** 2))
        return (dist <= GOAL_RADIUS).astype(xp.float32)

    def step(self, state: State, action) -> State:
        xp = self.xp
        ctrl = xp.clip(xp.asarray(action, xp.float32), -1.0, 1.0) * ACTION_SCALE
        data = self.pipeline_step(state.data, ctrl, **self._mocap(state.data.qpos[:2]))
        success = self._success(data, state.info["goal"])
        done = success if self.terminate_on_success else xp.float32(0)
        return state.replace(data=data, obs=self._obs(data), reward=success,
                             done=xp.asarray(done, xp.float32),
                             info=dict(state.info, success=success))
