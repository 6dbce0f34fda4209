"""Downstream knows its skills: an unfinished extraction is refused unless a checkpoint is
asked for (`--extract-step N`, `--allow-partial`), config.json records the extraction
(run, step, method, seed, config and parameter fingerprints), and a resume with other
skills is refused; SIGINT, then `--resume` with the same skills, finishes the run."""
import json
import os
import shutil

import pytest

from dcsl_jax.agents.config import DownstreamConfig
from dcsl_jax.agents.stage import downstream
from dcsl_jax.extraction.provenance import load_skills, skills_fingerprint
from dcsl_jax.extraction.skillset import SkillSet
from dcsl_jax.extraction.stage import extract
from dcsl_jax.runner import RunDirError
from tests.helpers import TINY_DOWNSTREAM, tiny_config
from tests.reliability.common import RUN, main, one_line, snapshot
from tests.reliability.test_checkpoints import truncate_data


class Stop(Exception):
    pass


@pytest.fixture(scope="module")
def extractions(tmp_path_factory, dataset):
    """Finished 20-step extractions of seeds 0 and 1, and seed 0 stopped at step 10."""
    tmp = tmp_path_factory.mktemp("extractions")
    cfg = tiny_config(**RUN)
    extract(cfg, tmp / "done", dataset=dataset, progress=False)
    extract(tiny_config(**RUN, train=dict(seed=1)), tmp / "other", dataset=dataset, progress=False)

    def stop(step, state):
        if step == 10:
            raise Stop
    with pytest.raises(Stop):
        extract(cfg, tmp / "partial", dataset=dataset, progress=False, on_chunk=stop)
    return tmp


def _dcfg():
    """Tiny, on plain MuJoCo (compiles in a fraction of the MJX programs' time)."""
    return DownstreamConfig.for_task("pointmaze-medium", **TINY_DOWNSTREAM, backend="mujoco")


def test_an_unfinished_extraction_is_refused_unless_a_checkpoint_is_asked_for(
        extractions, capsys, tmp_path):
    partial = extractions / "partial"
    with pytest.raises(ValueError, match=r"unfinished \(newest checkpoint: step 10 of 20, "
                                         "no summary.json\\).*--allow-partial"):
        downstream(_dcfg(), tmp_path / "run", extract_run=partial, progress=False)
    code, _, err = main(capsys, "downstream", "--extract-run", partial, "--run",
                        tmp_path / "run", "--no-progress")
    assert code == 2 and one_line(err) and "--extract-step N (saved: 10)" in err, err
    assert not (tmp_path / "run").exists()
    assert load_skills(partial, allow_partial=True)[1]["step"] == 10
    assert load_skills(partial, step=10)[1]["step"] == 10
    with pytest.raises(ValueError, match=r"no checkpoint at step 15 \(saved: 10\)"):
        load_skills(partial, step=15)
    skills, record = load_skills(extractions / "done")
    assert record["step"] == 20 and record["params_fingerprint"] == skills_fingerprint(skills)
    # the skills exported alone (SkillSet.save: only the networks downstream reads) are
    # the same skills to a resume
    exported = skills.save(tmp_path / "exported", step=20, summary={})
    assert load_skills(exported)[1]["params_fingerprint"] == record["params_fingerprint"]


def test_a_damaged_extraction_checkpoint_is_one_clear_error(extractions, tmp_path):
    shutil.copytree(extractions / "done", tmp_path / "done")
    truncate_data(tmp_path / "done" / "checkpoints" / "20")
    with pytest.raises(ValueError, match=r"checkpoints/20 cannot be read \("):
        load_skills(tmp_path / "done")


def test_its_own_finished_extraction_is_reused_only_as_it_was_asked_for(extractions,
                                                                        tmp_path):
    """`<run>/extract` finished with other settings, or on other data than asked for
    (here: arrays in memory, asked: the generated dataset), is refused."""
    shutil.copytree(extractions / "done", tmp_path / "run" / "extract")
    for cfg, words in ((tiny_config(**RUN, train=dict(lr=1e-3)), "differs in train.lr"),
                       (tiny_config(**RUN), "differs in dataset")):
        with pytest.raises(RunDirError, match=words):
            downstream(_dcfg(), tmp_path / "run", extract_cfg=cfg, progress=False)
    assert sorted(os.listdir(tmp_path / "run")) == ["extract"]


def test_config_json_records_the_skills_and_a_resume_with_others_is_refused(extractions,
                                                                           tmp_path):
    done, other, run = extractions / "done", extractions / "other", tmp_path / "run"

    def sigint(count, state):   # what Ctrl-C raises; a real SIGINT did not reach the run under xdist
        if count == 4:
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        downstream(_dcfg(), run, extract_run=done, progress=False, on_chunk=sigint)
    record = json.loads((run / "config.json").read_text())["extraction"]
    skills = SkillSet.load(done)
    assert record == {"run": str(done.resolve()), "step": 20, "method": "dcsl", "seed": 0,
                      "decoder": "mean", "config_fingerprint": record["config_fingerprint"],
                      "params_fingerprint": skills_fingerprint(skills)}
    before = snapshot(run)
    with pytest.raises(RunDirError, match="differs in extraction"):
        downstream(_dcfg(), run, extract_run=other, progress=False, resume=True)
    assert snapshot(run) == before
    _, summary = downstream(_dcfg(), run, extract_run=done, progress=False, resume=True)
    assert summary["episodes"] == TINY_DOWNSTREAM["episodes"]
    assert json.loads((run / "config.json").read_text())["extraction"] == record
