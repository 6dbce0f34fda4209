"""Checkpoints that cannot be read, and runs killed at any point.

A damaged newest checkpoint (a truncated data file, a deleted manifest, a deleted step
folder) is skipped with one warning naming it and moved aside; the run resumes from the
newest one that reads and ends as an uninterrupted run does. When none reads: one error
line, exit 2, nothing changed. `kill -9` of an extraction, then `--resume`: the same
parameters as an uninterrupted run."""
import os
import shutil
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest

from dcsl_jax.checkpoint import load_tree
from dcsl_jax.runner import RunDirError, Stage, run
from tests.helpers import leaves_equal
from tests.reliability.common import data_file, main, one_line, snapshot, tiny_sets

ROOT = Path(__file__).resolve().parents[2]


def truncate_data(step_dir: Path) -> None:
    """The repro: cut the largest array file of the checkpoint to 1000 bytes."""
    files = sorted((step_dir / "state" / "ocdbt.process_0" / "d").iterdir(),
                   key=lambda f: f.stat().st_size)
    os.truncate(files[-1], 1000)


def delete_manifest(step_dir: Path) -> None:
    (step_dir / "state" / "manifest.ocdbt").unlink()


DAMAGE = {"truncated data": truncate_data, "deleted manifest": delete_manifest,
          "deleted folder": shutil.rmtree}


def _stage(total=6):
    """A counting stage whose state carries a 64 x 64 random array (incompressible, so
    Orbax writes it to a data file of its own)."""
    def advance(state, n):
        return {"done": state["done"] + n, "w": state["w"] + n}, {"x": float(state["done"])}
    return Stage(name="count", config_json='{"a": 1}', total=total, chunk=2,
                 init=lambda: {"done": jnp.int32(0),
                               "w": jax.random.normal(jax.random.PRNGKey(0), (64, 64))},
                 advance=advance, count=lambda s: int(s["done"]), finish=lambda *a: {},
                 checkpoint_every=2)


@pytest.mark.parametrize("damage", list(DAMAGE))
def test_a_damaged_newest_checkpoint_is_skipped_with_one_warning(tmp_path, damage):
    full, _ = run(_stage(), tmp_path / "full", progress=False)
    shutil.copytree(tmp_path / "full", tmp_path / "cut")
    DAMAGE[damage](tmp_path / "cut" / "checkpoints" / "6")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        resumed, _ = run(_stage(), tmp_path / "cut", resume=True, progress=False)
    skipped = [str(w.message) for w in caught if "cannot read" in str(w.message)]
    assert leaves_equal(full, resumed)
    assert sorted(os.listdir(tmp_path / "cut" / "checkpoints")) == ["2", "4", "6"]
    assert leaves_equal(load_tree(tmp_path / "cut" / "checkpoints"), full)   # 6 saved again
    if damage == "deleted folder":      # Orbax lists no step 6: nothing to warn about
        assert skipped == []
        return
    assert len(skipped) == 1 and "checkpoints/6 (" in skipped[0], skipped
    assert "resuming from step 4" in skipped[0]
    assert (tmp_path / "cut" / "checkpoints_unreadable" / "6").is_dir()   # kept for the user


def test_no_readable_checkpoint_is_one_error_and_changes_nothing(tmp_path):
    run(_stage(), tmp_path / "run", progress=False)
    for step in ("2", "4", "6"):
        delete_manifest(tmp_path / "run" / "checkpoints" / step)
    before = snapshot(tmp_path / "run")
    with pytest.raises(RunDirError, match="no checkpoint can be read .*step 6: .*step 2: "):
        run(_stage(), tmp_path / "run", resume=True, progress=False)
    assert snapshot(tmp_path / "run") == before


# ----------------------------------------------------------------- the extraction CLI
KILL_STEPS = ["--steps", "60", *tiny_sets(**{"train.steps": 60, "relabel.relabel_every": 30})]


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished 60-step CLI extraction (saves every 10 steps, the last 3 kept)."""
    tmp = tmp_path_factory.mktemp("extract")
    data = data_file(tmp / "data.hdf5")
    argv = ["extract", "--dataset", data, "--no-progress", *KILL_STEPS]
    assert _main(argv + ["--run", tmp / "full"]) == 0
    return tmp, data, argv


def _main(argv):
    from dcsl_jax import cli
    return cli.main([str(a) for a in argv])


def test_cli_resumes_past_a_truncated_checkpoint_with_one_warning_line(finished, capsys,
                                                                       tmp_path):
    tmp, _, argv = finished
    cut = tmp_path / "cut"
    shutil.copytree(tmp / "full", cut)
    truncate_data(cut / "checkpoints" / "60")
    code, out, err = main(capsys, *argv, "--run", cut, "--resume")
    assert code == 0, err
    assert one_line(err, "warning: ") and "checkpoints/60" in err, err
    assert leaves_equal(load_tree(cut / "checkpoints")["params"],
                        load_tree(tmp / "full" / "checkpoints")["params"])


def test_cli_with_no_readable_checkpoint_is_one_error_line(finished, capsys, tmp_path):
    tmp, _, argv = finished
    cut = tmp_path / "cut"
    shutil.copytree(tmp / "full", cut)
    for step in os.listdir(cut / "checkpoints"):
        delete_manifest(cut / "checkpoints" / step)
    before = snapshot(cut)
    code, _, err = main(capsys, *argv, "--run", cut, "--resume")
    assert code == 2 and one_line(err) and "no checkpoint can be read" in err, err
    assert snapshot(cut) == before


def test_kill_9_then_resume_ends_as_the_uninterrupted_run(finished, tmp_path):
    """The extraction in its own process, killed with SIGKILL once a checkpoint past the
    first is on disk (an async save may be half written), then resumed."""
    tmp, _, argv = finished
    cut = tmp_path / "cut"
    proc = subprocess.Popen([sys.executable, "-m", "dcsl_jax", *map(str, argv), "--run",
                             str(cut)], cwd=ROOT, env={**os.environ},
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        steps = [int(p.name) for p in (cut / "checkpoints").glob("*") if p.name.isdigit()] \
            if (cut / "checkpoints").is_dir() else []
        if steps and max(steps) >= 20:
            break
        time.sleep(0.05)
    assert proc.poll() is None, proc.stderr.read().decode()[-2000:]   # still running
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    proc.stderr.close()
    assert _main(argv + ["--run", cut, "--resume"]) == 0
    assert leaves_equal(load_tree(cut / "checkpoints"), load_tree(tmp / "full" / "checkpoints"))
