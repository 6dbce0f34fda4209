"""PointMaze (dcsl_jax.envs.pointmaze): fidelity against gymnasium-robotics, MJX vs plain
MuJoCo, walls, reset distribution. MJX parts are tiny (one jit each, tens of steps)."""

import numpy as np
import pytest

jax = pytest.importorskip("jax")
import jax.numpy as jnp  # noqa: E402

from dcsl_jax.envs import pointmaze as pm  # noqa: E402


@pytest.fixture(scope="module")
def cpu_env():
    return pm.PointMaze("medium", backend="mujoco")


@pytest.fixture(scope="module")
def mjx_env():
    return pm.PointMaze("medium", backend="mjx")


def _gym_env(maze="medium"):
    import gymnasium as gym
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    return gym.make({"medium": "PointMaze_Medium-v3", "large": "PointMaze_Large-v3"}[maze])


@pytest.mark.parametrize("maze", ["medium", "large"])
def test_mujoco_backend_matches_gymnasium_robotics(maze):
    """Same start, goal and actions -> the same 4-dim observation (float32 rounding)."""
    env = pm.PointMaze(maze, backend="mujoco")
    ref = _gym_env(maze)
    obs_d, _ = ref.reset(seed=3)
    goal = obs_d["desired_goal"]
    s = env.reset_to(obs_d["observation"][:2], goal)
    np.testing.assert_allclose(s.obs, obs_d["observation"], atol=1e-6)
    rng = np.random.default_rng(0)
    for _ in range(150):
        a = rng.uniform(-1, 1, 2)
        obs_d, r, term, trunc, info = ref.step(a)
        s = env.step(s, a)
        np.testing.assert_allclose(s.obs, obs_d["observation"], atol=1e-5)
        assert float(s.info["success"]) == float(info["success"]) == float(r)
    assert env.mj_model.ngeom == ref.unwrapped.model.ngeom


def test_mjx_matches_mujoco(cpu_env, mjx_env):
    """MJX (float32) vs plain MuJoCo on the same model and actions: |obs diff| < 1e-3."""
    rng = np.random.default_rng(1)
    start, goal = cpu_env.cells[0] + 0.1, cpu_env.cells[5]
    s_c = cpu_env.reset_to(start, goal)
    s_m = mjx_env.reset_to(jnp.asarray(start), jnp.asarray(goal))
    step = jax.jit(mjx_env.step)
    worst = 0.0
    for _ in range(60):
        a = rng.uniform(-1, 1, 2)
        s_c = cpu_env.step(s_c, a)
        s_m = step(s_m, jnp.asarray(a, jnp.float32))
        worst = max(worst, float(np.abs(np.asarray(s_m.obs) - s_c.obs).max()))
    assert worst < 1e-3, worst


def test_point_cannot_cross_wall(mjx_env):
    """Full force into a wall for 300 steps: the ball (radius 0.1) stays on its side."""
    env = mjx_env
    maze_map = env.maze_map
    # a free cell whose +x neighbour is a wall
    r, c = next((r, c) for r in range(len(maze_map)) for c in range(len(maze_map[0]) - 1)
                if maze_map[r][c] != 1 and maze_map[r][c + 1] == 1)
    x_map_center = len(maze_map[0]) / 2
    y_map_center = len(maze_map) / 2
    cx, cy = (c + 0.5) - x_map_center, y_map_center - (r + 0.5)
    wall_face = cx + 0.5
    s = env.reset_to(jnp.asarray([cx, cy]), jnp.asarray([cx, cy]))

    def body(s, _):
        s = env.step(s, jnp.asarray([1.0, 0.0]))
        return s, s.obs[0]

    _, xs = jax.jit(lambda s: jax.lax.scan(body, s, None, length=300))(s)
    xs = np.asarray(xs)
    assert xs.max() < wall_face - 0.1 + 0.02, (xs.max(), wall_face)
    assert xs[-1] > wall_face - 0.1 - 0.05  # it did reach the wall


def test_reset_distribution(mjx_env):
    """Goals/starts lie within 0.25 of free-cell centres; starts are > 0.5 - 0.25*sqrt2
    from the goal's cell-noise-free rule; success is the 0.45 threshold."""
    keys = jax.random.split(jax.random.PRNGKey(0), 256)
    goal, start = jax.vmap(mjx_env.sample_goal_and_start)(keys)
    cells = mjx_env.cells
    for pts in (np.asarray(goal), np.asarray(start)):
        d = np.abs(pts[:, None, :] - cells[None]).max(-1).min(-1)
        assert d.max() <= 0.25 + 1e-6
    assert np.all(np.linalg.norm(np.asarray(start) - np.asarray(goal), axis=-1) > 0.5 - 0.25 * np.sqrt(2))
    s = mjx_env.reset_to(jnp.asarray([0.0, 0.0]), jnp.asarray([0.44, 0.0]))
    assert float(s.info["success"]) == 1.0
    s = mjx_env.reset_to(jnp.asarray([0.0, 0.0]), jnp.asarray([0.46, 0.0]))
    assert float(s.info["success"]) == 0.0


def test_registry_make():
    from dcsl_jax.envs import make_env

    env = make_env("pointmaze-large", backend="mujoco")
    assert env.observation_size == 4 and env.action_size == 2 and env.maze == "large"
    s = env.reset(jax.random.PRNGKey(0))
    assert s.obs.shape == (4,) and set(s.info) == {"success", "goal"}


def test_mjx_settings_and_solver_cap_exact_in_plain_mujoco():
    """The MJX model culls to the 8 nearest wall boxes and caps the solver; plain MuJoCo
    with that cap steps exactly like the model's own settings (and a smaller cap does not)."""
    import mujoco
    from mujoco import mjx

    m = pm.PointMaze("large", backend="mjx").mj_model
    assert m.numeric("max_geom_pairs").data[0] == pm.MJX_MAX_GEOM_PAIRS
    assert (m.opt.iterations, m.opt.ls_iterations) == pm.MJX_SOLVER
    assert mjx.make_data(mjx.put_model(m)).ncon == 1 + pm.MJX_MAX_GEOM_PAIRS  # floor + 8
    ref = pm.PointMaze("large", backend="mujoco")
    assert ref.mj_model.nnumeric == 0 and ref.mj_model.opt.iterations == 20  # gymnasium's
    xml = pm.maze_xml("large")[0]

    def capped(it, ls):
        mc = mujoco.MjModel.from_xml_string(xml)
        mc.opt.iterations, mc.opt.ls_iterations = it, ls
        return mc, mujoco.MjData(mc)

    m0, d0 = ref.mj_model, mujoco.MjData(ref.mj_model)
    runs = {c: capped(*c) for c in (pm.MJX_SOLVER, (2, 4))}
    err = dict.fromkeys(runs, 0.0)
    rng = np.random.default_rng(0)
    for ep in range(4):
        mujoco.mj_resetData(m0, d0)
        d0.qpos[:2] = ref.cells[rng.integers(len(ref.cells))]
        for _ in range(500):
            a = rng.uniform(-1, 1, 2)
            d0.qvel[:] = np.clip(d0.qvel, -5, 5)
            d0.ctrl[:] = a
            for mc, dc in runs.values():
                dc.qpos[:], dc.qvel[:], dc.ctrl[:] = d0.qpos, d0.qvel, a
                dc.qacc_warmstart[:] = d0.qacc_warmstart
                mujoco.mj_step(mc, dc)
            mujoco.mj_step(m0, d0)
            for c, (mc, dc) in runs.items():
                err[c] = max(err[c], float(np.abs(dc.qvel - d0.qvel).max()))
    assert err[pm.MJX_SOLVER] < 1e-12 and err[(2, 4)] > 1e-3
