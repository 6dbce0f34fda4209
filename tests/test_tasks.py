"""The one task table: every other registry derives from it, and its episode lengths are
the envs' time limits."""
import importlib

import jax
import numpy as np
import pytest

from dcsl_jax import tasks
from dcsl_jax.config import PRESETS
from dcsl_jax.presets import get_config


def test_presets_generators_and_envs_derive_from_the_table():
    from dcsl_jax.data.generate import GENERATORS
    assert set(PRESETS) == set(tasks.TASKS)
    assert GENERATORS == {n: t.generator for n, t in tasks.TASKS.items() if t.generator}
    for name, spec in tasks.ENVS.items():     # make_env's registry is the table itself
        assert callable(getattr(importlib.import_module(spec.module), spec.attr)), name
    for name, task in tasks.TASKS.items():
        cfg = get_config(name)
        assert task.env in tasks.ENVS, name
        for path in tasks.PRESET_FIELDS:
            group, field = path.split(".")
            assert getattr(getattr(cfg, group), field) == getattr(task, field), (name, path)


@pytest.mark.parametrize("env", sorted(tasks.ENVS))
def test_make_env_times_out_at_the_tables_episode_length(env):
    """The table's length, applied with EpisodeWrapper, ends the episode exactly there (zero
    actions: no env ends an episode by itself before), truncated; the steps count it."""
    from dcsl_jax.envs import EpisodeWrapper, make_env
    length = tasks.ENVS[env].episode_length
    wrapped = EpisodeWrapper(make_env(env, backend="mujoco"), length)
    s = wrapped.reset(jax.random.PRNGKey(0))
    zero = np.zeros(wrapped.action_size, np.float32)
    done_at = []
    for t in range(1, length + 1):
        s = wrapped.step(s, zero)
        if float(s.done) > 0:
            done_at.append(t)
    assert done_at == [length]
    assert float(s.info["truncation"]) == 1.0 and float(s.info["steps"]) == length


@pytest.mark.parametrize("env", ["pointmaze-medium", "pointmaze-large", "kitchen"])
def test_episode_lengths_equal_gymnasium_robotics_registry(env):
    """Where the data source is a gymnasium-robotics env, the table's length is its
    registered ``max_episode_steps`` (PointMaze 600 / 800, FrankaKitchen 280)."""
    import gymnasium as gym
    import gymnasium_robotics

    from dcsl_jax.data.generate.pointmaze import ENV_IDS
    gym.register_envs(gymnasium_robotics)
    ids = {f"pointmaze-{m}": i for m, i in ENV_IDS.items()} | {"kitchen": "FrankaKitchen-v1"}
    assert tasks.ENVS[env].episode_length == gym.spec(ids[env]).max_episode_steps


def test_one_spelling_of_the_backends():
    from dcsl_jax.data import generate
    from dcsl_jax.envs import backends
    assert backends.BACKENDS is generate.BACKENDS is tasks.BACKENDS == ("mujoco", "mjx")
    with pytest.raises(ValueError, match="generator_backend"):
        get_config("antmaze-large", data=dict(generator_backend="gpu"))
    with pytest.raises(ValueError, match="unknown task"):
        tasks.get_task("antmaze-huge")
