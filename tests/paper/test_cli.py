"""`python -m dcsl_jax paper`: its commands listed by --help, each reaching its module's
arguments, and bad input as one line `error: ...` with exit code 2."""
import subprocess
import sys
from pathlib import Path

import pytest

from dcsl_jax import cli
from dcsl_jax.paper import cli as paper_cli
from tests.xla_cache import SUBPROCESS_ENV

ROOT = Path(__file__).resolve().parents[2]


def test_paper_help_lists_every_command():
    out = subprocess.run([sys.executable, "-m", "dcsl_jax", "paper", "--help"], cwd=ROOT,
                         text=True, capture_output=True, timeout=300,
                         env={"JAX_PLATFORMS": "cpu", "PATH": "/usr/bin:/bin", "HOME": "/tmp",
                              **SUBPROCESS_ENV})
    assert out.returncode == 0, out.stderr
    listed = out.stdout.split("options:")[0]
    assert set(paper_cli.COMMANDS) == {"row", "task", "tables", "results", "sweep",
                                       "baselines", "skill-usage", "random-skills"}
    assert all(name in listed for name in paper_cli.COMMANDS)


def test_the_top_command_line_names_paper(capsys):
    with pytest.raises(SystemExit) as stop:
        cli.main(["--help"])
    assert stop.value.code == 0 and "paper" in capsys.readouterr().out


def test_a_command_reaches_its_modules_arguments(capsys):
    assert cli.main(["paper", "tables", "--rows"]) == 0
    rows = capsys.readouterr().out.split()
    assert "pickplace-rp:sac" in rows and all(r.count(":") == 1 for r in rows)


@pytest.mark.parametrize("command", sorted(paper_cli.COMMANDS))
def test_each_commands_help_names_the_command_line_it_is_run_by(command, capsys):
    with pytest.raises(SystemExit):
        cli.main(["paper", command, "--help"])
    assert capsys.readouterr().out.startswith(f"usage: python -m dcsl_jax paper {command} ")


def test_a_missing_results_folder_is_one_error_line(tmp_path, capsys):
    assert cli.main(["paper", "tables", str(tmp_path / "none"),
                     "--out", str(tmp_path / "t.md")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "none" in err[0]
    assert not (tmp_path / "t.md").exists()


def test_a_modules_stop_message_becomes_one_error_line(monkeypatch, capsys):
    from dcsl_jax.paper import tables

    def refuse(argv):
        raise SystemExit(f"skills archive of another config: {argv}")
    monkeypatch.setattr(tables, "main", refuse)
    assert cli.main(["paper", "tables", "x"]) == 2
    assert capsys.readouterr().err == "error: skills archive of another config: ['x']\n"


def test_an_unknown_command_is_refused_naming_the_commands(capsys):
    with pytest.raises(SystemExit) as stop:
        cli.main(["paper", "rows"])
    assert stop.value.code == 2 and "invalid choice" in capsys.readouterr().err
