"""`python -m dcsl_jax paper <command> ...`: one command per pipeline module, each taking
the arguments of that module's `main` (`paper <command> --help` lists them).

An error a user can fix (a missing results folder, a skills archive of another config)
is one line `error: ...` with exit code 2, as in dcsl_jax/cli.py.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# command -> (module under dcsl_jax.paper, what it does)
COMMANDS = {
    "row": ("row", "one paper row: every method's extraction and all its downstream cells "
                   "as one population, resumable (make paper)"),
    "task": ("task", "one paper cell: `row` with one method"),
    "tables": ("tables", "Tables 1-3 and Figs. 4, 6, 7 from the rows' result files "
                         "(docs/paper_tables.md)"),
    "results": ("results", "docs/results.md's tables and figures from `sweep` runs"),
    "sweep": ("sweep", "the seed sweeps behind docs/results.md"),
    "baselines": ("baselines", "every method on one CPU-sized budget (docs/baselines.md)"),
    "skill-usage": ("skill_usage", "Fig. 6: the skills a trained policy picks along episodes"),
    "random-skills": ("random_skills", "Fig. 5: where random skills lead, per method"),
}


def parser() -> argparse.ArgumentParser:
    """The command list (for --help and a bad command); each command parses its own rest."""
    p = argparse.ArgumentParser(prog="python -m dcsl_jax paper",
                                description="the paper pipeline on our generated data")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (_, summary) in COMMANDS.items():
        sub.add_parser(name, help=summary, add_help=False)
    return p


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in COMMANDS:
        parser().parse_args(argv[:1])      # --help, or argparse's error naming the commands
        return 2
    from dcsl_jax.data.errors import DatasetError
    from dcsl_jax.runner import RunDirError
    module = importlib.import_module(f"dcsl_jax.paper.{COMMANDS[argv[0]][0]}")
    try:
        return module.main(argv[1:])
    except SystemExit as stop:
        if isinstance(stop.code, str):     # a module's `raise SystemExit("error: ...")`
            print(stop.code if stop.code.startswith("error:") else f"error: {stop.code}",
                  file=sys.stderr)
            return 2
        raise
    except (DatasetError, RunDirError, ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
