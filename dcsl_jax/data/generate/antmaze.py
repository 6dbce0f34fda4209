"""antmaze-{medium,large}-diverse-like offline data, generated with our own controller.

D4RL's procedure (scripts/generation/generate_ant_maze_datasets.py + maze_env.py, read
from the D4RL source) and what we do for each step of it:

* Start: ``non_zero_reset`` (``--multi_start``) puts the ant in a uniformly random free
  cell plus ``U(0, 0.5) * 0.5 * s`` = U(0, 1) m per coordinate. Same here, plus D4RL's
  ``qpos0 + U(-0.1, 0.1)`` / ``0.1 N(0,1)`` joint noise.
* Goal: ``goal_sampler`` picks one of the *training* map's G cells (BIG_MAZE: 3,
  HARDEST_MAZE: 7; :data:`dcsl_jax.envs.antmaze.DATASET_GOAL_CELLS`) plus the v2 noise
  (U(0, 1) + U(0, 0.5) m). ``goal_cells="any"`` draws any free cell instead.
* Waypoints: BFS over the 4-connected free cells toward the goal cell. D4RL steers at
  the next cell's centre; we follow the polyline of the current and next two BFS cell
  centres by pure pursuit (:func:`waypoint`, ``LOOKAHEAD`` = 2 m ahead of the ant's
  projection on it; the goal itself in the goal cell), which cuts corners by a bounded
  amount and never slows the ant in mid-corridor. D4RL redraws U(0, 1) noise on the
  waypoint every step; we draw one offset of the path per episode (smoother data, still
  diverse). A next-cell table for every (goal, cell) pair and a per-episode [R, C, 3, 2]
  table of path points (:func:`path_points`) make the lookup a pure gather (numpy or jnp).
* Low-level controller: D4RL used a trained goal-reaching SAC policy; none is available
  offline, so we built a steerable CPG trot (:func:`controller_action`): sinusoidal
  joint targets tracked by PD torques; four headings (body +x, +y, -x, -y) obtained by
  permuting the legs (the ant is 4-fold symmetric about z); each step the heading
  nearest to the waypoint direction in the body frame is chosen (with hysteresis); a yaw
  steering term (all hips sweeping the same way in stance) turns the body so the chosen
  leg axis points at the target. Gait parameters (frequency, amplitudes, PD gains,
  steering gain) are drawn per episode (+-8 %) for diversity.
* Noise: ``N(0, 0.2^2)`` added to the action, clipped to [-1, 1] (``--noisy``).
* 1000 steps per episode, ``timeouts`` True at each episode's last step; the episode
  does not end at the goal (D4RL's generation env has ``eval=False``: the ant keeps
  hovering at the goal). ``rewards`` sparse (1 within 0.5 m), ``terminals`` all False
  as in D4RL's antmaze files. ``infos/goal``, ``infos/qpos``, ``infos/qvel`` stored.
* Observations: 29 dims (qpos[:15] + qvel[:14]) as in the -v2 env (``s[:-2]``).

Speed: :func:`run_episode` steps ``mujoco`` directly (bit-identical to ``env.step``; see
its docstring). Parallelism: episodes are independent and seeded by ``(seed, episode index)``, so the
result is identical for any number of worker processes; workers run plain MuJoCo (one
process per CPU core, ``processes=`` overrides).
"""

from __future__ import annotations

import functools
import math
import time
from collections import deque

import numpy as np

from dcsl_jax.data.generate.pool import run_episodes, worker_count
from dcsl_jax.tasks import ENVS

VERSION = 2  # recorded as generator_version by the registry (data/generate/__init__.py)
ACTION_NOISE = 0.2


# ----------------------------------------------------------------------------- maze
def next_cell_table(walls: np.ndarray) -> np.ndarray:
    """[R, C, R, C, 2] int32: for goal (gr, gc) and cell (r, c), the next cell on a shortest
    4-connected path (the cell itself at the goal or where unreachable). BFS from the goal."""
    rows, cols = walls.shape
    table = np.zeros((rows, cols, rows, cols, 2), np.int32)
    table[..., 0] = np.arange(rows)[None, None, :, None]
    table[..., 1] = np.arange(cols)[None, None, None, :]
    for gr in range(rows):
        for gc in range(cols):
            if walls[gr, gc]:
                continue
            dist = np.full((rows, cols), -1)
            dist[gr, gc] = 0
            q = deque([(gr, gc)])
            while q:
                r, c = q.popleft()
                for dr, dc in ((0, -1), (0, 1), (1, 0), (-1, 0)):
                    nr, nc = r + dr, c + dc
                    if 0 <= nr < rows and 0 <= nc < cols and not walls[nr, nc] and dist[nr, nc] < 0:
                        dist[nr, nc] = dist[r, c] + 1
                        table[gr, gc, nr, nc] = (r, c)
                        q.append((nr, nc))
    return table


# ----------------------------------------------------------------------------- controller
# Canonical trot for heading body +x, legs in model order 1 (+x+y), 2 (-x+y), 3 (-x-y),
# 4 (+x-y). PUSH: sign of the hip angle change that moves that leg's foot toward -x
# (tangent of a leg at angle theta is (-sin theta, cos theta)). ANKLE_DOWN: sign of the
# ankle angle that presses the foot down (from each ankle's axis; 30..70 deg or -70..-30).
PUSH = np.array([1.0, 1.0, -1.0, -1.0], np.float32)
ANKLE_DOWN = np.array([1.0, -1.0, -1.0, 1.0], np.float32)
PHASE = np.array([0.0, math.pi, 0.0, math.pi], np.float32)  # diagonal pairs (1,3), (2,4)
# ctrl order is hip_4, ankle_4, hip_1, ankle_1, hip_2, ankle_2, hip_3, ankle_3
QPOS_TO_CTRL = np.array([6, 7, 0, 1, 2, 3, 4, 5])

# Tuned by random searches (log-normal perturbations, 60-70 gaits each; plain MuJoCo on the
# open floor, 0.2 action noise, 250 steps toward far targets in 5 directions with various
# start yaws; score = mean + 0.5 min of the signed progress), then the top candidates were
# compared on whole maze episodes (50 episodes of antmaze-large, seed 0): the gait below
# (open floor ~18 m / 250 steps = 0.73 m/s in every direction) reached 96 % where the
# open-floor winner (freq 1.19, ankle_mid 1.21) reached 78-80 %; v1's gait made 0.59 m/s.
# ankle_mid - ankle_amp lies below the ankle's 30 deg limit: the lifted foot is held at the
# limit (longer, flatter strides). The ranges are a +-8 % box around it (data diversity).
# (A first search of v1 scored |displacement| and picked gaits that walk backwards.)
DEFAULT_GAIT = dict(freq=1.064, hip_amp=0.225, ankle_mid=0.69, ankle_amp=0.403, kp=72.4,
                    kd=2.29, turn_gain=2.15, turn_amp=-0.099)
GAIT_RANGES = {k: tuple(sorted((v * 0.92, v * 1.08))) for k, v in DEFAULT_GAIT.items()}


def sample_gait(rng: np.random.Generator) -> dict:
    """Per-episode gait parameters, uniform in GAIT_RANGES (diversity of the data)."""
    return {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in GAIT_RANGES.items()}


def yaw_of(quat, xp=np):
    w, x, y, z = quat[..., 0], quat[..., 1], quat[..., 2], quat[..., 3]
    return xp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


HYSTERESIS = math.radians(30.0)


def choose_heading(beta, prev_k, xp=np):
    """Nearest of the 4 body headings to angle ``beta``, keeping ``prev_k`` unless the
    target is more than 45 + 30 deg away from it. Decision: without hysteresis the ant
    dithered between two headings near 45 deg (each switch jumps the trot phase by pi)
    and stalled in 4 of 6 test episodes; with yaw steering, 30 deg beat 20 deg on the
    large maze (98 % vs 96 % goal rate, 50 episodes, both for seed 0 and for seed 1)."""
    nearest = xp.round(beta / (math.pi / 2)).astype(xp.int32) % 4
    off = xp.abs((beta - prev_k * (math.pi / 2) + math.pi) % (2 * math.pi) - math.pi)
    return xp.where(off > math.pi / 4 + HYSTERESIS, nearest, prev_k).astype(xp.int32)


def controller_action(gait: dict, qpos, qvel, t, target_xy, prev_k=None, xp=np):
    """Steerable CPG trot toward ``target_xy``. Pure; returns (action in [-1,1]^8 in ctrl
    order, heading index k to pass back as ``prev_k`` next step).

    ``gait`` values may be floats or (batched) arrays; ``t`` is the env step index;
    ``xp`` is numpy or jax.numpy, so the same function drives plain MuJoCo and MJX.
    """
    d = target_xy - qpos[:2]
    beta = xp.arctan2(d[1], d[0]) - yaw_of(qpos[3:7], xp)        # waypoint angle, body frame
    nearest = xp.round(beta / (math.pi / 2)).astype(xp.int32) % 4
    k = nearest if prev_k is None else choose_heading(beta, prev_k, xp)
    idx = (xp.arange(4) - k) % 4                                 # leg j plays template leg j-k
    phi = 2 * math.pi * gait["freq"] * 0.1 * t + xp.asarray(PHASE)[idx]
    # Slow down near the target (shorter strides) so the ant settles within 0.5 m of the
    # goal instead of overshooting it by a stride.
    slow = xp.clip(xp.sqrt(xp.sum(d * d)) / 1.5, 0.25, 1.0)
    # Yaw steering: rotate the body so the chosen leg axis turns toward the target
    # (err = target angle relative to heading k). Every hip sweeping the same way during
    # its stance turns the body; the stance half of each leg is where lift == 0.
    err = (beta - k * (math.pi / 2) + math.pi) % (2 * math.pi) - math.pi
    turn = xp.clip(gait.get("turn_gain", 0.0) * err, -1.0, 1.0) * gait.get("turn_amp", 0.0)
    hip = (xp.asarray(PUSH)[idx] * gait["hip_amp"] * slow + turn) * (-xp.cos(phi))
    lift = xp.maximum(0.0, -xp.sin(phi))
    ankle = xp.asarray(ANKLE_DOWN) * (gait["ankle_mid"] - gait["ankle_amp"] * lift)
    target = xp.stack([hip, ankle], -1).reshape(8)               # qpos order hip_1, ankle_1, ...
    q, qd = qpos[7:15], qvel[6:14]
    torque = gait["kp"] * (target - q) - gait["kd"] * qd
    return xp.clip(torque[xp.asarray(QPOS_TO_CTRL)] / 30.0, -1.0, 1.0), k


# ----------------------------------------------------------------------------- episodes
def _episode_rng(seed: int, episode: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), int(episode), 0xA17])


def sample_task(maze: str, rng: np.random.Generator, goal_cells: str = "d4rl"):
    """Random start xy (free cell + U(0,1)), goal xy (G cell + v2 noise), waypoint offset."""
    from dcsl_jax.envs import antmaze as am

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


LOOKAHEAD = 2.0  # m along the BFS polyline (pure pursuit); see waypoint()


def path_points(maze: str, table: np.ndarray, goal, wp_offset, xp=np):
    """[R, C, 3, 2] float32: for each cell, the polyline p0 -> p1 -> p2 of the cell's centre
    and the next two BFS cells' centres toward ``goal`` (+ the per-episode offset; the goal
    itself replaces a centre in the goal cell). Computed once per episode. Pure."""
    from dcsl_jax.envs import antmaze as am

    tab = xp.asarray(table)
    rows, cols = tab.shape[:2]
    gcell = am.xy_to_cell(maze, goal, xp)
    nxt = tab[gcell[0], gcell[1]]                                  # [R, C, 2]
    grid = xp.stack(xp.meshgrid(xp.arange(rows), xp.arange(cols), indexing="ij"), -1)
    n1 = nxt
    n2 = nxt[n1[..., 0], n1[..., 1]]

    def point(c):
        is_goal = xp.all(c == gcell, -1, keepdims=True)
        return xp.where(is_goal, goal, am.cell_to_xy(maze, c, xp) + wp_offset)

    return xp.stack([point(grid), point(n1), point(n2)], -2).astype(xp.float32)


def waypoint(maze: str, points, xy, xp=np, lookahead=None):
    """Pure-pursuit target on the BFS path (``points`` from :func:`path_points`). Pure.

    The ant's position is projected onto p0 -> p1 of its cell and the target is the point
    ``lookahead`` m further along p0 -> p1 -> p2: on straight runs it aims ahead along the
    corridor axis; at corners it cuts the corner by a bounded amount instead of aiming
    diagonally at the next cell's centre from the cell's edge (which clipped wall
    corners and slowed the ant down in every cell). In the goal cell p0 = p1 = p2 = goal.
    """
    from dcsl_jax.envs import antmaze as am

    lookahead = LOOKAHEAD if lookahead is None else lookahead
    r0, c0 = _reset_cell(maze)
    col = xp.round(xy[0] / am.MAZE_SIZE_SCALING).astype(xp.int32) + c0
    row = xp.round(xy[1] / am.MAZE_SIZE_SCALING).astype(xp.int32) + r0
    p = points[row, col]
    p0, p1, p2 = p[0], p[1], p[2]
    seg1, seg2 = p1 - p0, p2 - p1
    len1 = xp.sqrt(xp.sum(seg1 * seg1)); len2 = xp.sqrt(xp.sum(seg2 * seg2))
    u1 = seg1 / xp.maximum(len1, 1e-6); u2 = seg2 / xp.maximum(len2, 1e-6)
    s = xp.clip(xp.sum((xy - p0) * u1), 0.0, len1) + lookahead   # arc length of the target
    return xp.where(s <= len1, p0 + u1 * xp.minimum(s, len1),
                    p1 + u2 * xp.clip(s - len1, 0.0, len2))


_RESET_CELLS: dict = {}


def _reset_cell(maze: str):
    if maze not in _RESET_CELLS:
        from dcsl_jax.envs import antmaze as am

        _RESET_CELLS[maze] = am.reset_cell(maze)
    return _RESET_CELLS[maze]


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

    from dcsl_jax.envs import antmaze as am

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
    from dcsl_jax.envs import antmaze as am

    s = am.MAZE_SIZE_SCALING
    col = int(np.round(xy[0] / s)); row = int(np.round(xy[1] / s))
    return row, col, bool(xy[0] >= np.float32(col * s)), bool(xy[1] >= np.float32(row * s))


def _make_worker(maze, walls):
    """A worker's plain-MuJoCo env and next-cell table, built once per process."""
    from dcsl_jax.envs.antmaze import AntMaze, maze_walls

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
    bit-identical data (CPU, 2026-12-15)."""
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
        from dcsl_jax.envs.antmaze import AntMaze, maze_walls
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
