"""Functional environments: the API (``core``), physics backends, wrappers, the Gymnasium
adapter, and one module per env family (docs/envs_core.md).

``make_env(name, backend="mjx" | "mujoco", **kwargs)`` builds an unbatched, unwrapped env
of the task table (``dcsl_jax.tasks.ENVS``: module, class, default kwargs, episode length,
MJX support). It imports the env's module only when that env is built, so a missing
simulator package (e.g. metaworld) only fails for its own names.
"""

from __future__ import annotations

import importlib

from dcsl_jax.envs.core import Env, MjEnv, State, Wrapper  # noqa: F401  (the front door)
from dcsl_jax.envs.gym import GymnasiumEnv  # noqa: F401
from dcsl_jax.envs.wrappers import (  # noqa: F401
    AutoResetWrapper,
    EpisodeWrapper,
    SuccessTermination,
    VmapWrapper,
    wrap_for_training,
)
from dcsl_jax.tasks import ENVS


def make_env(name: str, backend: str = "mjx", **kwargs) -> Env:
    """Build the unbatched env ``name`` of ``tasks.ENVS`` on ``backend``.

    Keyword arguments override the table's defaults and are passed to the env class
    (e.g. ``make_env("antmaze-large", walls="full")``; antmaze's modes are
    :data:`dcsl_jax.envs.antmaze.WALL_MODES`). An env whose ``EnvSpec.mjx`` is False is
    refused on ``backend="mjx"``. Wrap the result with
    :func:`dcsl_jax.envs.wrappers.wrap_for_training` (or ``EpisodeWrapper`` and the table's
    ``episode_length``) for time limit, auto-reset and vmap.
    """
    spec = ENVS.get(name)
    if spec is None:
        raise ValueError(f"unknown env {name!r}; known: {', '.join(ENVS)}")
    if backend == "mjx" and not spec.mjx:
        raise ValueError(f"env {name!r} does not run under MJX (tasks.ENVS[{name!r}].mjx is "
                         "False); use backend='mujoco'")
    factory = getattr(importlib.import_module(spec.module), spec.attr)
    return factory(backend=backend, **{**spec.kwargs, **kwargs})


__all__ = ["make_env", "State", "Env", "Wrapper", "MjEnv", "VmapWrapper", "EpisodeWrapper",
           "AutoResetWrapper", "SuccessTermination", "GymnasiumEnv", "wrap_for_training"]
