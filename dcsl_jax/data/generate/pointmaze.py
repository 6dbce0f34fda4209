"""PointMaze datasets in the style of D4RL's maze2d, from gymnasium-robotics (plain MuJoCo).

D4RL's `generate_maze2d_datasets.py` re-done on `PointMaze_Medium-v3` / `PointMaze_Large-v3`:
a BFS waypoint controller with D4RL's PD gains and action noise drives the ball between random
free cells, drawing a new goal at each success; fixed-length episodes (the generator's own 500
steps by default), `timeouts` at the last step, `terminals` False. Seeded: one seed gives
identical arrays. Procedure and measurements: docs/data.md, "pointmaze".
"""
from __future__ import annotations

import time
from collections import deque
from typing import Sequence

import numpy as np

VERSION = 1
ENV_IDS = {"medium": "PointMaze_Medium-v3", "large": "PointMaze_Large-v3"}
DEFAULT_EPISODES = 200          # 200 x 500 = 100k steps: see docs/data.md for timings
DEFAULT_EPISODE_LENGTH = 500    # this generator's episodes, not the env's 600 / 800 time limit

Cell = tuple[int, int]


# ---------------------------------------------------------------- maze grid (pure)
def is_free(maze_map: Sequence[Sequence], cell: Cell) -> bool:
    """True for a cell inside the map that is not a wall (1); 0, "g", "r", "c" are free."""
    r, c = cell
    return 0 <= r < len(maze_map) and 0 <= c < len(maze_map[0]) and maze_map[r][c] != 1


def free_cells(maze_map: Sequence[Sequence]) -> list[Cell]:
    """Every free cell, row-major (a fixed order, so seeded draws are reproducible)."""
    return [(r, c) for r in range(len(maze_map)) for c in range(len(maze_map[0]))
            if is_free(maze_map, (r, c))]


def bfs_path(maze_map: Sequence[Sequence], start: Cell, goal: Cell) -> list[Cell]:
    """Shortest 4-connected path of free cells from start to goal, both included.

    Neighbours are visited in a fixed order (up, down, left, right) so ties between
    equally short paths always resolve the same way. ValueError if unreachable.
    """
    start, goal = tuple(map(int, start)), tuple(map(int, goal))
    for name, cell in (("start", start), ("goal", goal)):
        if not is_free(maze_map, cell):
            raise ValueError(f"{name} cell {cell} is a wall or outside the maze")
    parent: dict[Cell, Cell | None] = {start: None}
    queue = deque([start])
    while queue:
        cell = queue.popleft()
        if cell == goal:
            break
        for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            nxt = (cell[0] + dr, cell[1] + dc)
            if nxt not in parent and is_free(maze_map, nxt):
                parent[nxt] = cell
                queue.append(nxt)
    if goal not in parent:
        raise ValueError(f"goal cell {goal} is not reachable from {start}")
    path = [goal]
    while parent[path[-1]] is not None:
        path.append(parent[path[-1]])
    return path[::-1]


def path_waypoints(maze, path: Sequence[Cell], goal_xy: np.ndarray) -> np.ndarray:
    """[len(path) - 1, 2] xy targets: centres of path[1:], the last replaced by the goal.

    A one-cell path (ball already in the goal's cell) gives the goal alone.
    """
    centres = [maze.cell_rowcol_to_xy(np.asarray(cell)) for cell in path[1:]]
    return np.asarray(centres[:-1] + [np.asarray(goal_xy, float)], dtype=np.float64)


def pd_action(pos: np.ndarray, vel: np.ndarray, target: np.ndarray, kp: float,
              kd: float) -> np.ndarray:
    """The PD force toward `target`, before noise: kp * (target - pos) - kd * vel."""
    return kp * (target - pos) - kd * vel


# ---------------------------------------------------------------- controller state
class WaypointController:
    """Follows BFS waypoints to the current goal (the D4RL maze2d WaypointController).

    Only the plan (path cells, waypoints, index) is state; `act` is deterministic given
    the ball's position, velocity and goal, so the noise lives outside it.
    """

    def __init__(self, maze, kp: float, kd: float, waypoint_radius: float):
        self.maze, self.kp, self.kd, self.radius = maze, kp, kd, waypoint_radius
        self.goal_xy: np.ndarray | None = None
        self.cells: list[Cell] = []
        self.waypoints = np.zeros((0, 2))
        self.index = 0

    def cell_of(self, xy: np.ndarray) -> Cell:
        r, c = self.maze.cell_xy_to_rowcol(xy)
        return int(r), int(c)

    def plan(self, pos: np.ndarray, goal_xy: np.ndarray) -> None:
        start = self.cell_of(pos)
        self.goal_xy = np.array(goal_xy, dtype=np.float64)
        self.cells = bfs_path(self.maze.maze_map, start, self.cell_of(goal_xy))
        self.waypoints = path_waypoints(self.maze, self.cells, self.goal_xy)
        self.index = 0

    def needs_plan(self, pos: np.ndarray, goal_xy: np.ndarray) -> bool:
        """A new goal, or the ball left the two cells of its current leg (noise, bumps)."""
        if self.goal_xy is None or not np.array_equal(goal_xy, self.goal_xy):
            return True
        cell = self.cell_of(pos)
        leg = self.cells[self.index: self.index + 2]
        return cell not in leg and is_free(self.maze.maze_map, cell)

    def act(self, pos: np.ndarray, vel: np.ndarray, goal_xy: np.ndarray) -> np.ndarray:
        if self.needs_plan(pos, goal_xy):
            self.plan(pos, goal_xy)
        last = len(self.waypoints) - 1
        if (self.index < last
                and np.linalg.norm(self.waypoints[self.index] - pos) < self.radius):
            self.index += 1
        return pd_action(pos, vel, self.waypoints[self.index], self.kp, self.kd)


# ---------------------------------------------------------------- environment
def make_env(maze: str):
    """The gymnasium-robotics PointMaze env (unwrapped: we reset and time-limit it)."""
    import gymnasium as gym
    import gymnasium_robotics
    gym.register_envs(gymnasium_robotics)
    if maze not in ENV_IDS:
        raise ValueError(f"unknown maze {maze!r}; known: {', '.join(ENV_IDS)}")
    env = gym.make(ENV_IDS[maze], continuing_task=True, reset_target=False,
                   reward_type="sparse")
    return env.unwrapped


def draw_cell(rng: np.random.Generator, cells: list[Cell], avoid: Cell | None) -> Cell:
    """A uniformly drawn free cell other than `avoid`."""
    choices = [c for c in cells if c != avoid]
    return choices[int(rng.integers(len(choices)))]


def set_goal(env, cell: Cell) -> np.ndarray:
    """Move the env's goal to `cell` (+ the env's own position noise); returns it."""
    goal = env.add_xy_position_noise(env.maze.cell_rowcol_to_xy(np.asarray(cell)))
    env.goal = goal
    env.update_target_site_pos()
    return goal


def run_episode(env, controller: WaypointController, rng: np.random.Generator,
                cells: list[Cell], length: int, action_noise: float,
                seed: int | None) -> tuple[dict[str, np.ndarray], int]:
    """One fixed-length episode; returns its rows and the number of goals reached."""
    start = draw_cell(rng, cells, None)
    goal = draw_cell(rng, cells, start)
    obs, _ = env.reset(seed=seed, options={"reset_cell": np.asarray(start),
                                           "goal_cell": np.asarray(goal)})
    controller.goal_xy = None
    rows = {k: [] for k in ("observations", "actions", "rewards", "infos/goal",
                            "infos/qpos", "infos/qvel")}
    reached = 0
    for _ in range(length):
        state = obs["observation"]
        goal_xy = env.goal.copy()
        action = controller.act(state[:2], state[2:], goal_xy)
        action = np.clip(action + action_noise * rng.standard_normal(2), -1.0, 1.0)
        rows["observations"].append(state)
        rows["actions"].append(action)
        rows["infos/goal"].append(goal_xy)
        rows["infos/qpos"].append(env.data.qpos.copy())
        rows["infos/qvel"].append(env.data.qvel.copy())
        obs, reward, _, _, info = env.step(action)
        rows["rewards"].append(reward)
        if info["success"]:
            reached += 1
            set_goal(env, draw_cell(rng, cells, controller.cell_of(obs["achieved_goal"])))
    return {k: np.asarray(v) for k, v in rows.items()}, reached


def stack_episodes(episodes: list[dict[str, np.ndarray]], length: int) -> dict[str, np.ndarray]:
    """The D4RL-layout arrays of fixed-length episodes."""
    out = {k: np.concatenate([e[k] for e in episodes]) for k in episodes[0]}
    n = len(episodes) * length
    for key in ("observations", "actions", "rewards", "infos/goal"):
        out[key] = out[key].astype(np.float32)
    out["terminals"] = np.zeros(n, dtype=bool)
    out["timeouts"] = (np.arange(n) % length) == length - 1
    return out


def success_stats(reached: list[int], length: int) -> dict[str, float]:
    """Goal-reaching statistics for the metadata.

    goal_reaching_rate = goals reached / goals assigned, where every episode is assigned
    one goal at reset plus one more per goal reached (the last stays unfinished unless
    reached at the final step).
    """
    reached_arr = np.asarray(reached)
    total = int(reached_arr.sum())
    return {
        "goals_reached": total,
        "goals_per_episode": float(reached_arr.mean()),
        "episodes_reaching_a_goal": float((reached_arr > 0).mean()),
        "goal_reaching_rate": total / (total + len(reached)),
        "steps_per_goal": (len(reached) * length) / max(total, 1),
    }


def generate(*, episodes: int | None = None, seed: int = 0, progress: bool = True,
             maze: str = "medium", episode_length: int = DEFAULT_EPISODE_LENGTH,
             kp: float = 10.0, kd: float = 1.0, action_noise: float = 0.5,
             waypoint_radius: float = 0.1) -> tuple[dict[str, np.ndarray], dict]:
    """A seeded maze2d-style PointMaze dataset: (arrays in D4RL layout, metadata).

    `episodes` None means DEFAULT_EPISODES (200 x 500 steps = 100k transitions, which
    generates in a few seconds on one CPU core). Procedure: docs/data.md.
    """
    from tqdm.auto import tqdm
    episodes = DEFAULT_EPISODES if episodes is None else int(episodes)
    if episodes < 1 or episode_length < 2:
        raise ValueError("need episodes >= 1 and episode_length >= 2")
    env = make_env(maze)
    rng = np.random.default_rng(seed)
    cells = free_cells(env.maze.maze_map)
    controller = WaypointController(env.maze, kp, kd, waypoint_radius)
    rows, reached = [], []
    t0 = time.perf_counter()
    with tqdm(total=episodes * episode_length, unit="step", disable=not progress,
              desc=f"pointmaze-{maze}") as bar:
        for i in range(episodes):
            ep, n = run_episode(env, controller, rng, cells, episode_length, action_noise,
                                seed if i == 0 else None)
            rows.append(ep)
            reached.append(n)
            bar.update(episode_length)
    seconds = time.perf_counter() - t0
    env.close()
    metadata = {
        "env_id": ENV_IDS[maze],
        "episodes": episodes,
        "episode_length": episode_length,
        "transitions": episodes * episode_length,
        "controller": {"kp": kp, "kd": kd, "action_noise": action_noise,
                       "waypoint_radius": waypoint_radius},
        "success": success_stats(reached, episode_length),
        "generation_seconds": round(seconds, 3),
        "steps_per_second": round(episodes * episode_length / seconds, 1),
    }
    return stack_episodes(rows, episode_length), metadata
