"""PointMaze medium / large (gymnasium-robotics 1.4.2) as a functional env, MJX or plain MuJoCo.

The model is gymnasium-robotics' own (``Maze.make_maze``'s XML, unchanged; MJX loads it as is),
the dynamics, observation, reset distribution and sparse success are ``PointEnv``'s /
``PointMaze_*-v3``'s; the task is continuing (reaching the goal ends nothing). MJX only: the
ball is collided with its :data:`MJX_MAX_GEOM_PAIRS` nearest wall boxes and the solver is
capped at :data:`MJX_SOLVER`, both exact on this model. Facts and evidence:
docs/envs_metaworld.md, "PointMaze".
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from dcsl_jax.envs.backends import solver_iterations_for, with_mjx_numerics
from dcsl_jax.envs.core import MjEnv, State

__all__ = ["PointMaze", "maze_xml", "SUCCESS_DISTANCE"]

SUCCESS_DISTANCE = 0.45
POSITION_NOISE = 0.25
MAX_SPEED = 5.0
MJX_MAX_GEOM_PAIRS = 8   # sphere-box pairs MJX collides (nearest first); <= 4 can touch
MJX_SOLVER = (4, 10)     # MJX Newton / line-search caps; exact: C capped = its 20 / 50


def _maze_map(maze: str):
    from gymnasium_robotics.envs.maze import maps

    try:
        return {"medium": maps.MEDIUM_MAZE, "large": maps.LARGE_MAZE}[maze]
    except KeyError:
        raise ValueError(f"maze must be 'medium' or 'large', got {maze!r}") from None


def maze_xml(maze: str) -> tuple[str, np.ndarray, list]:
    """(MJCF text, free-cell centres [K, 2], maze map) from gymnasium-robotics' generator.

    ``make_maze`` writes a temporary XML file; we read it and delete it.
    """
    import gymnasium_robotics
    from gymnasium_robotics.envs.maze.maze_v4 import Maze

    maze_map = _maze_map(maze)
    agent = os.path.join(os.path.dirname(gymnasium_robotics.__file__), "envs", "assets",
                         "point", "point.xml")
    info, path = Maze.make_maze(agent, maze_map, maze_size_scaling=1, maze_height=0.4)
    try:
        with open(path) as f:
            xml = f.read()
    finally:
        os.remove(path)
    # No "g"/"r"/"c" cells in these maps: goals and resets both range over all free cells.
    cells = np.array(info.unique_goal_locations, np.float64)
    return xml, cells, maze_map


class PointMaze(MjEnv):
    """Functional PointMaze (docs/envs_metaworld.md). ``info``: ``success``, ``goal`` [2]."""

    def __init__(self, maze: str = "medium", backend: str = "mjx", *,
                 start_cell: tuple[int, int] | None = None,
                 goal_cell: tuple[int, int] | None = None):
        xml, cells, maze_map = maze_xml(maze)
        if backend == "mjx":  # MJX-only settings, exact on this model
            xml = with_mjx_numerics(xml, max_geom_pairs=MJX_MAX_GEOM_PAIRS)
        model = mujoco.MjModel.from_xml_string(xml)
        iterations, ls_iterations = solver_iterations_for(backend, MJX_SOLVER)
        if iterations is not None:
            model.opt.iterations, model.opt.ls_iterations = iterations, ls_iterations
        super().__init__(model, backend=backend, frame_skip=1)
        self.maze = maze
        self.maze_map = maze_map
        self.cells = cells
        self.start_cell, self.goal_cell = start_cell, goal_cell
        self._fixed = {k: self.cell_xy(c) for k, c in (("start", start_cell), ("goal", goal_cell))
                       if c is not None}

    def cell_xy(self, rowcol) -> np.ndarray:
        """Centre of map cell (row, col), as gymnasium-robotics' ``cell_rowcol_to_xy``;
        a wall cell is refused."""
        r, c = (int(v) for v in rowcol)
        rows, cols = len(self.maze_map), len(self.maze_map[0])
        if not (0 <= r < rows and 0 <= c < cols) or self.maze_map[r][c] == 1:
            raise ValueError(f"cell {(r, c)} is not a free cell of the {self.maze} maze")
        return np.array([(c + 0.5) - cols / 2, rows / 2 - (r + 0.5)], np.float64)

    @property
    def observation_size(self) -> int:
        return 4

    @property
    def action_size(self) -> int:
        return 2

    def sample_goal_and_start(self, rng):
        """(goal xy, start xy) with gymnasium-robotics' reset distribution (pure jnp).

        A fixed ``goal_cell`` / ``start_cell`` (downstream tasks) replaces the uniform cell
        draw; the U(-0.25, 0.25) noise per axis is kept."""
        cells = jnp.asarray(self.cells)
        k_goal, k_gnoise, k_start, k_snoise = jax.random.split(rng, 4)
        noise = lambda k: jax.random.uniform(k, (2,), minval=-POSITION_NOISE,
                                             maxval=POSITION_NOISE)
        if "goal" in self._fixed:
            goal = jnp.asarray(self._fixed["goal"], jnp.float32)
        else:
            goal = cells[jax.random.randint(k_goal, (), 0, cells.shape[0])]
        goal = goal + noise(k_gnoise)
        if "start" in self._fixed:
            start = jnp.asarray(self._fixed["start"], jnp.float32)
        else:
            ok = jnp.linalg.norm(cells - goal, axis=-1) > 0.5
            start = cells[jax.random.choice(k_start, cells.shape[0], p=ok / ok.sum())]
        return goal, start + noise(k_snoise)

    def reset(self, rng) -> State:
        goal, start = self.sample_goal_and_start(rng)
        if self.backend == "mujoco":
            goal, start = np.asarray(goal, np.float64), np.asarray(start, np.float64)
        return self.reset_to(start, goal)

    def reset_to(self, start_xy, goal_xy) -> State:
        """Start at ``start_xy`` (zero velocity) with goal ``goal_xy``."""
        xp = self.xp
        data = self.pipeline_init(xp.asarray(start_xy), xp.zeros(2))
        goal = xp.asarray(goal_xy, xp.float32)
        obs = self._obs(data)
        success = self._success(obs, goal)
        return State(data=data, obs=obs, reward=success, done=xp.float32(0.0),
                     info={"success": success, "goal": goal})

    def step(self, state: State, action) -> State:
        xp = self.xp
        data = state.data
        data = data.replace(qvel=xp.clip(data.qvel, -MAX_SPEED, MAX_SPEED))
        ctrl = xp.clip(xp.asarray(action), -1.0, 1.0)
        data = self.pipeline_step(data, ctrl)
        obs = self._obs(data)
        success = self._success(obs, state.info["goal"])
        return state.replace(data=data, obs=obs, reward=success, done=xp.float32(0.0),
                             info=dict(state.info, success=success))

    def _obs(self, data):
        xp = self.xp
        return xp.concatenate([data.qpos, data.qvel]).astype(xp.float32)

    def _success(self, obs, goal):
        xp = self.xp
        return (xp.linalg.norm(obs[:2] - goal) <= SUCCESS_DISTANCE).astype(xp.float32)
