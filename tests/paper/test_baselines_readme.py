"""The "Baselines and ablations" commands of docs/usage.md (the README's full version):
every method has one, and each runs
(`make -n` gives the command line the Makefile builds; the test runs it through the CLI
with its budget shrunk to seconds: the later flags win)."""
import json
import os
import re
import shlex
import subprocess
from pathlib import Path

import pytest

from dcsl_jax import cli
from dcsl_jax.data.d4rl import write_d4rl
from dcsl_jax.extraction.methods import METHODS
from tests.helpers import random_arrays

from dcsl_jax.paper import baselines as baselines_table

ROOT = Path(__file__).resolve().parents[2]

# the budget of `paper baselines --quick`: seconds per command
SHRINK_EXTRACT = {k: v for k, v in baselines_table.QUICK_EXTRACT.items() if k != "train.steps"}


def readme_commands() -> list[str]:
    text = (ROOT / "docs" / "usage.md").read_text()
    section = text.split("## Baselines and ablations", 1)[1].split("\n## ", 1)[0]
    block = section.split("```bash", 1)[1].split("```", 1)[0]
    return [line.split("#")[0].strip() for line in block.splitlines() if line.startswith("make ")]


def cli_args(make_line: str) -> list[str]:
    """The `python -m dcsl_jax ...` arguments `make -n` prints for a README line."""
    # under `make test` the environment carries MAKELEVEL/MAKEFLAGS: a sub-make would print
    # "Entering/Leaving directory" lines, so the line that runs the CLI is looked for
    env = {k: v for k, v in os.environ.items() if k not in ("MAKELEVEL", "MAKEFLAGS", "MFLAGS")}
    out = subprocess.run(["make", "-n", "--no-print-directory", *shlex.split(make_line)[1:]],
                         cwd=ROOT, text=True, capture_output=True, check=True, env=env).stdout
    lines = [l for l in out.replace("\\\n", " ").splitlines() if "-m dcsl_jax" in l]
    assert len(lines) == 1, out
    return shlex.split(lines[0].split("-m dcsl_jax", 1)[1])


def test_every_method_has_a_readme_command():
    methods = {re.search(r"METHOD=(\S+)", line).group(1) for line in readme_commands()}
    assert methods == set(METHODS)
    agents = {(re.search(r"METHOD=(\S+)", l).group(1), "AGENT=cem" in l) for l in readme_commands()}
    assert {("skimo", True), ("dcsl", True), ("skimo", False)} <= agents


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_d4rl(tmp_path_factory.mktemp("data") / "tiny.hdf5",
                      random_arrays(0, n=480, episode_lengths=[240, 240]), {})


# the commands of the distinct skill models and agents; the remaining ablation rows differ
# from dcsl-k10 / dcsl-eps-m30 only in Config values (test_every_method_... builds them)
RUN = ("spirl", "skimo", "skimo cem", "dcsl cem", "bc", "dcsl-norelabel", "dcsl-nosim",
       "dcsl-k10", "dcsl-eps-m30", "extract spirl")


def _line(which: str) -> str:
    parts = which.split()
    kind, method = ("extract", parts[1]) if parts[0] == "extract" else ("downstream", parts[0])
    agent = len(parts) > 1 and parts[0] != "extract"
    for line in readme_commands():
        if (line.startswith(f"make {kind} ") and f"METHOD={method} " in line + " "
                and ("AGENT=cem" in line) == agent):
            return line
    raise AssertionError(f"no README command for {which}")


@pytest.mark.parametrize("which", RUN)
def test_a_readme_command_runs(which, data, tmp_path, capsys):
    args = cli_args(_line(which))
    run = tmp_path / "run"
    shrink = ["--run", str(run), "--dataset", str(data), "--no-progress"]
    if args[0] == "extract":
        shrink += ["--steps", "10", *sum((["--set", f"{k}={v}"] for k, v in
                                         SHRINK_EXTRACT.items()), [])]
        assert cli.main(args + shrink) == 0
        saved = json.loads((run / "config.json").read_text())
    else:
        shrink += ["--extract-steps", "10", "--backend", "mujoco",
                   *sum((["--extract-set", f"{k}={v}"] for k, v in SHRINK_EXTRACT.items()), []),
                   *sum((["--set", f"{k}={v}"] for k, v in
                         baselines_table.QUICK_DOWNSTREAM.items()), [])]
        assert cli.main(args + shrink) == 0
        saved = json.loads((run / "extract" / "config.json").read_text())
        summary = json.loads((run / "summary.json").read_text())
        assert set(summary["references"]) == {"prior", "random"}
    assert saved["method"] == args[args.index("--method") + 1]
    printed = capsys.readouterr().out
    assert ("skill length H" if args[0] == "extract" else "reference prior") in printed
