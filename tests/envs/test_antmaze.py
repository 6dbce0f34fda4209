"""AntMaze fidelity tests (CPU, tiny MJX horizons; the long rollouts use plain MuJoCo)."""

import jax
import mujoco
import numpy as np
import pytest

from dcsl_jax.envs import make_env
from dcsl_jax.envs.antmaze import (AntMaze, cell_to_xy, goal_cell, maze_walls,
                                   proxy_poses, xy_to_cell)


def test_d4rl_constants():
    env = AntMaze("large", "mujoco")
    m = env.mj_model
    assert m.opt.timestep == pytest.approx(0.02) and env.frame_skip == 5
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert m.nq == 15 and m.nv == 14 and m.nu == 8 and env.observation_size == 29
    np.testing.assert_allclose(m.actuator_ctrlrange, [[-30, 30]] * 8)
    np.testing.assert_allclose(m.actuator_gear[:, 0], 1)
    assert m.nnumeric == 0  # no init_qpos numeric: MJX reads max_contact_points by id (trap)
    mx = AntMaze("large", "mjx").mj_model  # the MJX model's only numeric: its contact slots
    assert mx.nnumeric == 1 and mx.numeric("max_contact_points").data[0] == 16
    torso = m.geom("torso_geom")
    assert torso.size[0] == pytest.approx(0.25)
    np.testing.assert_allclose(torso.solref, [0.02, 1]); np.testing.assert_allclose(torso.solimp[:3], [.8, .8, .01])
    assert torso.margin[0] == pytest.approx(0.01) and torso.condim[0] == 3
    # R cell at the origin, walls 4 m cells, 2 m high (maze_height 0.5 * scaling 4)
    assert tuple(cell_to_xy("large", np.array([1, 1]))) == (0.0, 0.0)
    np.testing.assert_allclose(m.geom("block_0_0").size, [2, 2, 1])
    assert goal_cell("medium") == (6, 6) and goal_cell("large") == (7, 9)


def test_goal_noise_and_registry():
    env = make_env("antmaze-medium", backend="mujoco")
    base = cell_to_xy("medium", np.array(goal_cell("medium")))
    goals = np.stack([env.reset(jax.random.PRNGKey(i)).info["goal"] for i in range(20)])
    assert np.all(goals >= base) and np.all(goals <= base + 1.5) and goals.std(0).min() > 0.1


def test_proxy_walls_match_full_walls_plain_mujoco():
    """Proxy boxes reproduce D4RL's static walls: identical trajectory while driving into a wall."""
    acts = np.tile(np.array([1, 0, -1, 0, 1, 0, -1, 0], np.float32), (150, 1))
    acts += np.random.default_rng(0).normal(0, 0.3, acts.shape).astype(np.float32)
    out = {}
    for walls in ("full", "quadrant", "neighbors"):
        env = AntMaze("medium", "mujoco", walls=walls)
        s = env.reset_to(np.r_[0.0, -1.2, 0.6, 1, 0, 0, 0, np.zeros(8)], np.zeros(14),
                         np.zeros(2))
        obs = []
        for a in acts:
            s = env.step(s, a); obs.append(s.obs)
        out[walls] = np.array(obs)
    np.testing.assert_allclose(out["quadrant"], out["full"], atol=1e-4)
    np.testing.assert_allclose(out["neighbors"], out["full"], atol=1e-4)


def _drive_into_wall(env, steps, step_fn=None):
    """Push the ant toward the wall south of the R cell (wall face at y = -2)."""
    from dcsl_jax.data.generate.antmaze_controller import DEFAULT_GAIT, controller_action
    step_fn = step_fn or env.step
    s = env.reset_to(np.r_[0.0, -0.5, 0.6, 1, 0, 0, 0, np.zeros(8)], np.zeros(14), np.zeros(2))
    ymin, k = 0.0, None
    for t in range(steps):
        q, v = np.asarray(s.data.qpos), np.asarray(s.data.qvel)
        a, k = controller_action(DEFAULT_GAIT, q, v, t, np.array([0.0, -10.0]), k)
        s = step_fn(s, a.astype(np.float32))
        ymin = min(ymin, float(s.data.qpos[1]))
    return ymin


@pytest.mark.parametrize("walls", ["quadrant", "halfspace"])
def test_wall_not_crossed_plain_mujoco(walls):
    env = AntMaze("medium", "mujoco", walls=walls)
    ymin = _drive_into_wall(env, 300)
    assert -2.0 + 0.25 - 0.05 < ymin < -1.0  # reached the wall, torso stays 0.25 m off it


def test_halfspace_poses_cover_every_neighbour_case():
    """All 8 wall patterns of (X, Y, D) around a quadrant: planes where the wall within
    reach is straight, one box for a lone convex corner (module docstring)."""
    from dcsl_jax.envs.antmaze import PARK_Z, _halfspace_poses
    walls = maze_walls("large")
    seen = set()
    for r, c in zip(*np.nonzero(~walls)):
        for sx in (-1, 1):
            for sy in (-1, 1):
                xy = cell_to_xy("large", np.array([r, c])) + 0.5 * np.array([sx, sy])
                wx, wy, wd = walls[r, c + sx], walls[r + sy, c], walls[r + sy, c + sx]
                seen.add((wx, wy, wd))
                pos, quat = _halfspace_poses("large", xy, np)
                jpos, jquat = _halfspace_poses("large", jax.numpy.asarray(xy), jax.numpy)
                np.testing.assert_allclose(np.asarray(jpos), pos, atol=1e-6)
                np.testing.assert_allclose(np.asarray(jquat), quat, atol=1e-6)
                parked = pos[:, 2] == PARK_Z
                assert parked[0] == (not (wx and (wy or wd)))
                assert parked[1] == (not (wy and (wx or wd)))
                assert parked[2] == (int(wx) + int(wy) + int(wd) != 1)
                for k, (axis, sign) in enumerate(((0, sx), (1, sy))):
                    if not parked[k]:  # plane on the shared face, normal toward the ant
                        normal = np.zeros(3)
                        mujoco.mju_rotVecQuat(normal, np.array([0.0, 0, 1]), quat[k].astype(float))
                        expect = np.zeros(3); expect[axis] = -sign
                        np.testing.assert_allclose(normal, expect, atol=1e-6)
                        assert pos[k, axis] == pytest.approx(xy[axis] - 0.5 * sign + 2 * sign)
                if not parked[2]:
                    assert walls[tuple(xy_to_cell("large", pos[2, :2]))]
    assert len(seen) >= 6  # the large maze has most patterns


def test_open_floor_has_no_walls():
    """walls="none" (the benchmarks' wall-free reference): the same drive crosses the face."""
    env = AntMaze("medium", "mujoco", walls="none")
    assert env.n_proxy == 0 and _drive_into_wall(env, 300) < -2.5


def _one_step_qvel_errors(iterations, ls_iterations, steps=400):
    """Max |dqvel| after one env step with a capped solver, from each state of a rollout
    with D4RL's solver settings (plain MuJoCo, random actions, large maze)."""
    ref = AntMaze("large", "mujoco")
    cap = AntMaze("large", "mujoco", solver_iterations=iterations, ls_iterations=ls_iterations)
    s = ref.reset(jax.random.PRNGKey(3))
    rng = np.random.default_rng(3)
    errs = []
    for _ in range(steps):
        a = rng.uniform(-1, 1, 8).astype(np.float32)
        nxt, capped = ref.step(s, a), cap.step(s, a)
        errs.append(np.abs(capped.data.qvel - nxt.data.qvel).max())
        s = nxt
    return np.array(errs)


def test_mjx_solver_cap_is_exact_in_plain_mujoco():
    """The MJX backend's cap (MJX_SOLVER = 6 Newton / 10 line-search iterations) changes
    nothing on this model in double precision, while a smaller cap does (so the check is
    sensitive): the evidence behind the cap's docstring."""
    from dcsl_jax.envs.antmaze import MJX_SOLVER
    assert AntMaze("large", "mjx").mj_model.opt.iterations == MJX_SOLVER[0]
    assert AntMaze("large", "mujoco").mj_model.opt.iterations == 100  # D4RL's default
    assert _one_step_qvel_errors(*MJX_SOLVER).max() < 1e-12
    assert _one_step_qvel_errors(2, 4).max() > 1e-3


def test_long_random_rollout_physical_plain_mujoco():
    env = AntMaze("large", "mujoco")
    s = env.reset(jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    z = []
    for _ in range(1000):
        s = env.step(s, rng.uniform(-1, 1, 8).astype(np.float32))
        z.append(s.data.qpos[2])
    z = np.array(z)
    assert np.isfinite(s.obs).all() and z.min() > 0.2 and z.max() < 1.5


@pytest.mark.slow
def test_long_random_rollout_physical_mjx():
    """float32 MJX with the solver cap, 2 envs x 1000 random-action steps (an episode) in
    one scan: no NaN, the torso never sinks through the floor (a probe with pair-only
    contacts fell below it by step 50) nor flies off."""
    env = AntMaze("large", "mjx")
    batch = 2

    def rollout(key):
        s = jax.vmap(env.reset)(jax.random.split(key, batch))

        def body(s, k):
            a = jax.random.uniform(k, (batch, 8), minval=-1.0, maxval=1.0)
            s = jax.vmap(env.step)(s, a)
            return s, s.data.qpos[:, 2]

        s, z = jax.lax.scan(body, s, jax.random.split(jax.random.fold_in(key, 1), 1000))
        return s.obs, z

    obs, z = jax.jit(rollout)(jax.random.PRNGKey(0))
    z = np.asarray(z)
    assert np.isfinite(np.asarray(obs)).all() and np.isfinite(z).all()
    assert z.min() > 0.2 and z.max() < 1.5


@pytest.mark.slow
def test_mjx_matches_mujoco_short_horizon():
    """Same model, same actions. Tolerance recorded in docs/envs_antmaze.md: exact to
    ~1e-6 until the first ground contact; after it MJX's contact solve differs (measured
    even with float64), so we bound qpos by 0.1 over 8 steps and require both to stay
    physical over 25 MJX steps (torso above the floor, finite)."""
    cpu, gpu = AntMaze("medium", "mujoco"), AntMaze("medium", "mjx")
    step = jax.jit(gpu.step)
    acts = np.random.default_rng(1).uniform(-1, 1, (25, 8)).astype(np.float32)
    sc, sm = cpu.reset(jax.random.PRNGKey(0)), jax.jit(gpu.reset)(jax.random.PRNGKey(0))
    np.testing.assert_allclose(np.asarray(sm.obs), sc.obs, atol=1e-5)
    sc, sm = cpu.step(sc, acts[0]), step(sm, acts[0])
    np.testing.assert_allclose(np.asarray(sm.obs), sc.obs, atol=1e-4)  # before contact
    for t, a in enumerate(acts[1:]):
        sc, sm = cpu.step(sc, a), step(sm, a)
        if t < 7:
            assert np.abs(np.asarray(sm.data.qpos) - sc.data.qpos).max() < 0.1
        assert np.isfinite(np.asarray(sm.obs)).all() and float(sm.data.qpos[2]) > 0.2


def test_proxy_positions_pure_and_exact_neighbourhood():
    walls = maze_walls("large")
    for xy in [np.array([0.3, -0.4]), np.array([9.1, 3.7]), np.array([20.0, 12.2])]:
        pos = proxy_poses("large", "quadrant", xy)[0]
        pos_j = np.asarray(proxy_poses("large", "quadrant", jax.numpy.asarray(xy), jax.numpy)[0])
        np.testing.assert_allclose(pos, pos_j)
        for p in pos:
            if p[2] > 0:
                assert walls[tuple(xy_to_cell("large", p[:2]))]
                assert np.abs(p[:2] - xy).max() < 6.0
