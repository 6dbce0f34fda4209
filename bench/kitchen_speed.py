"""Env steps/s of the plain-MuJoCo kitchen env (envs/kitchen.py): one env in this process,
and a gymnasium AsyncVectorEnv over all cores (one env per worker process, random
actions in [-1, 1]). CPU only. Prints a table, writes bench/results/kitchen_speed.json
(or $OUT/).

    python bench/kitchen_speed.py [--steps 1000] [--workers N]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _make():
    from dcsl_jax.envs import make_env
    from dcsl_jax.envs.gym import GymnasiumEnv
    from dcsl_jax.envs.wrappers import EpisodeWrapper
    from dcsl_jax.tasks import ENVS
    return GymnasiumEnv(lambda: EpisodeWrapper(make_env("kitchen", "mujoco"),
                                               ENVS["kitchen"].episode_length))


def single(steps: int) -> float:
    from dcsl_jax.envs import make_env
    env = make_env("kitchen", backend="mujoco")
    rng = np.random.default_rng(0)
    s = env.reset(None)
    actions = rng.uniform(-1, 1, (steps, 9))
    t0 = time.perf_counter()
    for a in actions:
        s = env.step(s, a)
    return steps / (time.perf_counter() - t0)


def vector(steps: int, workers: int) -> float:
    import gymnasium
    venv = gymnasium.vector.AsyncVectorEnv([_make] * workers, context="spawn")  # no fork after jax
    venv.reset(seed=0)
    rng = np.random.default_rng(0)
    venv.step(rng.uniform(-1, 1, (workers, 9)).astype(np.float32))  # warm-up
    t0 = time.perf_counter()
    for _ in range(steps):
        venv.step(rng.uniform(-1, 1, (workers, 9)).astype(np.float32))
    rate = steps * workers / (time.perf_counter() - t0)
    venv.close()
    return rate


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = p.parse_args()
    from bench.common import write_results
    rows = [{"setting": "single env (this process)", "workers": 1,
             "steps_per_s": round(single(args.steps), 1)},
            {"setting": "AsyncVectorEnv", "workers": args.workers,
             "steps_per_s": round(vector(args.steps // 2, args.workers), 1)}]
    write_results("kitchen_speed", rows, {"cpu_count": os.cpu_count(), "steps": args.steps})


if __name__ == "__main__":
    main()
