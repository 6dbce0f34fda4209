"""Downstream settings given a new name (agents/config.py RENAMED, RENAMED_VALUES;
docs/glossary.md): the old name is refused in one line naming the new one, and a
config.json written before the rename loads, and resumes, as the same run."""
import json

import pytest

from dcsl_jax.agents.config import (RENAMED, RENAMED_VALUES, DownstreamConfig,
                                    downstream_config, upgrade_config)
from dcsl_jax.agents.stage import with_skills_record
from dcsl_jax.runner import Stage

# a non-default value per renamed setting, so that a dropped one would show
NEW_VALUES = {"model.init_alpha": 0.5, "model.target_kl": 7.0, "model.target_ema_tau": 0.9,
              "model.target_ema_every": 3, "model.discount": "per_skill"}


def _config():
    return downstream_config("pointmaze-medium", {"agent": "cem", **NEW_VALUES})


def _old_json(dcfg) -> str:
    """dcfg's config.json as written before the renames: old keys, old values."""
    raw = json.loads(dcfg.to_json())
    for old, new in RENAMED.items():
        (sub, field), (_, new_field) = old.split("."), new.split(".")
        raw[sub][field] = raw[sub].pop(new_field)
    for (key, old_value), new_value in RENAMED_VALUES.items():
        sub, field = key.split(".")
        assert raw[sub][field] == new_value
        raw[sub][field] = old_value
    return json.dumps(raw)


@pytest.mark.parametrize("old", list(RENAMED))
def test_an_old_setting_name_is_refused_naming_the_new_one(old):
    with pytest.raises(ValueError) as err:
        downstream_config("pointmaze-medium", {old: 1.0})
    assert str(err.value) == f"{old!r} is now {RENAMED[old]!r}"


def test_an_old_setting_value_is_refused_naming_the_new_one():
    with pytest.raises(ValueError) as err:
        downstream_config("pointmaze-medium", {"model.discount": "skill"})
    assert str(err.value) == "model.discount='skill' is now model.discount='per_skill'"


def test_a_config_json_from_before_the_renames_loads_as_the_same_config():
    dcfg = _config()
    old = _old_json(dcfg)
    assert "alpha_init" in json.loads(old)["model"]
    assert DownstreamConfig.from_json(old) == dcfg
    assert upgrade_config(json.loads(old)) == json.loads(dcfg.to_json())
    assert upgrade_config(json.loads(dcfg.to_json())) == json.loads(dcfg.to_json())


def test_a_run_saved_before_the_renames_resumes():
    """The resume check reads the saved and the current config.json alike (Stage.read_config)."""
    dcfg = _config()
    stage = Stage(name="t", config_json=dcfg.to_json(), total=1, chunk=1, init=lambda: None,
                  advance=None, count=None, finish=None, checkpoint_every=1)
    stage = with_skills_record(stage, {"params_fingerprint": "f", "run": "/here"})
    saved = json.loads(_old_json(dcfg))
    saved["extraction"] = {"params_fingerprint": "f", "run": "/there"}
    assert stage.read_config(json.dumps(saved)) == stage.read_config(stage.config_json)
