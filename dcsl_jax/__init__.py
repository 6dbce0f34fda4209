"""dcsl_jax: Dynamic Contrastive Skill Learning (Choi & Seo, ICLR 2025) in functional JAX.

Public API (stable names):

    from dcsl_jax import get_config, load_dataset, init_train_state, train_step, relabel, extract

`make_env` (MJX / plain-MuJoCo environments) is importable from here too; it is loaded
lazily so that the model side never imports a simulator.
"""
from dcsl_jax.config import Config, PRESETS
from dcsl_jax.presets import get_config
from dcsl_jax.data import Dataset, load_dataset
from dcsl_jax.extraction.stage import extract
from dcsl_jax.extraction.dcsl.train import TrainState, init_train_state, train_chunk, train_step
from dcsl_jax.extraction.dcsl.relabel import relabel

__all__ = [
    "Config", "PRESETS", "Dataset", "TrainState", "get_config", "load_dataset",
    "init_train_state", "train_step", "train_chunk", "relabel", "extract", "make_env",
]
__version__ = "0.1.0"


def __getattr__(name):
    if name == "make_env":
        from dcsl_jax.envs import make_env
        return make_env
    raise AttributeError(f"module 'dcsl_jax' has no attribute {name!r}")
