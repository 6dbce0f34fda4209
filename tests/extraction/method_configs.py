"""Tiny Configs of every method (extraction/methods.py rows at test sizes)."""
from dcsl_jax.presets import get_config
from tests.helpers import TINY

# TINY without its skill lengths: each method keeps its own length rule (H = 10)
SIZES = {k: v for k, v in TINY.items() if k not in ("relabel.init_length", "relabel.delta_min",
                                                  "relabel.delta_max")}
# SkiMo's rows of 10 skills of 10 steps do not fit the tiny episodes (60, 90, 150): 3 skills
SKIMO_TINY = {"loss.skill_sequence": 3, "train.batch_size": 4}


def method_config(method: str, **overrides):
    """The pointmaze-medium Config of `method` at the suite's tiny sizes."""
    extra = SKIMO_TINY if method == "skimo" else {}
    return get_config("pointmaze-medium", method=method, **{**SIZES, **extra, **overrides})
