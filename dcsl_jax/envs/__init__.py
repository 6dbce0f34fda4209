"""Functional environments (see :mod:`dcsl_jax.envs.core` for the API).

``make_env(name, backend="mjx" | "mujoco", **kwargs)`` builds an unbatched, unwrapped
env by name. The registry maps names to ``(module, class_or_factory, default kwargs)``
and imports the module only when that env is built, so ``import dcsl_jax.envs`` pulls in
no simulator and a missing task module (e.g. metaworld not installed) only fails for
its own names.
"""

from __future__ import annotations

import importlib

from dcsl_jax.tasks import ENVS as _ENVS

from dcsl_jax.envs.core import Env, MjEnv, State, Wrapper  # noqa: F401  (the front door)
from dcsl_jax.envs.gym import GymnasiumEnv  # noqa: F401
from dcsl_jax.envs.wrappers import (  # noqa: F401
    AutoResetWrapper,
    EpisodeWrapper,
    SuccessTermination,
    VmapWrapper,
    wrap_for_training,
)

# name -> (module, attribute, default kwargs), from the one env table (dcsl_jax/tasks.py).
# The attribute is called as ``attr(backend=backend, **{**defaults, **kwargs})``.
ENVS: dict[str, tuple[str, str, dict]] = {n: (e.module, e.attr, e.kwargs) for n, e in _ENVS.items()}
# Episode lengths of the data sources (tasks.ENVS; each equals its module's constant, tested).
EPISODE_LENGTHS: dict[str, int] = {n: e.episode_length for n, e in _ENVS.items()}


def env_names() -> tuple[str, ...]:
    """All registered env names."""
    return tuple(ENVS)


def make_env(name: str, backend: str = "mjx", **kwargs) -> Env:
    """Build the unbatched env ``name`` on ``backend`` ("mjx" or "mujoco").

    Keyword arguments override the registry's defaults and are passed to the env class
    (e.g. ``make_env("antmaze-large", walls="full")``; antmaze's modes are
    :data:`dcsl_jax.envs.antmaze.WALL_MODES`). Wrap the result with
    :func:`dcsl_jax.envs.wrappers.wrap_for_training` for time limit, auto-reset and vmap.
    """
    if name not in ENVS:
        raise ValueError(f"unknown env {name!r}; known: {', '.join(ENVS)}")
    module, attr, defaults = ENVS[name]
    factory = getattr(importlib.import_module(module), attr)
    return factory(backend=backend, **{**defaults, **kwargs})


__all__ = ["ENVS", "EPISODE_LENGTHS", "env_names", "make_env", "State", "Env", "Wrapper",
           "MjEnv", "VmapWrapper", "EpisodeWrapper", "AutoResetWrapper", "SuccessTermination",
           "GymnasiumEnv",
           "wrap_for_training"]
