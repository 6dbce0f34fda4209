"""DCSL variants as one vmapped extraction (extraction/dcsl/variants.py, the Stage's
`variants=`): member k equals its own single run, the run resumes exactly, each member's
folder loads as its skills, and configs that cannot share a program are refused."""
import json

import jax
import numpy as np
import pytest

from dcsl_jax.extraction.dcsl.variants import shared_config, sweep_variants
from dcsl_jax.extraction.provenance import load_skills, read_extraction
from dcsl_jax.extraction.skillset import SkillSet
from dcsl_jax.extraction.stage import extract
from dcsl_jax.presets import get_config
from tests.helpers import TINY, leaves_equal

# TINY without its length fields: each method sets them (w/o relabel: H = delta_min = 10)
SMALL = {k: v for k, v in TINY.items() if k not in ("relabel.init_length", "relabel.delta_min")}
RUN = {"train.steps": 20, "train.scan_steps": 5, "relabel.relabel_every": 10, "train.checkpoint_every": 10}  # relabels 10, 20


def _cfg(method, **kw):
    return get_config("pointmaze-medium", method=method, **{**SMALL, **RUN, **kw})


# relabel on / off (other delta_min and initial lengths), another eps with another seed
VARIANTS = {"dcsl": _cfg("dcsl"), "dcsl-norelabel": _cfg("dcsl-norelabel"),
            "dcsl-eps-5": _cfg("dcsl-eps-5", train=dict(seed=1))}


class Killed(Exception):
    pass


def _close(a, b):
    """The tolerance of a seed sweep's members against their single runs (test_sweep):
    vmap batches the matmuls, which rounds differently in the last bits."""
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-5)


@pytest.fixture(scope="module")
def runs(tmp_path_factory, dataset):
    tmp = tmp_path_factory.mktemp("variants")
    state, summary = extract(None, tmp / "v", variants=VARIANTS, dataset=dataset,
                             progress=False)
    single = {n: extract(c, tmp / n, dataset=dataset, progress=False)[0]
              for n, c in VARIANTS.items()}

    def kill_at_15(step, _):
        if step == 15:
            raise Killed()
    with pytest.raises(Killed):
        extract(None, tmp / "cut", variants=VARIANTS, dataset=dataset, progress=False,
                on_chunk=kill_at_15)
    resumed, _ = extract(None, tmp / "cut", variants=VARIANTS, dataset=dataset,
                         progress=False, resume=True)
    return dict(tmp=tmp, state=state, summary=summary, single=single, resumed=resumed)


def test_member_k_is_its_single_run(runs):
    tmp = runs["tmp"]
    for k, name in enumerate(VARIANTS):
        mine = jax.tree_util.tree_map(lambda x: x[k], runs["state"])
        one = runs["single"][name]
        np.testing.assert_array_equal(mine.lengths, one.lengths)    # every relabel the same
        np.testing.assert_array_equal(mine.step, one.step)
        _close(mine.params, one.params)
        logs = [(tmp / d / "relabels.jsonl").read_text().splitlines()
                for d in (f"v/{name}", name)]
        assert len(logs[0]) == len(logs[1]) == (2 if VARIANTS[name].relabel.use_relabel else 0)
        assert [json.loads(r)["lengths"] for r in logs[0]] == \
            [json.loads(r)["lengths"] for r in logs[1]]
    lengths = [np.asarray(runs["single"][n].lengths) for n in VARIANTS]
    assert (lengths[1][lengths[1] <= 10] == 10).all()         # w/o relabel: H stays 10
    assert not np.array_equal(lengths[0], lengths[2])         # eps 0 vs 5 relabel apart
    assert set(runs["summary"]["variants"]) == set(VARIANTS)


def test_the_pure_program_is_the_stages(runs, dataset):
    """variants.sweep_variants, the whole run as one jit(vmap(train)), ends where the
    Stage's chunks do (and so where the single runs do)."""
    state, _ = sweep_variants(list(VARIANTS.values()), dataset)
    np.testing.assert_array_equal(state.lengths, runs["state"].lengths)
    _close(state.params, runs["state"].params)


def test_a_killed_variants_run_resumes_to_the_same_end(runs):
    assert leaves_equal(runs["resumed"], runs["state"])


def test_each_member_folder_loads_as_its_skills(runs):
    tmp = runs["tmp"]
    obs = np.linspace(-1, 1, 8, dtype=np.float32).reshape(2, 4)
    for name, cfg in VARIANTS.items():
        skills = SkillSet.load(tmp / "v" / name)
        assert skills.cfg == cfg
        mine = skills.prior(obs)[0]
        np.testing.assert_allclose(mine, SkillSet.load(tmp / name).prior(obs)[0],
                                   rtol=1e-5, atol=1e-5)
        loaded, record = load_skills(tmp / "v" / name)
        assert (record["method"], record["seed"]) == (name, cfg.train.seed)
        np.testing.assert_array_equal(loaded.prior(obs)[0], mine)
        assert read_extraction(tmp / "v" / name).finished
    with pytest.raises(ValueError, match="holds 3 variants: load one member's folder"):
        SkillSet.load(tmp / "v")
    with pytest.raises(ValueError, match="holds 3 variants: name one member's folder"):
        read_extraction(tmp / "v")


def test_configs_that_cannot_share_a_program_are_refused(tmp_path, dataset):
    with pytest.raises(ValueError, match=r"differ in .*skill_encoder"):
        shared_config([_cfg("dcsl"), _cfg("spirl")])
    with pytest.raises(ValueError, match=r"differ in num_key_states"):
        extract(None, tmp_path / "run", variants={"dcsl": _cfg("dcsl"),
                                                  "k10": _cfg("dcsl-k10")}, dataset=dataset)
    with pytest.raises(ValueError, match="two members or more"):
        extract(None, tmp_path / "run", variants={"dcsl": _cfg("dcsl")}, dataset=dataset)
    with pytest.raises(ValueError, match="takes cfg=None"):
        extract(_cfg("dcsl"), tmp_path / "run", variants=VARIANTS, dataset=dataset)
    assert not (tmp_path / "run").exists()
    # the shared program relabels when any member does, whichever comes first
    assert shared_config([VARIANTS["dcsl-norelabel"], VARIANTS["dcsl"]]) == VARIANTS["dcsl"]
