"""`python -m dcsl_jax {extract,downstream,data,paper}`: the command line behind `make extract`,
`make downstream`, `make data` and `make paper` (`paper` is dcsl_jax/paper/cli.py's own).

Errors a user can fix (bad dataset file, occupied run directory, unknown preset) are
printed as one line `error: ...` with exit code 2; nothing is overwritten. Warnings (a
skipped unreadable checkpoint, dropped short episodes) are one line `warning: ...`.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dcsl_jax.config import DEFAULT_PRESET, PRESETS
from dcsl_jax.overrides import parse_override
from dcsl_jax.extraction.methods import DEFAULT_METHOD, METHODS, get_method
from dcsl_jax.presets import get_config
from dcsl_jax.tasks import BACKENDS


def _devices(text: str):
    if text == "all":
        return "all"
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--devices expects 'all' or a count, got {text!r}")
    if n < 1:
        raise argparse.ArgumentTypeError(f"--devices expects 'all' or a count >= 1, got {n}")
    return n


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m dcsl_jax",
                                description="DCSL skill extraction in JAX")
    sub = p.add_subparsers(dest="command", required=True)
    presets = sorted(PRESETS)

    ex = sub.add_parser("extract", help="learn skills and relabel their lengths")
    ex.add_argument("--env", default=DEFAULT_PRESET, choices=presets, help="preset")
    _method_option(ex)
    ex.add_argument("--steps", type=int, help="training steps, train.steps (preset: 100000)")
    ex.add_argument("--seed", type=int, default=0, help="seed (first seed of a sweep)")
    ex.add_argument("--seeds", type=int, default=1,
                    help="seeds seed..seed+n-1 in one vmapped program sharing the dataset "
                         "(per-seed results in <run>/seed_<s>/)")
    ex.add_argument("--devices", type=_devices,
                    help="split the seeds over 'all' local devices or N of them (seeds "
                         "must be a multiple; default: one device)")
    ex.add_argument("--run", type=Path, help="run directory (default runs/<env>-s<seed>, "
                    "a sweep runs/<env>-s<first>-<last>)")
    ex.add_argument("--dataset", type=Path,
                    help="a D4RL .hdf5 file or Minari dataset folder (default: the preset's "
                         "generated dataset, made on first use)")
    ex.add_argument("--data-dir", type=Path, help="cache for generated datasets")
    ex.add_argument("--resume", action="store_true", help="continue from the latest checkpoint")
    ex.add_argument("--set", type=parse_override, action="append", default=[], metavar="KEY=VALUE",
                    help="override any Config field by its group, e.g. --set relabel.eps=5.0 "
                         "--set relabel.use_relabel=False --set model.hidden=64")
    ex.add_argument("--no-progress", action="store_true")

    dn = sub.add_parser("downstream", help="train a skill-level agent (SAC or CEM) with the "
                        "extracted skills; runs the extraction first if none is named")
    dn.add_argument("--env", default=DEFAULT_PRESET, choices=presets, help="task / preset")
    _method_option(dn)
    dn.add_argument("--agent", default="sac", help="sac | cem")
    dn.add_argument("--seeds", type=int, default=1, help="seeds in one vmapped program")
    dn.add_argument("--seed", type=int, default=0, help="first seed (seeds seed..seed+n-1)")
    dn.add_argument("--devices", type=_devices,
                    help="split the seeds over 'all' local devices or N of them (seeds "
                         "must be a multiple; default: one device)")
    dn.add_argument("--episodes", type=int, help="episodes per seed (paper: 4000)")
    dn.add_argument("--num-envs", type=int, help="episodes rolled out at once (default 16)")
    dn.add_argument("--backend", choices=BACKENDS, help="env physics (default mjx)")
    dn.add_argument("--env-workers", type=int, default=0,
                    help="plain-MuJoCo envs (kitchen, --backend mujoco): step them in this "
                         "many processes (default 0: in this process; same results)")
    dn.add_argument("--run", type=Path, help="run directory (default runs/<env>-<agent>)")
    dn.add_argument("--extract-run", type=Path,
                    help="extraction run whose skills to use (default: run the extraction "
                         "first, into <run>/extract)")
    dn.add_argument("--extract-step", type=int, metavar="N",
                    help="use checkpoint N of --extract-run (an unfinished extraction is "
                         "refused without this or --allow-partial)")
    dn.add_argument("--allow-partial", action="store_true",
                    help="use the newest checkpoint of an unfinished --extract-run")
    dn.add_argument("--extract-steps", type=int, help="steps of that extraction (preset: 100000)")
    dn.add_argument("--dataset", type=Path, help="dataset of that extraction")
    dn.add_argument("--data-dir", type=Path, help="cache for generated datasets")
    dn.add_argument("--resume", action="store_true")
    dn.add_argument("--set", type=parse_override, action="append", default=[], metavar="KEY=VALUE",
                    help="override a downstream setting, e.g. --set updates_per_episode=4 "
                         "--set sac.target_kl=2.0 --set cem.num_samples=256 --set model.batch_size=128")
    dn.add_argument("--extract-set", type=parse_override, action="append", default=[],
                    metavar="KEY=VALUE", help="override an extraction Config field "
                                              "(group.field, as extract --set)")
    dn.add_argument("--no-progress", action="store_true")

    da = sub.add_parser("data", help="generate (or find cached) the preset's offline dataset")
    da.add_argument("--env", default=DEFAULT_PRESET, choices=presets)
    da.add_argument("--episodes", type=int, help="episodes (default: the generator's)")
    da.add_argument("--seed", type=int, default=0)
    da.add_argument("--data-dir", type=Path)
    da.add_argument("--backend", choices=BACKENDS,
                    help="simulator: plain MuJoCo on the CPU (default) or batched MJX "
                         "(antmaze; the GPU path, cached under its own file name)")
    da.add_argument("--no-progress", action="store_true")

    sub.add_parser("paper", add_help=False, help="the paper pipeline: rows, tables, figures "
                   "(python -m dcsl_jax paper --help)")
    return p


# --- methods (extraction/methods.py): --method, and where a method's runs go -------------
def _method_option(parser) -> None:
    rows = "; ".join(f"{name}: {m.summary}" for name, m in METHODS.items())
    parser.add_argument("--method", default=DEFAULT_METHOD, choices=list(METHODS),
                        metavar="METHOD", help=f"a row of dcsl_jax/extraction/methods.py "
                                               f"(default {DEFAULT_METHOD}). {rows}")


def _run_name(env: str, method: str) -> str:
    """runs/<env>-... (DCSL) or runs/<env>-<method>-... (any other method)."""
    return env if method == DEFAULT_METHOD else f"{env}-{method}"
# --- end methods ----------------------------------------------------------------------


def _extract(args) -> int:
    from dcsl_jax.extraction.artifacts import format_summary
    from dcsl_jax.extraction.stage import extract
    overrides = dict(args.set)
    if args.steps is not None:
        overrides["train.steps"] = args.steps
    cfg = get_config(args.env, method=args.method, **{**overrides, "train.seed": args.seed})
    last = f"-{cfg.train.seed + args.seeds - 1}" if args.seeds > 1 else ""
    name = _run_name(cfg.data.env, args.method)
    run_dir = args.run or Path("runs") / f"{name}-s{cfg.train.seed}{last}"
    _, summary = extract(cfg, run_dir, seeds=args.seeds, devices=args.devices,
                         dataset_path=args.dataset, data_dir=args.data_dir,
                         resume=args.resume, progress=not args.no_progress)
    print(format_summary(summary))
    return 0


def _downstream(args) -> int:
    from dcsl_jax.agents.config import downstream_config
    from dcsl_jax.agents.stage import downstream, format_summary
    overrides = dict(args.set)
    for key, value in (("seeds", args.seeds), ("seed", args.seed), ("agent", args.agent),
                       ("episodes", args.episodes), ("num_envs", args.num_envs),
                       ("backend", args.backend), ("devices", args.devices)):
        if value is not None:
            overrides.setdefault(key, value)
    overrides.update(get_method(args.method).downstream)   # what the method fixes (BC)
    dcfg = downstream_config(args.env, overrides)
    extract_overrides = dict(args.extract_set)
    if args.extract_steps is not None:
        extract_overrides["train.steps"] = args.extract_steps
    extract_cfg = get_config(args.env, method=args.method,
                             **{**extract_overrides, "train.seed": args.seed})
    run_dir = args.run or Path("runs") / f"{_run_name(args.env, args.method)}-{dcfg.agent}"
    _, summary = downstream(dcfg, run_dir, extract_run=args.extract_run,
                            extract_step=args.extract_step, allow_partial=args.allow_partial,
                            extract_cfg=extract_cfg, dataset_path=args.dataset,
                            data_dir=args.data_dir, resume=args.resume,
                            progress=not args.no_progress, env_workers=args.env_workers)
    print(format_summary(summary))
    return 0


def _data(args) -> int:
    from dcsl_jax.data.generate import ensure_dataset
    cfg = get_config(args.env)
    if cfg.data.generator is None:
        raise ValueError(f"preset {cfg.data.env} has no offline generator; bring your own file")
    path = ensure_dataset(cfg.data.generator, args.data_dir, episodes=args.episodes,
                          seed=args.seed, progress=not args.no_progress, backend=args.backend)
    print(path)
    return 0


def _one_line_warning(message, category, filename, lineno, file=None, line=None):
    print(f"warning: {message}", file=file or sys.stderr)


def main(argv=None) -> int:
    import warnings
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["paper"]:          # its own commands, each its module's arguments
        from dcsl_jax.paper.cli import main as paper_main
        return paper_main(argv[1:])
    args = _parser().parse_args(argv)
    from dcsl_jax.data.errors import DatasetError
    from dcsl_jax.runner import RunDirError
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _one_line_warning   # a warning is one line, as an error
            return {"extract": _extract, "data": _data,
                    "downstream": _downstream}[args.command](args)
    except (DatasetError, RunDirError, ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: the last completed chunk is checkpointed; rerun with --resume",
              file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
