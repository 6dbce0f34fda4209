"""AntMaze generator: determinism, D4RL layout, controller sanity (plain MuJoCo, tiny)."""

import numpy as np
import pytest

from dcsl_jax.data.generate import antmaze_controller as ctrl
from dcsl_jax.data.generate.antmaze import generate
from dcsl_jax.data.generate.antmaze_controller import (DEFAULT_GAIT, controller_action,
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


def test_fast_loop_matches_env_step():
    """run_episode steps mujoco directly; the stored data must be what env.step produces."""
    from dcsl_jax.data.generate import antmaze as gen

    env = AntMaze("medium", "mujoco", terminate_on_success=False)
    table = next_cell_table(maze_walls("medium"))
    r = gen.run_episode(env, table, 0, 1, steps=60)
    rng = gen._episode_rng(0, 1)
    start, goal, _ = gen.sample_task("medium", rng)
    ctrl.sample_gait(rng)
    qpos = env.init_qpos + rng.uniform(-0.1, 0.1, 15).astype(np.float32)
    qpos[:2] = start
    qvel = (0.1 * rng.standard_normal(14)).astype(np.float32)
    s = env.reset_to(qpos, qvel, goal)
    for t in range(60):
        np.testing.assert_array_equal(s.obs, r["observations"][t])
        s = env.step(s, r["actions"][t])
        assert s.reward == r["rewards"][t]


def test_controller_regression_two_cells_with_corner():
    """Bad-regression guard: with 0.2 action noise the ant follows the BFS path around a
    corner in the medium maze, (1,1) -> (2,1) -> (2,2), i.e. 4 m south then 4 m east
    (world: +y then +x), and reaches the goal within 250 steps (it takes ~100)."""
    env = AntMaze("medium", "mujoco", terminate_on_success=False)
    table = next_cell_table(maze_walls("medium"))
    goal = np.array([4.0, 4.0], np.float32)
    points = ctrl.path_points("medium", table, goal, np.zeros(2, np.float32))
    rng = np.random.default_rng(0)
    s = env.reset_to(np.r_[0.0, 0.0, 0.75, 1, 0, 0, 0, np.zeros(8)], np.zeros(14), goal)
    k = None
    for t in range(250):
        target = ctrl.waypoint("medium", points, s.data.qpos[:2])
        a, k = controller_action(DEFAULT_GAIT, s.data.qpos, s.data.qvel, t, target, k)
        a = np.clip(a + 0.2 * rng.standard_normal(8), -1, 1).astype(np.float32)
        s = env.step(s, a)
        if s.info["success"] > 0:
            break
    assert s.info["success"] > 0, (t, s.data.qpos[:2])


def test_controller_and_waypoint_run_in_jnp():
    import jax.numpy as jnp

    table = next_cell_table(maze_walls("medium"))
    goal = np.array([4.0, 4.0], np.float32)
    off = np.zeros(2, np.float32)
    qpos = np.r_[0.3, 0.2, 0.75, 1, 0, 0, 0, np.zeros(8)].astype(np.float32)
    qvel = np.zeros(14, np.float32)
    for xp in (np, jnp):
        pts = ctrl.path_points("medium", table, xp.asarray(goal), xp.asarray(off), xp)
        tgt = ctrl.waypoint("medium", pts, xp.asarray(qpos[:2]), xp)
        a, k = controller_action(DEFAULT_GAIT, xp.asarray(qpos), xp.asarray(qvel), 3, tgt, 0, xp)
        if xp is np:
            ref = (np.asarray(tgt), np.asarray(a))
        else:
            np.testing.assert_allclose(np.asarray(tgt), ref[0], atol=1e-5)
            np.testing.assert_allclose(np.asarray(a), ref[1], atol=1e-4)


@pytest.mark.slow
def test_mjx_generator_tracks_the_plain_mujoco_generator():
    """backend="mjx" (vmapped episodes, padded last batch, 7-step time chunks with a
    padded last one) draws the same episodes and runs the same controller: same layout
    and goals, and over 30 steps the trajectories stay within float32 tolerance of the
    plain-MuJoCo generator's (measured 1.5e-5), so the state and the controller's clock
    carry across chunks."""
    kw = dict(episodes=3, seed=3, progress=False, maze="medium", steps=30)
    a, meta = generate(**kw, backend="mjx", batch=2, chunk=7)
    c, _ = generate(**kw, processes=1)
    assert meta["backend"] == "mjx" and meta["all_finite"]
    for k in c:
        assert a[k].shape == c[k].shape and a[k].dtype == c[k].dtype, k
    np.testing.assert_array_equal(a["infos/goal"], c["infos/goal"])
    np.testing.assert_array_equal(a["timeouts"], c["timeouts"])
    np.testing.assert_allclose(a["observations"], c["observations"], atol=1e-3)
    np.testing.assert_allclose(a["actions"], c["actions"], atol=1e-3)
    with pytest.raises(ValueError, match="backend"):
        generate(**kw, backend="gpu")
