"""The one task table: every other registry derives from it and agrees with the modules."""
import importlib

import pytest

from dcsl_jax import tasks
from dcsl_jax.config import PRESETS, get_config


def test_presets_generators_and_envs_derive_from_the_table():
    from dcsl_jax.data.generate import GENERATORS
    from dcsl_jax.envs import ENVS, EPISODE_LENGTHS
    assert set(PRESETS) == set(tasks.TASKS)
    assert GENERATORS == {n: t.generator for n, t in tasks.TASKS.items() if t.generator}
    assert set(ENVS) == set(tasks.ENVS) == set(EPISODE_LENGTHS)
    for name, task in tasks.TASKS.items():
        cfg = get_config(name)
        assert task.env in tasks.ENVS, name
        for field in tasks.PRESET_FIELDS:
            assert getattr(cfg, field) == getattr(task, field), (name, field)


@pytest.mark.parametrize("env", sorted(tasks.ENVS))
def test_episode_lengths_equal_the_env_modules(env):
    spec = tasks.ENVS[env]
    module = importlib.import_module(spec.module)
    constant = getattr(module, "EPISODE_LENGTH", None)
    if constant is None:                     # pointmaze: one per maze
        constant = module.EPISODE_LENGTHS[spec.kwargs["maze"]]
    assert spec.episode_length == constant


def test_one_spelling_of_the_backends():
    from dcsl_jax.data import generate
    from dcsl_jax.envs import backends
    assert backends.BACKENDS is generate.BACKENDS is tasks.BACKENDS == ("mujoco", "mjx")
    with pytest.raises(ValueError, match="generator_backend"):
        get_config("antmaze-large", generator_backend="gpu")
    with pytest.raises(ValueError, match="unknown task"):
        tasks.get_task("antmaze-huge")
