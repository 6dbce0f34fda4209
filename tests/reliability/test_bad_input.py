"""Bad input on the command line: one line `error: ...`, exit 2, no run directory left
and the user's file untouched. Settings, datasets, downstream counts."""
import numpy as np
import pytest

from dcsl_jax.data.d4rl import write_d4rl
from tests.helpers import random_arrays
from tests.reliability.common import data_file, main, one_line


def _nan(path):
    arrays = random_arrays(0)
    arrays["observations"][5, 1] = np.nan
    return write_d4rl(path, arrays, {})


def _short(path):        # every episode shorter than delta_min + 1 = 5 steps
    return write_d4rl(path, random_arrays(0, n=12, episode_lengths=[4, 4, 4]), {})


def _not_hdf5(path):
    path.write_bytes(b"not an hdf5 file")
    return path


DATASETS = {
    "missing file": (lambda p: p, "no such file"),
    "not HDF5": (_not_hdf5, ""),
    "NaN": (_nan, "NaN"),
    "wrong dims": (lambda p: data_file(p, obs_dim=7), "7-dim"),
    "too short": (_short, "shorter than 5 steps"),
}


@pytest.mark.parametrize("case", list(DATASETS))
def test_a_bad_dataset_is_one_error_line(tmp_path, capsys, case):
    make, words = DATASETS[case]
    data = make(tmp_path / "data.hdf5")
    before = data.read_bytes() if data.exists() else None
    code, _, err = main(capsys, "extract", "--dataset", data, "--run", tmp_path / "run",
                        "--no-progress")
    assert code == 2 and one_line(err) and str(data) in err and words in err, err
    assert not (tmp_path / "run").exists()
    assert (data.read_bytes() if data.exists() else None) == before


SETTINGS = {
    "flat name": (["--set", "hidden=64"], "'hidden' is now 'model.hidden'"),
    "unknown field": (["--set", "bogus=1"], "unknown Config field"),
    "wrong type": (["--set", "train.lr=fast"], "lr"),
    "bad value": (["--set", "relabel.delta_min=12"], "delta_min"),
    "no key=value": (["--set", "lr"], "key=value"),
}


@pytest.mark.parametrize("case", list(SETTINGS))
def test_a_bad_extraction_setting_is_one_error_line(tmp_path, capsys, case):
    args, words = SETTINGS[case]
    try:
        code, _, err = main(capsys, "extract", "--run", tmp_path / "run", "--no-progress",
                            *args)
    except SystemExit as exit_:          # argparse's own refusal (usage + one error line)
        code, err = exit_.code, capsys.readouterr().err.splitlines()[-1] + "\n"
    assert code == 2 and words in err, err
    assert not (tmp_path / "run").exists()


DOWNSTREAM = {
    "no envs": (["--num-envs", "0"], "num_envs must be > 0"),
    "no evaluations": (["--set", "eval_every=0"], "eval_every must be > 0"),
    "unknown setting": (["--set", "nonsense=1"], "unknown downstream setting"),
    "renamed setting": (["--set", "model.alpha_init=2"],
                        "error: 'model.alpha_init' is now 'model.init_alpha'"),
    "wrong type": (["--set", "sac.target_kl=abc"], "sac.target_kl='abc': expected float"),
    "extract step without a run": (["--extract-step", "10"], "--extract-run"),
}


@pytest.mark.parametrize("case", list(DOWNSTREAM))
def test_a_bad_downstream_setting_is_one_error_line(tmp_path, capsys, case):
    args, words = DOWNSTREAM[case]
    code, _, err = main(capsys, "downstream", "--run", tmp_path / "run", "--no-progress",
                        *args)
    assert code == 2 and one_line(err) and words in err, err
    assert not (tmp_path / "run").exists()
