"""What the reliability battery shares: the CLI run in this process, tiny settings, data
files, and a snapshot of a folder to show that nothing in it changed."""
from pathlib import Path

from dcsl_jax import cli
from dcsl_jax.data.d4rl import write_d4rl
from tests.helpers import TINY, random_arrays

RUN = {"train.steps": 20, "train.scan_steps": 5, "relabel.relabel_every": 10, "train.checkpoint_every": 10}   # saves 10, 20


def main(capsys, *argv):
    """(exit code, stdout, stderr) of `python -m dcsl_jax *argv`, run in this process (its
    compiled programs are shared with the other tests)."""
    capsys.readouterr()
    code = cli.main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def tiny_sets(**extra) -> list:
    """--set key=value for the tiny extraction settings (tests/helpers.py TINY + RUN)."""
    sets = []
    for key, value in {**TINY, **RUN, **extra}.items():
        sets += ["--set", f"{key}={value!r}"]
    return sets


def data_file(path: Path, seed: int = 0, **kw) -> Path:
    """A D4RL file of random-walk episodes (tests/helpers.py random_arrays)."""
    return write_d4rl(path, random_arrays(seed, **kw), {})


def snapshot(folder: Path) -> dict:
    """{relative path: (size, mtime_ns)} of every file under `folder`."""
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(Path(folder).rglob("*")) if p.is_file()}


def one_line(err: str, prefix: str = "error: ") -> bool:
    """stderr is exactly one line starting with `prefix` (no traceback)."""
    return err.startswith(prefix) and err.count("\n") == 1 and "Traceback" not in err
