"""An extraction knows its data: config.json records the dataset's source and a content
fingerprint, and a resume on other data (even of the same size) is refused, while the
same data under another path resumes. A resume whose budget is below what the run has
done is refused and leaves config.json alone."""
import json
import shutil

import jax.numpy as jnp
import pytest

from dcsl_jax.data.dataset import from_arrays
from dcsl_jax.extraction.stage import extract
from dcsl_jax.runner import RunDirError, Stage, run
from tests.helpers import random_arrays, tiny_config
from tests.reliability.common import RUN, data_file, main, one_line, snapshot, tiny_sets

ARGS = ["extract", "--no-progress", "--steps", "10", *tiny_sets(**{"train.steps": 10})]


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished 10-step CLI extraction on a.hdf5; b.hdf5 has as many transitions."""
    from dcsl_jax import cli
    tmp = tmp_path_factory.mktemp("provenance")
    a, b = data_file(tmp / "a.hdf5", seed=0), data_file(tmp / "b.hdf5", seed=1)
    assert cli.main([*ARGS, "--dataset", str(a), "--run", str(tmp / "run")]) == 0
    return tmp, a, b


def test_config_json_records_the_dataset(finished):
    tmp, a, _ = finished
    record = json.loads((tmp / "run" / "config.json").read_text())["dataset"]
    assert record["source"] == "file" and record["path"] == str(a.resolve())
    assert record["file_bytes"] == a.stat().st_size and record["transitions"] == 300
    assert record["fingerprint"].startswith("blake2b-128:")


def test_a_resume_on_other_data_of_the_same_size_is_refused(finished, capsys, tmp_path):
    tmp, _, b = finished
    shutil.copytree(tmp / "run", tmp_path / "run")
    before = snapshot(tmp_path / "run")
    code, _, err = main(capsys, *ARGS, "--dataset", b, "--run", tmp_path / "run", "--resume",
                        "--steps", "20")
    assert code == 2 and one_line(err) and "differs in dataset" in err, err
    assert snapshot(tmp_path / "run") == before


def test_the_same_data_elsewhere_resumes_and_a_lower_budget_is_refused(finished, capsys,
                                                                       tmp_path):
    tmp, a, _ = finished
    shutil.copytree(tmp / "run", tmp_path / "run")
    moved = shutil.copy(a, tmp_path / "moved.hdf5")
    code, _, err = main(capsys, *ARGS, "--dataset", moved, "--run", tmp_path / "run",
                        "--resume", "--steps", "20")
    assert code == 0, err
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["train"]["steps"] == 20 and saved["dataset"]["path"] == str(moved.resolve())
    before = snapshot(tmp_path / "run")
    code, _, err = main(capsys, *ARGS, "--dataset", moved, "--run", tmp_path / "run",
                        "--resume", "--steps", "10")
    assert code == 2 and one_line(err) and "at step 20, past the 10 asked for" in err, err
    assert snapshot(tmp_path / "run") == before          # config.json still says 20


def test_arrays_handed_over_in_memory_are_fingerprinted_too(tmp_path, dataset):
    cfg = tiny_config(**{**RUN, "train.steps": 10})
    extract(cfg, tmp_path / "run", dataset=dataset, progress=False)
    assert json.loads((tmp_path / "run" / "config.json").read_text())["dataset"]["source"] \
        == "memory"
    other = from_arrays(random_arrays(1))
    with pytest.raises(RunDirError, match="differs in dataset"):
        extract(tiny_config(**RUN), tmp_path / "run", dataset=other, progress=False,
                resume=True)


def test_a_config_json_from_before_the_record_resumes_with_a_warning(tmp_path):
    def stage(total):
        return Stage(name="count", config_json=json.dumps({"a": 1, "dataset": {"f": "x"}}),
                     total=total, chunk=2, init=lambda: {"done": jnp.int32(0)},
                     advance=lambda s, n: ({"done": s["done"] + n}, {}),
                     count=lambda s: int(s["done"]), finish=lambda *a: {},
                     checkpoint_every=2, recorded=("dataset",))
    run(stage(2), tmp_path / "run", progress=False)
    (tmp_path / "run" / "config.json").write_text(json.dumps({"a": 1, "steps": 2}))
    with pytest.warns(UserWarning, match="predates the record of its dataset"):
        state, _ = run(stage(4), tmp_path / "run", resume=True, progress=False)
    assert int(state["done"]) == 4
