"""Time the antmaze generator and report its goal rate: plain MuJoCo (one process per
core) or batched MJX (``--backend mjx``, the GPU path; the time includes the compile).

Usage: python bench/generate_speed.py [--maze large] [--episodes 16] [--processes N]
       source tools/gpu/gpu_env.sh && python bench/generate_speed.py --backend mjx --episodes 1000
Extrapolates linearly to 1000 episodes (1M steps). Writes $OUT/generate_speed.json or
bench/results/generate_speed.json.
"""

import argparse
import json
import os
from pathlib import Path

from dcsl_jax.data.generate.antmaze import generate


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--maze", default="large")
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--processes", type=int, default=None)
    ap.add_argument("--backend", default="mujoco", choices=("mujoco", "mjx"))
    ap.add_argument("--batch", type=int, default=1000, help="MJX episodes per vmapped rollout")
    args = ap.parse_args()
    _, md = generate(episodes=args.episodes, seed=0, progress=True, maze=args.maze,
                     processes=args.processes, backend=args.backend, batch=args.batch)
    md["extrapolated_1M_steps_minutes"] = 1e6 / md["env_steps_per_second"] / 60
    print(json.dumps(md, indent=2))
    out = Path(os.environ["OUT"]) if os.environ.get("OUT") else Path(__file__).parent / "results"
    out.mkdir(parents=True, exist_ok=True)
    (out / f"generate_speed_{args.maze}_{args.backend}.json").write_text(json.dumps(md, indent=2))


if __name__ == "__main__":
    main()
