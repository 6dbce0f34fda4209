"""Functional environments (see :mod:`dcsl_jax.envs.core` for the API).

``make_env(name, backend="mjx" | "mujoco", **kwargs)`` builds an unbatched, unwrapped
env by name. The registry maps names to ``(module, class_or_factory, default kwargs)``
and imports the module only when that env is built, so ``import dcsl_jax.envs`` pulls in
no simulator and a missing task module (e.g. metaworld not installed) only fails for
its own names.
"""

from __future__ import annotations

import importlib

from dcsl_jax.envs.core import (  # noqa: F401  (re-exported API)
    AutoResetWrapper,
    Env,
    EpisodeWrapper,
    GymnasiumEnv,
    MjEnv,
    State,
    VmapWrapper,
    Wrapper,
    wrap_for_training,
)

# name -> (module, attribute, default kwargs). The attribute is called as
# ``attr(backend=backend, **{**defaults, **kwargs})``.
ENVS: dict[str, tuple[str, str, dict]] = {
    "antmaze-medium": ("dcsl_jax.envs.antmaze", "AntMaze", {"maze": "medium"}),
    "antmaze-large": ("dcsl_jax.envs.antmaze", "AntMaze", {"maze": "large"}),
    "pointmaze-medium": ("dcsl_jax.envs.pointmaze", "PointMaze", {"maze": "medium"}),
    "pointmaze-large": ("dcsl_jax.envs.pointmaze", "PointMaze", {"maze": "large"}),
    "pickplace": ("dcsl_jax.envs.metaworld", "MetaWorld", {"task": "pick-place-v3"}),
    "peginsert": ("dcsl_jax.envs.metaworld", "MetaWorld", {"task": "peg-insert-side-v3"}),
    "kitchen": ("dcsl_jax.envs.kitchen", "Kitchen", {}),
}

# Episode lengths of the data sources (D4RL antmaze medium/large: 1000; D4RL/minari
# pointmaze: medium 600, large 800; the paper's metaworld data: 200 steps;
# kitchen: 280, SPiRL / SkiMo and gymnasium-robotics' max_episode_steps).
EPISODE_LENGTHS: dict[str, int] = {
    "antmaze-medium": 1000,
    "antmaze-large": 1000,
    "pointmaze-medium": 600,
    "pointmaze-large": 800,
    "pickplace": 200,
    "peginsert": 200,
    "kitchen": 280,
}


def env_names() -> tuple[str, ...]:
    """All registered env names."""
    return tuple(ENVS)


def make_env(name: str, backend: str = "mjx", **kwargs) -> Env:
    """Build the unbatched env ``name`` on ``backend`` ("mjx" or "mujoco").

    Keyword arguments override the registry's defaults and are passed to the env class
    (e.g. ``make_env("antmaze-large", walls="proxy")``). Wrap the result with
    :func:`dcsl_jax.envs.core.wrap_for_training` for time limit, auto-reset and vmap.
    """
    if name not in ENVS:
        raise ValueError(f"unknown env {name!r}; known: {', '.join(ENVS)}")
    module, attr, defaults = ENVS[name]
    factory = getattr(importlib.import_module(module), attr)
    return factory(backend=backend, **{**defaults, **kwargs})


__all__ = ["ENVS", "EPISODE_LENGTHS", "env_names", "make_env", "State", "Env", "Wrapper",
           "MjEnv", "VmapWrapper", "EpisodeWrapper", "AutoResetWrapper", "GymnasiumEnv",
           "wrap_for_training"]
