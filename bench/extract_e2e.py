"""End-to-end `make extract` wall time from an empty cache, split into its phases.

    python bench/extract_e2e.py --env antmaze-large --backend mjx          # GPU (issue #14)
    python bench/extract_e2e.py --env antmaze-large --steps 300 --episodes 20   # CPU, short

Runs `python -m dcsl_jax extract` (what `make extract` runs) in a subprocess with a fresh
data directory and run directory (no dataset cache; the CLI keeps no XLA compile cache), and
splits the wall time with what the run leaves behind:

  generation  process start -> the dataset file appears (the generator writes it atomically,
              so its mtime is the end of generation)
  training    the last `wall_s` of metrics.csv (the runner's clock: first chunk incl.
              compile, every chunk, every relabel)
  other       the rest: interpreter + jax import, dataset load to the device, the final
              artifacts (plots, summary), checkpoint flushes

With `--steps` below the preset's 100k (a CPU run), the row also extrapolates training to
100k steps at the median steps/s of the timed chunks (labelled "extrapolated"; relabels
beyond the ones the short run did are not in it).
"""
from __future__ import annotations

import argparse
import csv
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import write_results  # noqa: E402

PAPER_STEPS = 100_000


def phases(start: float, end: float, data_dir: Path, run_dir: Path) -> dict:
    files = sorted(data_dir.glob("*.hdf5"))
    generated = files[0].stat().st_mtime if files else start
    with (run_dir / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    training = float(rows[-1]["wall_s"])
    rates = [float(r["steps_per_s"]) for r in rows[1:]] or [float(rows[-1]["steps_per_s"])]
    summary = json.loads((run_dir / "summary.json").read_text())
    return {"total_s": end - start, "generation_s": generated - start, "training_s": training,
            "other_s": (end - start) - (generated - start) - training,
            "steps": int(float(rows[-1]["step"])), "steps_per_s": statistics.median(rates),
            "first_chunk_s": summary.get("first_chunk_s"), "device": summary.get("device"),
            "H_mean": summary["lengths"]["H_mean"], "dataset_size": summary["dataset_size"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="antmaze-large")
    ap.add_argument("--backend", default="mujoco", choices=("mujoco", "mjx"),
                    help="generator simulator (mjx: batched MJX, the GPU path)")
    ap.add_argument("--steps", type=int, help="training steps (default: the preset's 100k)")
    ap.add_argument("--episodes", type=int, help="generated episodes (default: the generator's)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--keep", type=Path, help="keep the run directory here")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="dcsl_e2e_"))
    data_dir, run_dir = work / "data", args.keep or work / "run"
    cmd = [sys.executable, "-m", "dcsl_jax", "extract", "--env", args.env, "--no-progress",
           "--data-dir", str(data_dir), "--run", str(run_dir),
           "--set", f"data.generator_backend={args.backend}"]
    if args.steps:
        cmd += ["--steps", str(args.steps)]
    if args.episodes:
        cmd += ["--set", f"data.generator_episodes={args.episodes}"]
    for item in args.set:
        cmd += ["--set", item]
    print("$", " ".join(cmd), flush=True)
    start = time.time()
    done = subprocess.run(cmd, cwd=Path(__file__).resolve().parents[1])
    end = time.time()
    if done.returncode != 0:
        print(f"extract failed with exit code {done.returncode}", file=sys.stderr)
        return done.returncode
    row = {"env": args.env, "generator": args.backend, **phases(start, end, data_dir, run_dir)}
    if row["steps"] < PAPER_STEPS:
        row["training_100k_s_extrapolated"] = row["training_s"] + \
            (PAPER_STEPS - row["steps"]) / row["steps_per_s"]
        row["total_100k_s_extrapolated"] = row["total_s"] - row["training_s"] + \
            row["training_100k_s_extrapolated"]
    write_results(f"extract_e2e_{args.env}_{args.backend}", [row],
                  {"command": " ".join(cmd[1:]), "episodes": args.episodes})
    return 0


if __name__ == "__main__":
    sys.exit(main())
