"""Kitchen "mixed" dataset from a scripted IK controller (no demonstrations are downloadable).

The controller (``kitchen_controller.ScriptedKitchen``, VERSION 2) drives the
``end_effector`` site through closed-loop waypoint phases per subtask (damped least-squares
IK) and goes home in joint space after each subtask. Episode e does a random
ordering of a random pair of the four subtasks, never the evaluation ordering whole
(:data:`HELD_OUT`), with action noise and a per-episode style jitter, seeded by ``(seed,
episode)``: identical for any number of worker processes. Controller, rows and measured
completion rates: docs/data.md, "kitchen".
"""

from __future__ import annotations

import time

import numpy as np

from dcsl_jax.data.generate.kitchen_controller import (IK_DAMPING, IK_GAIN, RETRIES, SPEED_CAP,
                                                       ScriptedKitchen)
from dcsl_jax.data.generate.pool import run_episodes, worker_count
from dcsl_jax.envs.kitchen import SUBTASKS, Kitchen, completed_subtasks
from dcsl_jax.tasks import ENVS

VERSION = 2
DEFAULT_EPISODES = 600
ACTION_NOISE = 0.1
JITTER = 0.1               # per-episode style jitter scale (ScriptedKitchen.style)
HELD_OUT = ("microwave", "kettle", "bottom burner", "light switch")
SUBSET_SIZES = (2,)        # subtasks per episode (a third does not fit in 280 steps yet, docs)


def episode_plan(rng: np.random.Generator, subtasks=HELD_OUT) -> tuple[str, ...]:
    """A random ordering of a random subset (size in SUBSET_SIZES) of ``subtasks``, never
    the held-out full ordering."""
    while True:
        k = int(rng.choice(SUBSET_SIZES))
        plan = tuple(subtasks[i] for i in rng.permutation(len(subtasks))[:k])
        if plan != HELD_OUT:
            return plan


# --------------------------------------------------------------------------- rollout
def run_episode(seed: int, episode: int, noise: float = ACTION_NOISE,
                length: int | None = None, plan=None, jitter: float = JITTER, env=None) -> dict:
    """One seeded episode (rng = default_rng([seed, episode])) -> per-step arrays + stats."""

    env = env if env is not None else _env()
    length = ENVS["kitchen"].episode_length if length is None else int(length)
    rng = np.random.default_rng([seed, episode])
    plan = episode_plan(rng) if plan is None else tuple(plan)
    ctrl = ScriptedKitchen(env, rng, jitter=jitter)
    state = env.reset(None)
    ctrl.reset(state.data.qpos, plan)
    rows = {k: [] for k in ("observations", "actions", "rewards", "infos/qpos", "infos/qvel",
                            "infos/completed")}
    # the data's record of what the controller did: subtasks in ANY order (the plans are
    # random orderings), whatever order the env credits downstream
    flags = completed_subtasks(np.zeros(len(SUBTASKS), bool),
                               env.subtask_status(state.data.qpos), in_order=False)
    for _ in range(length):
        a = ctrl(state.data.qpos)
        if noise > 0:
            a = a + rng.normal(0.0, noise, 9)
        a = np.clip(a, -1.0, 1.0).astype(np.float32)
        rows["observations"].append(state.obs)
        rows["infos/qpos"].append(state.data.qpos.copy())
        rows["infos/qvel"].append(state.data.qvel.copy())
        rows["actions"].append(a)
        state = env.step(state, a)
        now = completed_subtasks(flags, env.subtask_status(state.data.qpos), in_order=False)
        rows["rewards"].append(np.float32((now & ~flags).sum()))
        rows["infos/completed"].append(now.astype(np.float32))
        flags = now
    out = {k: np.asarray(v) for k, v in rows.items()}
    done = out["infos/completed"][-1] > 0
    out["plan"] = plan
    out["attempted"] = np.array([t in plan for t in SUBTASKS])
    out["done"] = done
    out["finite"] = bool(np.isfinite(out["observations"]).all())
    return out


_ENV = None


def _env():
    """This process's kitchen env, built once (each worker process builds its own)."""
    global _ENV
    if _ENV is None:
        _ENV = Kitchen(backend="mujoco", terminate_on_success=False)
    return _ENV


def _run_job(env, job):
    seed, episode, noise, length = job
    return run_episode(seed, episode, noise, length, env=env)


def completion_stats(results) -> dict:
    """Per-subtask completion rate among the episodes that attempted it (and counts)."""

    att = np.array([r["attempted"] for r in results])
    done = np.array([r["done"] for r in results])
    out = {}
    for i, t in enumerate(SUBTASKS):
        n = int(att[:, i].sum())
        out[t] = {"attempted": n, "completed": int((done[:, i] & att[:, i]).sum()),
                  "rate": float((done[:, i] & att[:, i]).sum() / n) if n else None,
                  "completed_unplanned": int((done[:, i] & ~att[:, i]).sum())}
    full = np.array([(d | ~a).all() for d, a in zip(done, att)])
    out["episodes_all_planned_done"] = float(full.mean()) if len(full) else 0.0
    return out


def generate(*, episodes: int | None = None, seed: int = 0, progress: bool = True,
             noise: float = ACTION_NOISE, episode_length: int | None = None,
             processes: int | None = None) -> tuple[dict, dict]:
    """A seeded kitchen-mixed-like dataset: (D4RL arrays, metadata). Parallel over
    processes (spawn), identical for any ``processes``."""
    from tqdm.auto import tqdm


    episodes = DEFAULT_EPISODES if episodes is None else int(episodes)
    length = ENVS["kitchen"].episode_length if episode_length is None else int(episode_length)
    if episodes < 1 or length < 2:
        raise ValueError("need episodes >= 1 and episode_length >= 2")
    processes = worker_count(processes, episodes)
    jobs = [(seed, e, float(noise), length) for e in range(episodes)]
    t0 = time.perf_counter()
    bar = tqdm(total=episodes, disable=not progress, unit="ep", desc="kitchen")
    results = run_episodes(_run_job, jobs, processes=processes, make_worker=_env,
                           on_result=lambda _: bar.update(1))
    bar.close()
    seconds = time.perf_counter() - t0
    keys = ("observations", "actions", "rewards", "infos/qpos", "infos/qvel", "infos/completed")
    arrays = {k: np.concatenate([r[k] for r in results]) for k in keys}
    for k in ("observations", "actions", "rewards", "infos/completed"):
        arrays[k] = arrays[k].astype(np.float32)
    n = episodes * length
    arrays["terminals"] = np.zeros(n, bool)
    timeouts = np.zeros(n, bool)
    timeouts[length - 1::length] = True
    arrays["timeouts"] = timeouts
    plans = [list(r["plan"]) for r in results]
    meta = {"env": "kitchen", "episodes": episodes, "episode_length": length,
            "transitions": n, "steps": n, "obs_dim": 59, "paper_state_dims": "obs[:30]",
            "action_noise": float(noise), "subset_sizes": list(SUBSET_SIZES),
            "controller": {"version": VERSION, "jitter": JITTER, "ik_gain": IK_GAIN,
                           "speed_cap": SPEED_CAP, "ik_damping": IK_DAMPING,
                           "retries": RETRIES, "home": "joint space"},
            "held_out_ordering": list(HELD_OUT), "subtasks": list(SUBTASKS),
            "plans": plans, "completion": completion_stats(results),
            "all_finite": bool(all(r["finite"] for r in results)),
            "processes": processes, "generation_seconds": round(seconds, 3),
            "steps_per_second": round(n / max(seconds, 1e-9), 1)}
    return arrays, meta


__all__ = ["generate", "run_episode", "episode_plan", "completion_stats",
           "HELD_OUT", "ACTION_NOISE", "DEFAULT_EPISODES", "VERSION"]
