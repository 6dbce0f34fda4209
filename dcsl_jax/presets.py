"""Where configs are made: `get_config(preset, method, **overrides)` is the task's preset
(config.PRESETS, from the task table) with the method's row (extraction/methods.py) and
then the overrides. The Config class reads neither table; this is the one place that
joins them, so config.py stays at the bottom of the house."""
from __future__ import annotations

from dcsl_jax.config import DEFAULT_PRESET, PRESETS, Config, check_override_types, dotted
from dcsl_jax.extraction.methods import DEFAULT_METHOD, method_fields


def get_config(preset: str = DEFAULT_PRESET, method: str = DEFAULT_METHOD,
               **overrides) -> Config:
    """The preset's Config with the method's row (extraction/methods.py) and then
    `overrides` applied: dotted names or a group's dict (`get_config("antmaze-large",
    method="spirl", train=dict(steps=500))`, `**{"train.steps": 500}`); a flat name of
    before the groups is a ValueError naming the new one."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; known: {', '.join(sorted(PRESETS))}")
    over = dotted(overrides)
    check_override_types(over)
    return Config().replace({**dotted(PRESETS[preset]), **dotted(method_fields(method, preset)),
                             **over})


__all__ = ["get_config"]
