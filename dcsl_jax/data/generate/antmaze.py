"""antmaze-{medium,large}-diverse-like offline data, generated with our own controller.

D4RL's procedure (random free start cell, goals from the training maps' G cells with v2 noise,
BFS waypoints, N(0, 0.2^2) action noise, 1000-step episodes that do not end at the goal) with a
steerable CPG trot (:func:`controller_action`) following the BFS path by pure pursuit
(:func:`waypoint`) instead of D4RL's trained SAC policy. Episodes are seeded by ``(seed,
episode)``: identical for any number of worker processes (plain MuJoCo, the reference) and
batched in MJX with ``backend="mjx"`` (same draws, float32 physics). Procedure, tuning and
measurements: docs/envs_antmaze.md, "Generator".
"""

from __future__ import annotations

import functools
import math
import time

import numpy as np

from dcsl_jax.data.generate.antmaze_controller import (controller_action, next_cell_table,
                                                       path_points, sample_gait, waypoint)
from dcsl_jax.data.generate.pool import run_episodes, worker_count
from dcsl_jax.envs import antmaze as am
from dcsl_jax.envs.antmaze import AntMaze, maze_walls
from dcsl_jax.tasks import ENVS

VERSION = 2  # recorded as generator_version by the registry (data/generate/__init__.py)
ACTION_NOISE = 0.2


# ----------------------------------------------------------------------------- episodes
def _episode_rng(seed: int, episode: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), int(episode), 0xA17])


def sample_task(maze: str, rng: np.random.Generator, goal_cells: str = "d4rl"):
    """Random start xy (free cell + U(0,1)), goal xy (G cell + v2 noise), waypoint offset."""

    walls = am.maze_walls(maze)
    free = np.argwhere(~walls)
    start_cell = free[rng.integers(len(free))]
    start = am.cell_to_xy(maze, start_cell) + rng.uniform(0, 0.5, 2) * 0.5 * am.MAZE_SIZE_SCALING
    cells = (np.array(am.DATASET_GOAL_CELLS[maze]) if goal_cells == "d4rl" else free)
    gcell = cells[rng.integers(len(cells))]
    goal = (am.cell_to_xy(maze, gcell) + rng.uniform(0, am.MAZE_SIZE_SCALING * 0.25, 2)
            + rng.uniform(0, 0.5, 2) * 0.25 * am.MAZE_SIZE_SCALING)
    goal = np.maximum(goal, 0) if goal_cells == "d4rl" else goal
    # D4RL's max(., 0) keeps goals in the positive quadrant; every G cell is there anyway.
    wp_offset = rng.uniform(-0.5, 0.5, 2)
    return start.astype(np.float32), goal.astype(np.float32), wp_offset.astype(np.float32)


def episode_plan(env, seed: int, episode: int, steps: int, goal_cells: str) -> dict:
    """Every random draw of one episode, in the order both backends consume them: start,
    goal, path offset, gait, initial joint noise, per-step action noise [steps, 8]."""
    rng = _episode_rng(seed, episode)
    start, goal, wp_offset = sample_task(env.maze, rng, goal_cells)
    gait = sample_gait(rng)
    qpos = env.init_qpos + rng.uniform(-0.1, 0.1, 15).astype(np.float32)
    qpos[:2] = start
    qvel = (0.1 * rng.standard_normal(14)).astype(np.float32)
    return dict(qpos=qpos, qvel=qvel, goal=goal, wp_offset=wp_offset, gait=gait,
                noise=rng.standard_normal((steps, 8)))


def env_episode_length(maze: str) -> int:
    """D4RL's time limit of antmaze-``maze``: the task table's episode length (1000)."""
    return ENVS[f"antmaze-{maze}"].episode_length


def run_episode(env, table, seed: int, episode: int, steps: int | None = None,
                noise: float = ACTION_NOISE, goal_cells: str = "d4rl") -> dict:
    """One plain-MuJoCo episode; returns per-step arrays and whether the goal was reached.

    Speed: ``env.step`` costs ~2/3 of an env step in Python (snapshots of MjData, proxy
    box maths) on top of ``mj_step``. We reset through ``env.reset_to`` and then step
    ``mujoco`` directly on our own ``MjData`` with exactly what ``env.step`` does (ctrl =
    30 * clip(a) in float32, the proxy walls' mocap positions -- a function of the torso's
    cell and quadrant, cached -- and ``mj_step(nstep=frame_skip)``), so the stored arrays
    are bit-identical to an ``env.step`` loop (tests/test_generate_antmaze.py checks it).
    """
    import mujoco


    steps = env_episode_length(env.maze) if steps is None else int(steps)
    plan = episode_plan(env, seed, episode, steps, goal_cells)
    gait, wp_offset, noise_all = plan["gait"], plan["wp_offset"], plan["noise"]
    state = env.reset_to(plan["qpos"], plan["qvel"], plan["goal"])
    goal = np.asarray(state.info["goal"], np.float32)
    m = env.mj_model
    d = mujoco.MjData(m)
    d.time = float(state.data.time)
    for k in ("qpos", "qvel", "act", "ctrl", "mocap_pos", "mocap_quat", "qacc_warmstart"):
        getattr(d, k)[...] = np.asarray(getattr(state.data, k))
    obs = np.empty((steps, 29), np.float32); act = np.empty((steps, 8), np.float32)
    rew = np.empty(steps, np.float32)
    mocap_cache: dict = {}
    points = path_points(env.maze, table, goal, wp_offset)
    first_success = -1
    k = None
    scale = np.float32(am.ACTION_SCALE)
    qpos_v, qvel_v = d.qpos, d.qvel
    for t in range(steps):
        obs[t, :15] = qpos_v
        obs[t, 15:] = qvel_v
        xy = qpos_v[:2].copy()
        target = waypoint(env.maze, points, xy)
        a, k = controller_action(gait, qpos_v, qvel_v, t, target, k)
        a = np.clip(a + noise * noise_all[t], -1.0, 1.0).astype(np.float32)
        act[t] = a
        if env.n_proxy:
            key = _mocap_key(env.maze, xy)
            poses = mocap_cache.get(key)
            if poses is None:
                poses = mocap_cache[key] = am.proxy_poses(env.maze, env.walls, xy)
            d.mocap_pos[...], d.mocap_quat[...] = poses
        d.ctrl[:] = np.clip(a, -1.0, 1.0) * scale
        mujoco.mj_step(m, d, nstep=env.frame_skip)
        dist = math.sqrt((qpos_v[0] - goal[0]) ** 2 + (qpos_v[1] - goal[1]) ** 2)
        rew[t] = 1.0 if dist <= am.GOAL_RADIUS else 0.0
        if first_success < 0 and rew[t] > 0:
            first_success = t
    return dict(observations=obs, actions=act, rewards=rew, qpos=obs[:, :15], qvel=obs[:, 15:],
                goal=np.broadcast_to(goal, (steps, 2)).astype(np.float32),
                success=first_success >= 0, first_success=first_success,
                finite=bool(np.isfinite(obs).all()))


def _mocap_key(maze: str, xy) -> tuple:
    """What :func:`~dcsl_jax.envs.antmaze.proxy_poses` depends on: the torso's cell and quadrant of it."""

    s = am.MAZE_SIZE_SCALING
    col = int(np.round(xy[0] / s)); row = int(np.round(xy[1] / s))
    return row, col, bool(xy[0] >= np.float32(col * s)), bool(xy[1] >= np.float32(row * s))


def _make_worker(maze, walls):
    """A worker's plain-MuJoCo env and next-cell table, built once per process."""

    return (AntMaze(maze, "mujoco", walls=walls, terminate_on_success=False),
            next_cell_table(maze_walls(maze)))


def _run_job(worker, job):
    env, table = worker
    seed, episode, steps, noise, goal_cells = job
    return run_episode(env, table, seed, episode, steps, noise, goal_cells)


def mjx_rollout(env, table, noise: float = ACTION_NOISE):
    """The jitted, vmapped pieces of the MJX generator for ``env`` (an MJX AntMaze with
    ``terminate_on_success=False``): ``start(qpos, qvel, goal, wp_offset, gait) -> (carry,
    points)`` and ``advance(carry, points, gait, t0, eps) -> (carry, (obs, act, rew))``, a
    ``lax.scan`` over the steps ``t0 + arange(len(eps))``. The same controller, waypoints,
    noise and step order as :func:`run_episode`. Built once per :func:`generate`, so every
    batch of episodes reuses one compile."""
    import jax
    import jax.numpy as jnp

    maze = env.maze

    def start(qpos, qvel, goal, wp_offset, gait):
        state = env.reset_to(qpos, qvel, goal)
        points = path_points(maze, table, state.info["goal"], wp_offset, jnp)
        target = waypoint(maze, points, state.data.qpos[:2], jnp)
        _, k0 = controller_action(gait, state.data.qpos, state.data.qvel, 0, target, None, jnp)
        return (state, k0), points

    def advance(carry, points, gait, t0, eps):
        def body(carry, x):
            state, k = carry
            t, e = x
            q, v = state.data.qpos, state.data.qvel
            a, k = controller_action(gait, q, v, t, waypoint(maze, points, q[:2], jnp), k, jnp)
            a = jnp.clip(a + noise * e, -1.0, 1.0).astype(jnp.float32)
            nxt = env.step(state, a)
            return (nxt, k), (state.obs, a, nxt.reward)

        return jax.lax.scan(body, carry, (t0 + jnp.arange(eps.shape[0]), eps))

    return jax.jit(jax.vmap(start)), jax.jit(jax.vmap(advance, in_axes=(0, 0, 0, None, 0)))


def mjx_episodes(rollout, plans: list, chunk: int = 100, on_chunk=None):
    """The episodes of ``plans`` (from :func:`episode_plan`) run together by ``rollout``
    (:func:`mjx_rollout`); returns one dict per episode, as :func:`run_episode` does. Not
    bit-identical to the plain-MuJoCo path: MJX runs in float32 and the ant's contact
    dynamics are chaotic (docs/envs_antmaze.md), so the two agree closely for the first
    steps and are statistically alike afterwards.

    The episodes are scanned ``chunk`` steps per jitted call, the state carried between
    calls, so ``on_chunk(n_steps)`` can report progress while the GPU works. The last chunk
    is padded (zero noise, outputs dropped) rather than shorter: one compile for any episode
    length. Chunking only splits the scan: 7-step (padded) and 30-step chunks gave
    bit-identical data (CPU)."""
    import jax.numpy as jnp

    start, advance = rollout
    steps = plans[0]["noise"].shape[0]
    chunk = max(1, min(int(chunk), steps))
    stack = lambda key: jnp.asarray(np.stack([p[key] for p in plans]), jnp.float32)  # noqa: E731
    gait = {k: jnp.asarray([p["gait"][k] for p in plans], jnp.float32) for k in plans[0]["gait"]}
    carry, points = start(stack("qpos"), stack("qvel"), stack("goal"), stack("wp_offset"), gait)
    goal = np.asarray(carry[0].info["goal"])
    padded = -(-steps // chunk) * chunk
    noise = jnp.pad(stack("noise"), ((0, 0), (0, padded - steps), (0, 0)))
    parts = []
    for t0 in range(0, steps, chunk):
        carry, out = advance(carry, points, gait, jnp.int32(t0), noise[:, t0:t0 + chunk])
        parts.append(tuple(np.asarray(x) for x in out))
        if on_chunk is not None:
            on_chunk(min(chunk, steps - t0))
    obs, act, rew = (np.concatenate(x, axis=1)[:, :steps] for x in zip(*parts))
    hit = rew > 0
    return [dict(observations=obs[i], actions=act[i], rewards=rew[i], qpos=obs[i, :, :15],
                 qvel=obs[i, :, 15:], goal=np.broadcast_to(goal[i], (steps, 2)).astype(np.float32),
                 success=bool(hit[i].any()),
                 first_success=int(hit[i].argmax()) if hit[i].any() else -1,
                 finite=bool(np.isfinite(obs[i]).all())) for i in range(len(plans))]


def generate(*, episodes: int | None = None, seed: int = 0, progress: bool = True,
             maze: str = "large", steps: int | None = None, noise: float = ACTION_NOISE,
             goal_cells: str = "d4rl", walls: str = "quadrant", processes: int | None = None,
             backend: str = "mujoco", batch: int = 1000, chunk: int = 100):
    """Generate an antmaze-``maze``-diverse-like dataset (contract generator signature).

    Returns (arrays in the write_d4rl layout, metadata with the goal-reaching rate).
    Deterministic in ``seed`` for any ``processes`` / ``batch``. ``walls`` only picks the
    physics design ("quadrant" proxies are exact and equal to "full" in plain MuJoCo).
    ``backend="mujoco"`` (default): plain MuJoCo in worker processes, the reference.
    ``backend="mjx"``: ``batch`` episodes at a time in one vmapped MJX rollout
    (:func:`mjx_rollout`, :func:`mjx_episodes`; the GPU path): same draws and controller,
    float32 physics, scanned ``chunk`` steps per jitted call so the progress bar moves (data
    independent of ``chunk``). The progress bar counts env steps for both backends.
    """
    from tqdm import tqdm

    if backend not in ("mujoco", "mjx"):
        raise ValueError(f"backend must be 'mujoco' or 'mjx', got {backend!r}")
    episodes = 1000 if episodes is None else int(episodes)
    steps = env_episode_length(maze) if steps is None else int(steps)
    processes = worker_count(processes, episodes)
    jobs = [(seed, e, steps, noise, goal_cells) for e in range(episodes)]
    results: list = [None] * episodes
    t0 = time.time()
    bar = tqdm(total=episodes * steps, disable=not progress, desc=f"antmaze-{maze}",
               unit="step", unit_scale=True)
    if backend == "mjx":
        env = AntMaze(maze, "mjx", walls=walls, terminate_on_success=False)
        rollout = mjx_rollout(env, next_cell_table(maze_walls(maze)), noise)
        processes = 0
        batch = max(1, min(int(batch), episodes))
        for lo in range(0, episodes, batch):
            plans = [episode_plan(env, seed, e, steps, goal_cells)
                     for e in range(lo, min(lo + batch, episodes))]
            n_real = len(plans)
            plans += plans[-1:] * (batch - n_real)  # pad the last batch: one compile
            results[lo:lo + n_real] = mjx_episodes(
                rollout, plans, chunk, lambda k: bar.update(n_real * k))[:n_real]
    else:
        results = run_episodes(_run_job, jobs, processes=processes,
                               make_worker=functools.partial(_make_worker, maze, walls),
                               on_result=lambda _: bar.update(steps))
    bar.close()
    seconds = time.time() - t0
    cat = lambda k: np.concatenate([r[k] for r in results])
    n = episodes * steps
    timeouts = np.zeros(n, bool)
    timeouts[steps - 1::steps] = True
    arrays = {
        "observations": cat("observations"), "actions": cat("actions"),
        "rewards": cat("rewards"), "terminals": np.zeros(n, bool), "timeouts": timeouts,
        "infos/goal": cat("goal"), "infos/qpos": cat("qpos"), "infos/qvel": cat("qvel"),
    }
    reached = np.array([r["success"] for r in results])
    first = np.array([r["first_success"] for r in results])
    metadata = {
        "env": f"antmaze-{maze}",
        "episodes": episodes, "steps_per_episode": steps, "action_noise": noise,
        "goal_cells": goal_cells, "walls": walls, "processes": processes, "backend": backend,
        "goal_reaching_rate": float(reached.mean()) if episodes else 0.0,
        "mean_steps_to_goal": float(first[reached].mean()) if reached.any() else None,
        "all_finite": bool(all(r["finite"] for r in results)),
        "seconds": seconds, "env_steps_per_second": n / max(seconds, 1e-9),
    }
    return arrays, metadata
