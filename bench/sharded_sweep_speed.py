"""Sharded seed sweeps (issue #15): an extraction sweep and a downstream SAC sweep on 1,
2, 4, 8 devices; seed-steps/s, wall time per call, scaling efficiency.

    python bench/sharded_sweep_speed.py                        # GPU: all local GPUs
    XLA_FLAGS=--xla_force_host_platform_device_count=4 JAX_PLATFORMS=cpu \\
        python bench/sharded_sweep_speed.py --quick             # CPU smoke check only

Strong scaling by default: the same `--seeds` (default 8) split over n devices (n must
divide it; counts above the local devices are skipped). `--seeds-per-device k` measures
weak scaling instead (n * k seeds on n devices). n = 1 is today's unsharded
`jit(vmap(...))`; n > 1 is sharding.seed_vmap (shard_map over the "seeds" mesh axis).
Scaling efficiency = (rate on n devices / rate on 1) / n for strong scaling, and rate
per device / rate on 1 for weak scaling.

Extraction: one call = `--extract-steps` updates of every seed (make_extract's whole
run, relabels included, synthetic data of the preset's dims); seed-steps = seeds x
steps. Downstream: one call = one runner chunk (eval_every = num_envs: one episode per
env, its updates, one evaluation); seed-steps = seeds x env steps of that chunk
(training + evaluation episodes). Skills are randomly initialised (speed does not depend
on what they learned). CPU forced devices share the host's cores: those numbers say the
path runs, not how GPUs scale.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax
import jax.numpy as jnp

from common import timed, write_results
from dcsl_jax import sharding


# --quick: tiny networks (the tests' sizes), so the CPU smoke compiles in seconds
TINY_NETS = {"model.hidden": 32, "model.rep_hidden": 16, "model.state_latent": 16, "train.batch_size": 16, "model.skill_dim": 3, "relabel.delta_max": 12, "train.scan_steps": 5, "relabel.relabel_every": 10, "relabel.relabel_chunk": 64}


def extract_rate(preset: str, seeds: int, mesh, steps: int, data_size: int, repeats: int,
                 nets: dict):
    from common import synthetic
    from dcsl_jax.presets import get_config
    from dcsl_jax.extraction.dcsl.train import make_extract
    cfg = get_config(preset, **nets, train=dict(steps=steps, checkpoint_every=steps))
    dataset = synthetic(cfg, data_size)
    keys = jnp.stack([jax.random.PRNGKey(k) for k in range(seeds)])
    sweep = sharding.seed_vmap(lambda k, d: make_extract(cfg, d)(k), mesh, in_axes=(0, None))
    if mesh is not None:
        keys, dataset = sharding.shard_seeds(keys, mesh), sharding.replicate(dataset, mesh)
    first, t, _ = timed(sweep, keys, dataset, repeats=repeats)
    return first, t, seeds * steps


def downstream_rate(task: str, seeds: int, mesh, num_envs: int, eval_episodes: int,
                    episode_length, repeats: int, nets: dict):
    from dcsl_jax.agents.config import DownstreamConfig
    from dcsl_jax.agents.train import make_train
    from dcsl_jax.presets import get_config
    from dcsl_jax.extraction.dcsl.model import init_params
    from dcsl_jax.extraction.skillset import SkillSet
    cfg = get_config(task, **nets)
    skills = SkillSet(params=init_params(jax.random.PRNGKey(0), cfg), cfg=cfg)
    dcfg = DownstreamConfig.for_task(task, num_envs=num_envs, eval_every=num_envs,
                                     eval_episodes=eval_episodes, buffer_capacity=2_000 if nets else 100_000,
                                     episode_length=episode_length,
                                     episodes=num_envs * 400,   # far past the timed chunks
                                     sac=dict(batch_size=8, critic_hidden=16) if nets else None)
    init, chunk, _ = make_train(dcfg, skills)
    keys = jnp.stack([jax.random.PRNGKey(k) for k in range(seeds)])
    if mesh is not None:
        keys = sharding.shard_seeds(keys, mesh)
    state = jax.block_until_ready(sharding.seed_vmap(init, mesh)(keys))
    step = sharding.seed_vmap(chunk, mesh, in_axes=(0, None))
    n = jnp.int32(num_envs)
    t0 = time.perf_counter()
    state, _ = jax.block_until_ready(step(state, n))     # compile + the chunk that fills
    first = time.perf_counter() - t0                     # the buffer (updates start)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, _ = jax.block_until_ready(step(state, n))
        times.append(time.perf_counter() - t0)
    env_steps = (num_envs + eval_episodes) * dcfg.steps_per_episode
    return first, sorted(times)[len(times) // 2], seeds * env_steps


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--devices", default="1,2,4,8")
    p.add_argument("--seeds", type=int, default=8, help="total seeds (strong scaling)")
    p.add_argument("--seeds-per-device", type=int, help="weak scaling: n * this seeds")
    p.add_argument("--what", default="extract,downstream")
    p.add_argument("--preset", default="antmaze-large", help="extraction preset")
    p.add_argument("--extract-steps", type=int, default=1000)
    p.add_argument("--data-size", type=int, default=1_000_000)
    p.add_argument("--task", default="antmaze-large", help="downstream task")
    p.add_argument("--envs", type=int, default=256, help="downstream envs per seed")
    p.add_argument("--eval-episodes", type=int, default=32)
    p.add_argument("--episode-length", type=int, default=None)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--tag", default="", help="suffix of the JSON file name")
    p.add_argument("--quick", action="store_true",
                   help="CPU smoke: pointmaze-medium, tiny sizes, 4 seeds")
    args = p.parse_args()
    if args.quick:
        args.preset = args.task = "pointmaze-medium"
        args.extract_steps, args.data_size, args.envs, args.eval_episodes = 20, 20_000, 4, 4
        args.episode_length, args.repeats, args.seeds = 30, 2, 4
    nets = TINY_NETS if args.quick else {}
    available = jax.local_device_count()
    counts = [n for n in (int(x) for x in args.devices.split(",")) if n <= available]
    rows = []
    for what in args.what.split(","):
        base = None
        for n in counts:
            seeds = args.seeds_per_device * n if args.seeds_per_device else args.seeds
            if seeds % n:
                print(f"skip {what} on {n} devices: {seeds} seeds do not split evenly")
                continue
            mesh = sharding.seed_mesh(n) if n > 1 else None
            if what == "extract":
                first, t, seed_steps = extract_rate(args.preset, seeds, mesh,
                                                    args.extract_steps, args.data_size,
                                                    args.repeats, nets)
            else:
                first, t, seed_steps = downstream_rate(args.task, seeds, mesh, args.envs,
                                                       args.eval_episodes,
                                                       args.episode_length, args.repeats,
                                                       nets)
            rate = seed_steps / t
            base = base or rate
            eff = rate / base / n      # strong: speedup / n; weak: per-device rate / 1's
            rows.append({"what": what, "devices": n, "seeds": seeds,
                         "seed_steps_per_s": rate, "call_s": t, "first_call_s": first,
                         "speedup": rate / base, "scaling_efficiency": eff})
    write_results("sharded_sweep_speed" + (f"_{args.tag}" if args.tag else ""), rows,
                  {"mode": "weak" if args.seeds_per_device else "strong",
                   "local_devices": available, "preset": args.preset, "task": args.task,
                   "extract_steps": args.extract_steps, "envs": args.envs,
                   "quick": args.quick})


if __name__ == "__main__":
    main()
