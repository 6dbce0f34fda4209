"""Downstream SAC loop speed: env steps/s of the whole loop (decoder + env + buffer +
updates) against the raw MJX env at the same batch, and 1 vs n vmapped seeds.

    python bench/downstream_speed.py --task antmaze-large --envs 1024,4096 --seeds 1,5
    python bench/downstream_speed.py --quick          # pointmaze-medium, CPU-sized

Skills are randomly initialised at the task preset's architecture (speed does not depend
on what they learned). One "iteration" = one episode per env + num_envs *
updates_per_episode updates; the loop's env steps/s counts low-level steps of all envs.
"""
from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from common import timed, write_results


def raw_env_rate(task: str, num_envs: int, steps: int) -> tuple[float, float]:
    from dcsl_jax.agents.env_batch import MjxBatch, make_task_env
    env = MjxBatch(make_task_env(task, "mjx"))

    @jax.jit
    def run(rng):
        state = env.reset(jax.random.split(rng, num_envs))

        def body(s, k):
            a = jax.random.uniform(k, (num_envs, env.env.action_size), minval=-1, maxval=1)
            return env.step(s, a), ()
        state, _ = jax.lax.scan(body, state, jax.random.split(rng, steps))
        return state.obs
    first, median, _ = timed(run, jax.random.PRNGKey(0), repeats=3)
    return num_envs * steps / median, first


def loop_rate(task: str, num_envs: int, seeds: int, updates_per_episode: int,
              episode_length: int | None, eval_episodes: int, repeats: int,
              collect: str = "sync", stream_steps: int = 50) -> dict:
    from dcsl_jax.agents.config import DownstreamConfig
    from dcsl_jax.agents.train import make_train
    from dcsl_jax.presets import get_config
    from dcsl_jax.extraction.dcsl.model import init_params
    from dcsl_jax.extraction.skillset import SkillSet
    cfg = get_config(task)
    skills = SkillSet(params=init_params(jax.random.PRNGKey(0), cfg), cfg=cfg)
    dcfg = DownstreamConfig.for_task(task, num_envs=num_envs, eval_every=num_envs,
                                     eval_episodes=eval_episodes,
                                     updates_per_episode=updates_per_episode,
                                     episode_length=episode_length, buffer_capacity=200_000,
                                     collect=collect, stream_steps=stream_steps,
                                     episodes=num_envs * 400)   # far past the timed chunks
    init, chunk, _ = make_train(dcfg, skills)
    keys = jnp.stack([jax.random.PRNGKey(k) for k in range(seeds)])
    state = jax.jit(jax.vmap(init))(keys)
    step = jax.jit(jax.vmap(chunk, in_axes=(0, None)))
    t0 = time.perf_counter()
    state, _ = jax.block_until_ready(step(state, jnp.int32(num_envs)))
    compile_s = time.perf_counter() - t0
    while int(np.min(np.asarray(state.updates))) == 0:     # until the buffers hold a batch
        state, _ = jax.block_until_ready(step(state, jnp.int32(num_envs)))
    times, done = [], []
    for _ in range(repeats):
        before = np.asarray(state.episodes).sum(), np.asarray(state.updates).sum()
        t0 = time.perf_counter()
        state, _ = jax.block_until_ready(step(state, jnp.int32(num_envs)))
        times.append(time.perf_counter() - t0)
        done.append((np.asarray(state.episodes).sum() - before[0],
                     np.asarray(state.updates).sum() - before[1]))
    k = int(np.argsort(times)[len(times) // 2])
    t, (episodes, updates) = times[k], done[k]
    # the chunk's completed training episodes (random skills fail, so each ran its full
    # length) and the evaluation episodes of every seed, in low-level env steps
    env_steps = (episodes + eval_episodes * seeds) * dcfg.steps_per_episode
    chunks = -(-4000 // num_envs)                   # the paper's 4000 episodes per seed
    return {"chunk_s": t, "loop_env_steps_per_s": env_steps / t, "compile_s": compile_s,
            "updates_per_s": updates / t, "paper_budget_s_est": chunks * t}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--task", default="antmaze-large")
    p.add_argument("--envs", default="1024,4096")
    p.add_argument("--seeds", default="1,5")
    p.add_argument("--updates-per-episode", type=int, default=1)
    p.add_argument("--episode-length", type=int, default=None)
    p.add_argument("--eval-episodes", type=int, default=32)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--collect", default="sync", help="sync | stream | sync,stream (both)")
    p.add_argument("--stream-steps", type=int, default=50)
    p.add_argument("--quick", action="store_true", help="pointmaze-medium, 16 envs, 100 steps")
    args = p.parse_args()
    if args.quick:
        args.task, args.envs, args.seeds, args.episode_length = "pointmaze-medium", "16", "1,2", 100
        args.eval_episodes = 16
    rows = []
    for e in (int(x) for x in args.envs.split(",")):
        raw, raw_compile = raw_env_rate(args.task, e, args.episode_length or 200)
        one = None
        for n, collect in ((int(x), c) for x in args.seeds.split(",")
                           for c in args.collect.split(",")):
            r = loop_rate(args.task, e, n, args.updates_per_episode, args.episode_length,
                          args.eval_episodes, args.repeats, collect, args.stream_steps)
            one = one or r["chunk_s"]
            rows.append({"task": args.task, "envs": e, "seeds": n, "collect": collect,
                         "raw_env_steps_per_s": raw, "loop_env_steps_per_s": r["loop_env_steps_per_s"],
                         # vs the raw env at the same batch (goal <= 1.5); 1 seed only
                         "loop_cost_x": raw / r["loop_env_steps_per_s"] if n == 1 else None,
                         "wall_vs_1_seed": r["chunk_s"] / one, "updates_per_s": r["updates_per_s"],
                         "compile_s": r["compile_s"],
                         # chunk time x chunks of the paper's 4000 episodes (an estimate)
                         "paper_budget_s_est": r["paper_budget_s_est"]})
    write_results(f"downstream_speed_{args.task}", rows,
                  {"updates_per_episode": args.updates_per_episode})


if __name__ == "__main__":
    main()
