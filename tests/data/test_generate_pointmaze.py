"""Generator registry (lazy, cached, atomic) and the maze2d-style PointMaze generator."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from dcsl_jax.data import generate as gen
from dcsl_jax.data.generate import pointmaze as pm
from dcsl_jax.data.loader import load_arrays

TINY = dict(episodes=2, episode_length=60)

# 0 = free, 1 = wall; the only way from (1,1) to (1,3) goes down and around.
U_MAP = [[1, 1, 1, 1, 1],
         [1, 0, 1, 0, 1],
         [1, 0, 1, "g", 1],
         [1, 0, 0, 0, 1],
         [1, 1, 1, 1, 1]]


# ------------------------------------------------------------------ registry
def test_importing_registry_imports_no_simulator():
    code = ("import sys, dcsl_jax.data.generate as g; assert g.GENERATORS; "
            "print([m for m in ('gymnasium', 'gymnasium_robotics', 'mujoco', 'metaworld') "
            "if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=os.path.dirname(os.path.dirname(os.path.dirname(__file__))))
    assert out.stdout.strip() == "[]"


def test_registry_names_and_unknown_name():
    for name in ("pointmaze-medium", "pointmaze-large", "antmaze-medium", "antmaze-large",
                 "pickplace-me", "pickplace-mr", "pickplace-rp", "peginsert-me",
                 "peginsert-mr", "peginsert-rp"):
        assert name in gen.GENERATORS
    assert gen.GENERATORS["peginsert-mr"][2] == {"task": "peg-insert-side-v3", "quality": "mr"}
    with pytest.raises(ValueError, match="unknown dataset generator 'pointmaze-huge'.*"
                                         "pointmaze-large, pointmaze-medium"):
        gen.ensure_dataset("pointmaze-huge")


def test_every_generator_module_exposes_the_version_the_registry_records():
    # generic_metadata reads module.VERSION; antmaze once named it GENERATOR_VERSION -> None
    for name in gen.GENERATORS:
        function, kwargs, module = gen.load_generator(name)  # imports, runs nothing
        assert isinstance(getattr(module, "VERSION", None), int), module.__name__
        meta = gen.generic_metadata(name, module, seed=0, episodes=1, kwargs=kwargs)
        assert meta["generator_version"] == module.VERSION


def test_default_data_dir_and_filename(monkeypatch, tmp_path):
    monkeypatch.setenv("DCSL_DATA", str(tmp_path))
    assert gen.default_data_dir() == tmp_path
    monkeypatch.delenv("DCSL_DATA")
    assert gen.default_data_dir().parts[-3:] == (".cache", "dcsl_jax", "data")
    assert gen.dataset_filename("pointmaze-medium", None, 0) == "pointmaze-medium-s0.hdf5"
    assert gen.dataset_filename("pointmaze-large", 50, 3) == "pointmaze-large-n50-s3.hdf5"


# ------------------------------------------------------------------ BFS / controller
def _assert_valid_path(maze_map, path, start, goal):
    assert path[0] == start and path[-1] == goal
    assert all(pm.is_free(maze_map, c) for c in path)
    steps = [abs(a[0] - b[0]) + abs(a[1] - b[1]) for a, b in zip(path, path[1:])]
    assert all(s == 1 for s in steps)
    assert len(set(path)) == len(path)


def test_bfs_small_map_takes_the_only_way_round():
    path = pm.bfs_path(U_MAP, (1, 1), (1, 3))
    assert path == [(1, 1), (2, 1), (3, 1), (3, 2), (3, 3), (2, 3), (1, 3)]
    assert pm.bfs_path(U_MAP, (3, 2), (3, 2)) == [(3, 2)]
    with pytest.raises(ValueError, match="wall"):
        pm.bfs_path(U_MAP, (1, 1), (1, 2))
    walled = [row[:] for row in U_MAP]
    walled[3][2] = 1
    with pytest.raises(ValueError, match="not reachable"):
        pm.bfs_path(walled, (1, 1), (1, 3))


def _bfs_distances(maze_map, start):
    """Independent shortest distances by value iteration, to check BFS is shortest."""
    cells = pm.free_cells(maze_map)
    dist = {c: (0 if c == start else 10 ** 6) for c in cells}
    for _ in range(len(cells)):
        for (r, c) in cells:
            for n in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)):
                if n in dist:
                    dist[(r, c)] = min(dist[(r, c)], dist[n] + 1)
    return dist


@pytest.mark.parametrize("maze", ["medium", "large"])
def test_bfs_on_real_maze_maps(maze):
    from gymnasium_robotics.envs.maze import maps
    maze_map = {"medium": maps.MEDIUM_MAZE, "large": maps.LARGE_MAZE}[maze]
    cells = pm.free_cells(maze_map)
    starts = cells[:: max(1, len(cells) // 5)]
    for start in starts:
        dist = _bfs_distances(maze_map, start)
        for goal in cells:
            path = pm.bfs_path(maze_map, start, goal)
            _assert_valid_path(maze_map, path, start, goal)
            assert len(path) - 1 == dist[goal]


def test_waypoints_end_at_goal_and_pd_sign():
    class Grid:      # cell (r, c) -> xy = (c, -r), enough for path_waypoints
        @staticmethod
        def cell_rowcol_to_xy(rc):
            return np.array([rc[1], -rc[0]], float)

    path = pm.bfs_path(U_MAP, (1, 1), (1, 3))
    wps = pm.path_waypoints(Grid, path, np.array([3.1, -0.9]))
    assert wps.shape == (len(path) - 1, 2)
    np.testing.assert_allclose(wps[0], [1, -2])
    np.testing.assert_allclose(wps[-1], [3.1, -0.9])
    a = pm.pd_action(np.zeros(2), np.array([0.5, 0.0]), np.array([1.0, 0.0]), 10.0, 1.0)
    np.testing.assert_allclose(a, [9.5, 0.0])


# ------------------------------------------------------------------ generator
@pytest.fixture(scope="module")
def tiny_run():
    return pm.generate(seed=7, progress=False, **TINY)


def test_generator_arrays_layout(tiny_run):
    arrays, meta = tiny_run
    n = TINY["episodes"] * TINY["episode_length"]
    assert arrays["observations"].shape == (n, 4) and arrays["actions"].shape == (n, 2)
    assert arrays["infos/goal"].shape == (n, 2) and arrays["infos/qpos"].shape == (n, 2)
    assert np.abs(arrays["actions"]).max() <= 1.0
    np.testing.assert_array_equal(np.flatnonzero(arrays["timeouts"]), [59, 119])
    assert not arrays["terminals"].any()
    # observation = qpos xy + qvel of the same state
    np.testing.assert_allclose(arrays["observations"][:, :2], arrays["infos/qpos"], atol=1e-6)
    np.testing.assert_allclose(arrays["observations"][:, 2:], arrays["infos/qvel"], atol=1e-6)
    # the env's sparse reward: 1 exactly where the ball is within 0.45 of the goal after the step
    assert set(np.unique(arrays["rewards"])) <= {0.0, 1.0}
    assert meta["success"]["goals_reached"] >= 0 and meta["env_id"] == "PointMaze_Medium-v3"
    assert 0.0 <= meta["success"]["goal_reaching_rate"] <= 1.0


def test_generator_is_deterministic(tiny_run):
    again, _ = pm.generate(seed=7, progress=False, **TINY)
    for key, value in tiny_run[0].items():
        np.testing.assert_array_equal(again[key], value, err_msg=key)
    other, _ = pm.generate(seed=8, progress=False, **TINY)
    assert not np.array_equal(other["observations"], tiny_run[0]["observations"])


def test_controller_reaches_goals():
    """Long enough to reach goals: the waypoint controller actually works."""
    arrays, meta = pm.generate(seed=0, progress=False, episodes=1, episode_length=400)
    assert meta["success"]["goals_reached"] >= 1
    assert arrays["rewards"].sum() >= 1
    goal_changes = np.any(np.diff(arrays["infos/goal"], axis=0) != 0, axis=1).sum()
    assert goal_changes == meta["success"]["goals_reached"]


def test_ensure_dataset_generates_caches_and_reads_back(tmp_path, monkeypatch):
    monkeypatch.setitem(gen.GENERATORS, "pointmaze-tiny",
                        ("dcsl_jax.data.generate.pointmaze", "generate",
                         {"maze": "medium", "episode_length": 30}))
    path = gen.ensure_dataset("pointmaze-tiny", tmp_path, episodes=2, seed=1, progress=False)
    assert path == tmp_path / "pointmaze-tiny-n2-s1.hdf5"
    arrays = load_arrays(path, obs_dim=4, action_dim=2)
    assert arrays["observations"].shape == (60, 4) and arrays["goals"].shape == (60, 2)
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["generator"] == "pointmaze-tiny" and meta["seed"] == 1
    assert meta["generator_version"] == pm.VERSION and "created" in meta
    assert meta["parameters"] == {"episodes": 2, "maze": "medium", "episode_length": 30}
    assert "goal_reaching_rate" in meta["success"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name, path.with_suffix(".json").name]

    def fail(*a, **k):
        raise AssertionError("cached dataset regenerated")
    monkeypatch.setattr(gen, "generate", fail)
    assert gen.ensure_dataset("pointmaze-tiny", tmp_path, episodes=2, seed=1) == path


def test_interrupted_generation_leaves_no_file(tmp_path, monkeypatch):
    def interrupted(**kwargs):
        raise KeyboardInterrupt
    monkeypatch.setattr(pm, "generate", interrupted)
    with pytest.raises(KeyboardInterrupt):
        gen.ensure_dataset("pointmaze-medium", tmp_path, episodes=1, progress=False)
    assert list(tmp_path.iterdir()) == []


def test_generator_backend_names_its_own_cache_file():
    assert gen.dataset_filename("antmaze-large", None, 0, "mjx") == "antmaze-large-mjx-s0.hdf5"
    assert gen.dataset_filename("antmaze-large", 20, 1, "mjx") == "antmaze-large-n20-mjx-s1.hdf5"
    # the default simulator (plain MuJoCo) keeps the users' existing cache names
    assert gen.dataset_filename("antmaze-large", 20, 1, "mujoco") == "antmaze-large-n20-s1.hdf5"
    assert gen.normalize_backend("pointmaze-medium", "mujoco") is None
    assert gen.normalize_backend("antmaze-large", "mjx") == "mjx"


def test_generator_without_mjx_backend_is_refused_before_any_work(tmp_path, monkeypatch):
    def must_not_run(**kwargs):
        raise AssertionError("generator ran")
    monkeypatch.setattr(pm, "generate", must_not_run)
    with pytest.raises(ValueError, match="has no 'mjx' backend.*antmaze-large"):
        gen.ensure_dataset("pointmaze-medium", tmp_path, episodes=1, backend="mjx")
    with pytest.raises(ValueError, match="backend must be one of"):
        gen.ensure_dataset("antmaze-large", tmp_path, episodes=1, backend="warp")
    assert list(tmp_path.iterdir()) == []


def test_backend_reaches_the_generator_and_its_metadata(tmp_path, monkeypatch):
    from dcsl_jax.data.generate import antmaze as am
    seen = {}

    def fake(*, episodes, seed, progress, maze, backend="mujoco"):
        seen.update(maze=maze, backend=backend)
        arrays, meta = pm.generate(episodes=1, seed=seed, progress=False, episode_length=20)
        return arrays, meta
    monkeypatch.setattr(am, "generate", fake)
    path = gen.ensure_dataset("antmaze-medium", tmp_path, episodes=1, backend="mjx", progress=False)
    assert path.name == "antmaze-medium-n1-mjx-s0.hdf5" and seen == {"maze": "medium", "backend": "mjx"}
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["parameters"] == {"episodes": 1, "maze": "medium", "backend": "mjx"}
