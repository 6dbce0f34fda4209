"""The Config's groups (data, model, loss, relabel, train): dotted names on the command line
and in override dicts, one line naming the new name for a flat one, flat config.json files
of before the groups read into the groups, and config fingerprints unchanged by them."""
import dataclasses
import json
import re
import tarfile
from pathlib import Path

import pytest

from dcsl_jax import cli
from dcsl_jax.config import (GROUP_OF, GROUPS, PRESETS, Config, dotted, flat_fields,
                             nested_fields)
from dcsl_jax.overrides import parse_override
from dcsl_jax.extraction.provenance import config_fingerprint
from dcsl_jax.presets import get_config

ROOT = Path(__file__).resolve().parents[1]
ARCHIVE = ROOT / "artifacts/skills/pickplace-rp-dcsl-skills.tgz"
# a downstream run on that archive's skills, which recorded their config's fingerprint
RECORDED = ROOT / ("docs/bench_results/cpu_pickplace-rp_2026-12-25/"
                   "pickplace-rp-dcsl-sync16-2026-12-25/config.json")

# json_fingerprint(json.loads(cfg.to_json())) of these configs, computed on the code of
# before the groups (Config.to_json then wrote the flat {field: value})
FINGERPRINTS = {
    ("pointmaze-medium", "dcsl"): "blake2b-128:3ca4ed322faa02e4d093e2233ce0f8a8",
    ("antmaze-large", "spirl"): "blake2b-128:d51c7b7936d1c63f4cedcc34d9925acb",
    ("kitchen", "skimo"): "blake2b-128:90a84890784e4c020c06ef5aa25d8090",
    ("pickplace-rp", "bc"): "blake2b-128:25626d367f57e00a8dc9ac3b37937571",
}


def _archive_config_text() -> str:
    with tarfile.open(ARCHIVE) as tar:
        return tar.extractfile("pickplace-rp-dcsl-skills/config.json").read().decode()


def test_groups_are_frozen_hashable_and_hold_every_field_once():
    cfg = get_config("kitchen", method="spirl")
    hash(cfg)
    assert set(GROUPS) == {"data", "model", "loss", "relabel", "train"}
    names = [f.name for cls in GROUPS.values() for f in dataclasses.fields(cls)]
    assert len(names) == len(set(names)) == len(GROUP_OF) == 70
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.model.hidden = 3
    assert cfg.model.hidden == 256 and cfg.train.batch_size == 128 and cfg.method == "spirl"


def test_presets_are_nested():
    for name, fields in PRESETS.items():
        assert set(fields) <= set(GROUPS), name
        assert fields["data"]["env"] == name
        assert get_config(name) == Config.from_fields(fields)   # DCSL: the defaults


def test_a_flat_name_is_one_line_naming_the_new_one():
    with pytest.raises(ValueError, match=r"^'hidden' is now 'model\.hidden'$"):
        get_config("pointmaze-medium", hidden=64)
    with pytest.raises(ValueError, match=r"^'relabel_every' is now 'relabel\.relabel_every'$"):
        get_config("pointmaze-medium", **{"relabel_every": 5})
    with pytest.raises(ValueError, match=r"^'model\.steps' is now 'train\.steps'$"):
        dotted({"model.steps": 5})
    with pytest.raises(ValueError, match="unknown Config field 'bogus'"):
        dotted({"bogus": 1})


def test_the_cli_refuses_a_flat_set_with_one_line(capsys):
    assert cli.main(["extract", "--no-progress", "--set", "hidden=64"]) == 2
    assert capsys.readouterr().err == "error: 'hidden' is now 'model.hidden'\n"
    assert cli.main(["downstream", "--no-progress", "--extract-set", "eps=1.0"]) == 2
    assert capsys.readouterr().err == "error: 'eps' is now 'relabel.eps'\n"


def test_a_nested_set_reaches_the_config(monkeypatch, tmp_path):
    from dcsl_jax.extraction import artifacts, stage
    seen = {}

    def fake_extract(cfg, run_dir, **kw):
        seen["cfg"] = cfg
        return None, {}
    monkeypatch.setattr(stage, "extract", fake_extract)
    monkeypatch.setattr(artifacts, "format_summary", lambda summary: "")
    args = ["extract", "--no-progress", "--run", str(tmp_path / "r"), "--steps", "40",
            "--set", "model.hidden=64", "--set", "relabel.eps=-5.0",
            "--set", "data.termination_dims=[0]", "--set", "train.optimizer=radam"]
    assert cli.main(args) == 0
    cfg = seen["cfg"]
    assert (cfg.model.hidden, cfg.relabel.eps, cfg.data.termination_dims,
            cfg.train.optimizer, cfg.train.steps) == (64, -5.0, (0,), "radam", 40)
    with pytest.raises(ValueError, match=r"model\.hidden='x'"):
        get_config(**dict([parse_override("model.hidden='x'")]))


def test_group_dicts_and_dotted_names_are_the_same_override():
    a = get_config("pointmaze-medium", model=dict(hidden=64), train=dict(steps=5))
    b = get_config("pointmaze-medium", **{"model.hidden": 64, "train.steps": 5})
    assert a == b == get_config().replace(model=dict(hidden=64)).replace({"train.steps": 5})


def test_an_old_flat_config_json_loads_to_the_same_nested_config():
    text = _archive_config_text()
    raw = json.loads(text)
    assert "hidden" in raw and "model" not in raw           # written before the groups
    cfg = Config.from_json(text)
    assert cfg == get_config("pickplace-rp")                 # the preset it was made with
    assert cfg == Config.from_json(cfg.to_json()) == Config.from_json(cfg.flat_json())
    assert json.loads(cfg.flat_json()) == raw                # the flat form, key for key
    assert flat_fields(json.loads(cfg.to_json())) == flat_fields(raw) == raw
    nested = json.loads(cfg.to_json())
    assert set(nested) == set(GROUPS) | {"method"} and nested["model"]["hidden"] == 256
    assert nested_fields(raw)["relabel"]["delta_max"] == 30


def test_the_old_target_stop_grad_bool_still_loads():
    raw = json.loads(get_config().flat_json())
    raw.pop("target_encoder")
    raw["target_stop_grad"] = True
    assert Config.from_json(json.dumps(raw)).model.target_encoder == "stop_grad"


@pytest.mark.parametrize("preset, method", sorted(FINGERPRINTS))
def test_fingerprints_are_unchanged_by_the_groups(preset, method):
    assert config_fingerprint(get_config(preset, method=method)) == FINGERPRINTS[preset, method]


def test_a_committed_archives_recorded_fingerprint_is_its_loaded_configs(tmp_path):
    """The fingerprint a downstream run recorded of the committed archive's skills equals
    the one of the config that SkillSet.load reads from the archive now."""
    from dcsl_jax.extraction.skillset import SkillSet
    recorded = json.loads(RECORDED.read_text())["extraction"]["config_fingerprint"]
    with tarfile.open(ARCHIVE) as tar:
        tar.extractall(tmp_path, filter="data")
    skills = SkillSet.load(tmp_path / "pickplace-rp-dcsl-skills")
    assert config_fingerprint(skills.cfg) == recorded
    assert config_fingerprint(Config.from_json(_archive_config_text())) == recorded


def test_the_makefile_sets_only_grouped_names():
    sets = re.findall(r"--set ([A-Za-z_.]+)=", (ROOT / "Makefile").read_text())
    assert sets, "the Makefile passes --set"
    dotted({name: 0 for name in sets})                       # raises on a flat name
