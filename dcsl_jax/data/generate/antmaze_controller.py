"""The antmaze generator's controller: BFS paths over the maze cells, a pure-pursuit
waypoint on them (:func:`waypoint`), and a steerable CPG trot of D4RL's ant toward it
(:func:`controller_action`). All pure and ``xp``-generic (numpy drives plain MuJoCo, jnp the
batched MJX generator). Design and tuning: docs/envs_antmaze.md, "Generator".
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from dcsl_jax.envs import antmaze as am

__all__ = ["next_cell_table", "DEFAULT_GAIT", "GAIT_RANGES", "sample_gait", "controller_action",
           "choose_heading", "path_points", "waypoint", "LOOKAHEAD"]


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


# ----------------------------------------------------------------------------- path following
LOOKAHEAD = 2.0  # m along the BFS polyline (pure pursuit); see waypoint()


def path_points(maze: str, table: np.ndarray, goal, wp_offset, xp=np):
    """[R, C, 3, 2] float32: for each cell, the polyline p0 -> p1 -> p2 of the cell's centre
    and the next two BFS cells' centres toward ``goal`` (+ the per-episode offset; the goal
    itself replaces a centre in the goal cell). Computed once per episode. Pure."""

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

        _RESET_CELLS[maze] = am.reset_cell(maze)
    return _RESET_CELLS[maze]
