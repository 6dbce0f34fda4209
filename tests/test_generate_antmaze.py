"""AntMaze generator: determinism, D4RL layout, controller sanity (plain MuJoCo, tiny)."""

import numpy as np

from dcsl_jax.data.generate.antmaze import (DEFAULT_GAIT, controller_action, generate,
                                            next_cell_table)
from dcsl_jax.envs.antmaze import AntMaze, maze_walls


def test_deterministic_and_layout(tmp_path):
    a1, m1 = generate(episodes=2, seed=3, progress=False, maze="medium", steps=40, processes=1)
    a2, _ = generate(episodes=2, seed=3, progress=False, maze="medium", steps=40, processes=2)
    for k in a1:
        np.testing.assert_array_equal(a1[k], a2[k])
    assert a1["observations"].shape == (80, 29) and a1["actions"].shape == (80, 8)
    assert a1["timeouts"].sum() == 2 and a1["timeouts"][39] and a1["timeouts"][79]
    assert np.abs(a1["actions"]).max() <= 1.0
    assert a1["infos/qpos"].shape == (80, 15) and a1["infos/goal"].shape == (80, 2)
    assert 0.0 <= m1["goal_reaching_rate"] <= 1.0
    try:
        from dcsl_jax.data.d4rl import read_d4rl, write_d4rl
    except ImportError:
        return
    path = write_d4rl(tmp_path / "am.hdf5", a1, m1)
    back = read_d4rl(path)
    np.testing.assert_array_equal(back["observations"], a1["observations"])
    np.testing.assert_array_equal(back["timeouts"], a1["timeouts"])


def test_controller_reaches_nearby_goal_open_space():
    env = AntMaze("medium", "mujoco", terminate_on_success=False)
    # R cell row: (1,1) -> (1,2) is free; goal 4 m east of the start, no wall in between
    goal = np.array([4.0, 0.0], np.float32)
    s = env.reset_to(np.r_[0.0, 0.0, 0.6, 1, 0, 0, 0, np.zeros(8)], np.zeros(14), goal)
    k = None
    for t in range(300):
        a, k = controller_action(DEFAULT_GAIT, s.data.qpos, s.data.qvel, t, goal, k)
        s = env.step(s, a.astype(np.float32))
        if s.info["success"] > 0:
            break
    assert s.info["success"] > 0, s.data.qpos[:2]


def test_next_cell_table_follows_bfs():
    walls = maze_walls("medium")
    table = next_cell_table(walls)
    cell, goal = (1, 1), (6, 6)
    path = [cell]
    while path[-1] != goal and len(path) < 50:
        path.append(tuple(table[goal][path[-1]]))
    assert path[-1] == goal and all(not walls[c] for c in path)
    assert all(abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1 for a, b in zip(path, path[1:]))
