"""A fresh run only goes into an absent or empty folder: a folder holding a file the run
would write (summary.json of an extraction, summary.txt of a downstream run, seed_0/ of a
sweep) or any other file is refused with its name, before anything is read or written;
a run that fails before its first checkpoint removes what it wrote, and only that."""
import pytest

from dcsl_jax.agents.config import DownstreamConfig
from dcsl_jax.agents.stage import downstream
from dcsl_jax.extraction.stage import extract
from dcsl_jax.runner import RunDirError, Stage, run
from tests.helpers import TINY_DOWNSTREAM, tiny_config
from tests.reliability.common import main, one_line, snapshot, tiny_sets


def _occupied(tmp_path, name):
    folder = tmp_path / "run"
    (folder / name).parent.mkdir(parents=True, exist_ok=True)
    (folder / name).write_text("the user's own file")
    return folder


@pytest.mark.parametrize("name,seeds,words", [
    ("summary.json", 1, "holds summary.json, which this run would overwrite"),
    ("seed_0/config.json", 2, "holds seed_0, which this run would overwrite"),
    ("notes.txt", 1, "holds notes.txt, which this run did not write")])
def test_extraction_refuses_a_folder_holding_files(tmp_path, dataset, name, seeds, words):
    folder = _occupied(tmp_path, name)
    before = snapshot(folder)
    with pytest.raises(RunDirError, match=words):
        extract(tiny_config(), folder, seeds=seeds, dataset=dataset, progress=False)
    assert snapshot(folder) == before


def test_downstream_refuses_a_folder_holding_its_summary_txt(tmp_path):
    """Refused before its extraction would run (no skills, no dataset needed)."""
    folder = _occupied(tmp_path, "summary.txt")
    before = snapshot(folder)
    dcfg = DownstreamConfig.for_task("pointmaze-medium", **TINY_DOWNSTREAM)
    with pytest.raises(RunDirError, match="holds summary.txt, which this run would overwrite"):
        downstream(dcfg, folder, extract_cfg=tiny_config(), progress=False)
    assert snapshot(folder) == before


def test_the_cli_names_the_file_in_one_error_line(tmp_path, capsys):
    folder = _occupied(tmp_path, "summary.json")
    before = snapshot(folder)
    code, _, err = main(capsys, "extract", "--run", folder, "--no-progress", *tiny_sets())
    assert code == 2 and one_line(err) and "summary.json" in err, err
    assert snapshot(folder) == before
    (tmp_path / "file").write_text("x")
    code, _, err = main(capsys, "extract", "--run", tmp_path / "file", "--no-progress")
    assert code == 2 and one_line(err) and "is a file" in err, err


def test_a_run_failing_before_its_first_checkpoint_removes_what_it_wrote(tmp_path):
    """Every file it wrote (e.g. a relabel log next to config.json), not only the
    runner's: so the retry is not refused."""
    folder = tmp_path / "run"

    def advance(state, n):
        (folder / "relabels.jsonl").write_text("")
        (folder / "seed_0").mkdir()
        raise TypeError("a bad setting found inside jit")
    stage = Stage(name="fails", config_json="{}", total=4, chunk=2, init=lambda: 0,
                  advance=advance, count=lambda s: s, finish=lambda *a: {},
                  checkpoint_every=2)
    with pytest.raises(TypeError):
        run(stage, folder, progress=False)
    assert not folder.exists()
    folder.mkdir()
    with pytest.raises(TypeError):
        run(stage, folder, progress=False)
    assert folder.is_dir() and not any(folder.iterdir())   # the user's empty folder stays
