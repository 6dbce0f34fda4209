"""CPU goal: pointmaze-medium, one seed, skill-prior SAC to a success rate above both
reference policies (prior-drawn, random skills) in <= 10 min on 2 cores, extraction
included. The task's own goal (start cell (1, 1), goal cell (6, 6), 600-step episodes).

    python bench/downstream_cpu.py [--episodes 1024] [--extract-steps 2000]

Short-budget settings (the paper's 100k extraction steps and 256-wide nets are a GPU job):
extraction 2000 steps with 64-wide nets, batch 128; SAC 1024 episodes, 16 envs,
4 updates per episode. Prints a table and writes JSON (bench/common.py).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from dcsl_jax.xla_flags import cpu_workaround  # noqa: E402

cpu_workaround()

from common import write_results  # noqa: E402


def main():
    from dcsl_jax.agents.config import DownstreamConfig
    from dcsl_jax.agents.stage import downstream, format_summary
    from dcsl_jax.presets import get_config
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=1024)
    p.add_argument("--extract-steps", type=int, default=2000)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    cfg = get_config("pointmaze-medium", model=dict(hidden=64, rep_hidden=32, state_latent=32), train=dict(steps=args.extract_steps, batch_size=128, scan_steps=250, checkpoint_every=args.extract_steps, seed=args.seed))
    dcfg = DownstreamConfig.for_task("pointmaze-medium", episodes=args.episodes, num_envs=16,
                                     eval_every=64, updates_per_episode=4, seed=args.seed)
    run = Path(tempfile.mkdtemp(prefix="dcsl_cpu_")) / "run"
    t0 = time.perf_counter()
    _, summary = downstream(dcfg, run, extract_cfg=cfg, progress=False)
    wall = time.perf_counter() - t0
    print(format_summary(summary))
    refs = summary["references"]
    write_results("downstream_cpu_pointmaze", [{
        "task": "pointmaze-medium", "episodes": args.episodes,
        "extract_steps": args.extract_steps, "wall_s": wall,
        "sac_success": summary["final"]["success"]["mean"],
        "sac_timesteps": summary["final"]["timesteps"]["mean"],
        "prior_success": refs["prior"]["success"], "random_success": refs["random"]["success"],
        "beats_both": summary["beats_references"]}])


if __name__ == "__main__":
    main()
