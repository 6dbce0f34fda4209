"""The command line: a tiny end-to-end extract on a real HDF5 file, and clear errors."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

from dcsl_jax.config import PRESETS
from dcsl_jax.presets import get_config
from dcsl_jax.data.d4rl import write_d4rl
from tests.helpers import TINY, random_arrays
from tests.xla_cache import SUBPROCESS_ENV

ROOT = Path(__file__).resolve().parents[1]


def _cli(*args, cwd=ROOT):
    """The CLI in a clean env, but for the suite's XLA cache and LLVM level (SUBPROCESS_ENV)."""
    return subprocess.run([sys.executable, "-m", "dcsl_jax", *args], cwd=cwd, text=True,
                          capture_output=True, env={"JAX_PLATFORMS": "cpu", "MPLBACKEND": "Agg",
                                                    "PATH": "/usr/bin:/bin", "HOME": "/tmp",
                                                    **SUBPROCESS_ENV},
                          timeout=600)


def _tiny_sets(**extra):
    sets = []
    for k, v in {**TINY, **extra}.items():
        sets += ["--set", f"{k}={v!r}"]
    return sets


def test_extract_cli_end_to_end(tmp_path):
    data = write_d4rl(tmp_path / "mine.hdf5", random_arrays(0, n=400, episode_lengths=[200, 200]), {})
    run = tmp_path / "run"
    out = _cli("extract", "--dataset", str(data), "--run", str(run), "--steps", "10",
               "--no-progress", *_tiny_sets(**{"train.steps": 10}))
    assert out.returncode == 0, out.stderr
    assert "skill length H" in out.stdout
    for name in ("config.json", "metrics.csv", "skill_lengths.png", "summary.txt"):
        assert (run / name).exists(), name
    again = _cli("extract", "--dataset", str(data), "--run", str(run), "--steps", "10",
                 "--no-progress", *_tiny_sets(**{"train.steps": 10}))
    assert again.returncode == 2 and "already holds a run" in again.stderr


def test_extract_cli_bad_dataset_is_one_clear_error(tmp_path):
    bad = tmp_path / "broken.hdf5"
    bad.write_bytes(b"not an hdf5 file")
    out = _cli("extract", "--dataset", str(bad), "--run", str(tmp_path / "r"), "--no-progress")
    assert out.returncode == 2
    assert out.stderr.startswith("error: ") and str(bad) in out.stderr
    assert "Traceback" not in out.stderr
    assert bad.read_bytes() == b"not an hdf5 file" and not (tmp_path / "r" / "metrics.csv").exists()


def test_extract_cli_truncated_dataset_is_one_clear_error(tmp_path):
    data = write_d4rl(tmp_path / "cut.hdf5", random_arrays(0, n=300), {})
    os.truncate(data, os.path.getsize(data) // 2)  # e.g. an interrupted copy
    out = _cli("extract", "--dataset", str(data), "--run", str(tmp_path / "r"), "--no-progress")
    assert out.returncode == 2, out.stderr
    assert out.stderr.startswith(f"error: {data}: unreadable HDF5 file")
    assert out.stderr.count("\n") == 1 and "Traceback" not in out.stderr


def test_wrong_dims_for_preset_is_rejected(tmp_path):
    data = write_d4rl(tmp_path / "ant.hdf5", random_arrays(0, n=300, obs_dim=7), {})
    out = _cli("extract", "--env", "pointmaze-medium", "--dataset", str(data),
               "--run", str(tmp_path / "r"), "--no-progress")
    assert out.returncode == 2 and str(data) in out.stderr


def test_presets_follow_the_paper_table():
    for name in PRESETS:
        cfg = get_config(name)
        assert (cfg.train.steps, cfg.relabel.init_length, cfg.relabel.relabel_every, cfg.relabel.eps, cfg.relabel.delta_min,
                cfg.relabel.delta_max) == (100_000, 10, 20_000, 0.0, 4, 30)
        assert (cfg.loss.lambda_bc, cfg.loss.lambda_sp, cfg.loss.lambda_cl, cfg.loss.lambda_re, cfg.loss.lambda_st) == (2, 1, 1, 1, 2)
        assert cfg.train.lr == 3e-4
    assert get_config("antmaze-large").model.skill_dim == 5 and get_config("kitchen").model.skill_dim == 5
    assert get_config("pickplace-rp").model.skill_dim == 2 and get_config("pickplace-me").train.batch_size == 128
    assert get_config("antmaze-medium").data.termination_threshold == 0.5
    assert get_config("kitchen").data.termination_threshold == 0.1 and get_config("kitchen").data.obs_slice == 30
    assert get_config("pickplace-mr").data.termination_dims == (0, 1, 2, 3)


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="delta_min"):
        get_config(relabel=dict(delta_min=12, init_length=10))
    with pytest.raises(ValueError, match="unknown Config field"):
        get_config(bogus=1)
    with pytest.raises(ValueError, match="unknown preset"):
        get_config("antmaze-huge")


def test_data_cli_refuses_mjx_for_a_cpu_only_generator(tmp_path):
    out = _cli("data", "--env", "pointmaze-medium", "--backend", "mjx", "--episodes", "1",
               "--data-dir", str(tmp_path), "--no-progress")
    assert out.returncode == 2 and out.stderr.startswith("error: ")
    assert "no 'mjx' backend" in out.stderr and "Traceback" not in out.stderr
    assert list(tmp_path.iterdir()) == []


def test_downstream_bad_input_is_one_error_line_and_leaves_no_run(tmp_path):
    """Skills of another task, and a value of the wrong type: `error: ...`, exit 2, and no
    run directory (so a corrected retry is not refused)."""
    data = write_d4rl(tmp_path / "mine.hdf5", random_arrays(0, n=400, episode_lengths=[200, 200]), {})
    skills = tmp_path / "skills"
    out = _cli("extract", "--dataset", str(data), "--run", str(skills), "--steps", "10",
               "--no-progress", *_tiny_sets(**{"train.steps": 10}))
    assert out.returncode == 0, out.stderr
    for args, message in (
            (["--env", "antmaze-medium"], "do not fit task antmaze-medium"),
            (["--set", "sac.target_kl=abc"], "sac.target_kl='abc': expected float")):
        run = tmp_path / "run"
        out = _cli("downstream", "--run", str(run), "--extract-run", str(skills),
                   "--no-progress", *args)
        assert out.returncode == 2, out.stderr
        assert out.stderr.startswith("error: ") and message in out.stderr, out.stderr
        assert out.stderr.count("\n") == 1 and "Traceback" not in out.stderr
        assert not run.exists()
