"""`python -m dcsl_jax {extract,data}`: the command line behind `make extract` / `make data`.

Errors a user can fix (bad dataset file, occupied run directory, unknown preset) are
printed as one line `error: ...` with exit code 2; nothing is overwritten.
"""
from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

from dcsl_jax.config import DEFAULT_PRESET, PRESETS, get_config
from dcsl_jax.tasks import BACKENDS


def _override(text: str):
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--set expects key=value, got {text!r}")
    key, raw = text.split("=", 1)
    try:
        value = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        value = raw
    if isinstance(value, list):
        value = tuple(value)
    return key.strip(), value


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m dcsl_jax",
                                description="DCSL skill extraction in JAX")
    sub = p.add_subparsers(dest="command", required=True)
    presets = sorted(PRESETS)

    ex = sub.add_parser("extract", help="learn skills and relabel their lengths")
    ex.add_argument("--env", default=DEFAULT_PRESET, choices=presets, help="preset")
    ex.add_argument("--steps", type=int, help="training steps (preset: 100000)")
    ex.add_argument("--seed", type=int, default=0)
    ex.add_argument("--run", type=Path, help="run directory (default runs/<env>-s<seed>)")
    ex.add_argument("--dataset", type=Path,
                    help="a D4RL .hdf5 file or Minari dataset folder (default: the preset's "
                         "generated dataset, made on first use)")
    ex.add_argument("--data-dir", type=Path, help="cache for generated datasets")
    ex.add_argument("--resume", action="store_true", help="continue from the latest checkpoint")
    ex.add_argument("--set", type=_override, action="append", default=[], metavar="KEY=VALUE",
                    help="override any Config field, e.g. --set eps=5.0 --set use_relabel=False")
    ex.add_argument("--no-progress", action="store_true")

    da = sub.add_parser("data", help="generate (or find cached) the preset's offline dataset")
    da.add_argument("--env", default=DEFAULT_PRESET, choices=presets)
    da.add_argument("--episodes", type=int, help="episodes (default: the generator's)")
    da.add_argument("--seed", type=int, default=0)
    da.add_argument("--data-dir", type=Path)
    da.add_argument("--backend", choices=BACKENDS,
                    help="simulator: plain MuJoCo on the CPU (default) or batched MJX "
                         "(antmaze; the GPU path, cached under its own file name)")
    da.add_argument("--no-progress", action="store_true")
    return p


def _extract(args) -> int:
    from dcsl_jax.extract import extract, format_summary
    overrides = dict(args.set)
    if args.steps is not None:
        overrides["steps"] = args.steps
    cfg = get_config(args.env, seed=args.seed, **overrides)
    run_dir = args.run or Path("runs") / f"{cfg.env}-s{cfg.seed}"
    _, summary = extract(cfg, run_dir, dataset_path=args.dataset, data_dir=args.data_dir,
                         resume=args.resume, progress=not args.no_progress)
    print(format_summary(summary))
    return 0


def _data(args) -> int:
    from dcsl_jax.data.generate import ensure_dataset
    cfg = get_config(args.env)
    if cfg.generator is None:
        raise ValueError(f"preset {cfg.env} has no offline generator; bring your own file")
    path = ensure_dataset(cfg.generator, args.data_dir, episodes=args.episodes,
                          seed=args.seed, progress=not args.no_progress, backend=args.backend)
    print(path)
    return 0


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    from dcsl_jax.data.errors import DatasetError
    from dcsl_jax.runner import RunDirError
    try:
        return {"extract": _extract, "data": _data}[args.command](args)
    except (DatasetError, RunDirError, ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: the last completed chunk is checkpointed; rerun with --resume",
              file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
