"""Kitchen downstream SAC on host envs (agents/env_batch.py HostBatch): env steps per second of
training + evaluation, against the raw plain-MuJoCo kitchen step, in this process and
with env worker processes. Random-init skills at the kitchen preset (default nets: the
skill maths cost of a real run), the task's 280-step episodes.

    python bench/kitchen_downstream.py [--envs 4] [--workers 0,2] [--chunks 2]

A chunk = one iteration of `envs` episodes (rollout + remember + envs updates, SAC at the
preset's batch 256) and one evaluation of `envs` fixed episodes; the first chunk
(compiles) is reported separately. CPU job (the GPU host: 16 cores, e.g. --envs 16
--workers 0,16). Prints a table and writes JSON (bench/common.py).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from common import write_results  # noqa: E402


def main():
    import jax
    import numpy as np

    from dcsl_jax.agents.config import DownstreamConfig
    from dcsl_jax.agents.env_batch import make_task_env
    from dcsl_jax.agents.train import dcfg_envs, make_train
    from dcsl_jax.presets import get_config
    from dcsl_jax.extraction.dcsl.model import init_params
    from dcsl_jax.extraction.skillset import SkillSet
    p = argparse.ArgumentParser()
    p.add_argument("--envs", type=int, default=4)
    p.add_argument("--workers", default="0,2")
    p.add_argument("--chunks", type=int, default=2)
    args = p.parse_args()
    cfg = get_config("kitchen")
    skills = SkillSet(params=init_params(jax.random.PRNGKey(0), cfg), cfg=cfg)
    steps = 280
    env = make_task_env("kitchen", "mujoco", steps)
    state, a = env.reset(jax.random.PRNGKey(0)), np.zeros(9, np.float32)
    t0 = time.perf_counter()
    for _ in range(steps):
        state = env.step(state, a)
    raw = steps / (time.perf_counter() - t0)
    rows = []
    for workers in (int(w) for w in args.workers.split(",")):
        dcfg = DownstreamConfig.for_task("kitchen", num_envs=args.envs, eval_every=args.envs,
                                         eval_episodes=args.envs, episodes=args.envs * 10**5)
        envs = dcfg_envs(dcfg, workers=workers)
        init, chunk, _ = make_train(dcfg, skills, envs)
        s = init(jax.random.PRNGKey(0))
        times = []
        for _ in range(args.chunks + 1):
            t0 = time.perf_counter()
            s, m = chunk(s, args.envs)
            times.append(time.perf_counter() - t0)
        envs.close()
        env_steps = 2 * args.envs * steps          # training episodes + evaluation episodes
        rows.append({"task": "kitchen", "envs": args.envs, "workers": workers,
                     "raw_env_steps_per_s": raw, "first_chunk_s": times[0],
                     "chunk_s": float(np.median(times[1:])),
                     "loop_env_steps_per_s": env_steps / float(np.median(times[1:])),
                     "updates_per_chunk": args.envs, "sac_batch": dcfg.sac.batch_size,
                     "critic_loss": float(m["critic_loss"])})
    write_results("kitchen_downstream", rows)


if __name__ == "__main__":
    main()
