"""Where configs are made: `get_config(preset, method, **overrides)` is the task's preset
(config.PRESETS, from the task table) with the method's row (extraction/methods.py) and
then the overrides. The Config class reads neither table; this is the one place that
joins them, so config.py stays at the bottom of the house."""
from __future__ import annotations

import dataclasses

from dcsl_jax.config import DEFAULT_PRESET, PRESETS, Config, check_types
from dcsl_jax.extraction.methods import DEFAULT_METHOD, method_fields


def get_config(preset: str = DEFAULT_PRESET, method: str = DEFAULT_METHOD,
               **overrides) -> Config:
    """The preset's Config with the method's row (extraction/methods.py) and then
    `overrides` applied (`get_config("antmaze-large", method="spirl", steps=500)`)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; known: {', '.join(sorted(PRESETS))}")
    fields = {f.name for f in dataclasses.fields(Config)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown Config fields: {', '.join(unknown)}")
    check_types(Config, overrides)
    return Config(**{**PRESETS[preset], **method_fields(method, preset), **overrides})


__all__ = ["get_config"]
