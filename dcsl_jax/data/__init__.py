"""Data: the Dataset pytree, readers for D4RL / Minari / our generated files, generators.

`load_dataset(path, cfg)` is the one entry point: a file or Minari folder the user names,
or (path=None) the preset's offline generator's cached dataset, generated on first use.
"""
from __future__ import annotations

from pathlib import Path

from dcsl_jax.config import DEFAULT_PRESET, PRESETS, Config
from dcsl_jax.data.dataset import Dataset, from_arrays
from dcsl_jax.data.errors import DatasetError
from dcsl_jax.data.generate import ensure_dataset
from dcsl_jax.data.loader import load_arrays


def generator_settings(cfg) -> dict:
    """What makes the preset's generated dataset: the generator, its episodes, seed and
    simulator (the record a run keeps of generated data)."""
    return {"name": cfg.data.generator, "episodes": cfg.data.generator_episodes, "seed": 0,
            "backend": cfg.data.generator_backend}


def resolve_dataset_path(path, cfg, data_dir=None, progress: bool = True) -> Path:
    """The user's file, or the preset generator's cached file (generated if missing)."""
    if path is not None:
        return Path(path)
    if cfg.data.generator is None:
        raise DatasetError(f"{cfg.data.env}: no offline generator for this preset; pass a "
                           "D4RL .hdf5 file or Minari dataset folder with --dataset")
    g = generator_settings(cfg)
    return ensure_dataset(g["name"], data_dir, episodes=g["episodes"], seed=g["seed"],
                          progress=progress, backend=g["backend"])


def load_dataset(path=None, cfg=None, data_dir=None, progress: bool = True) -> Dataset:
    """Read, validate and put a dataset on device.

    With a preset ``cfg`` the data must fit it: observation/action dims (after
    ``cfg.data.obs_slice``), its Minari observation keys, episodes of at least δmin+1 steps.
    Without one (``cfg=None``) a named file is read as it is: dims are inferred from the
    file (no dim check, no obs_slice, Minari's default observation keys, episodes shorter
    than 5 steps dropped, i.e. the default δmin=4); pass the preset you will train with to
    have the file checked against it. ``path=None`` and ``cfg=None``: the default preset's
    generated dataset.
    """
    if cfg is None and path is not None:
        return from_arrays(load_arrays(Path(path)))
    cfg = cfg or Config.from_fields(PRESETS[DEFAULT_PRESET])   # the preset's data fields
    file = resolve_dataset_path(path, cfg, data_dir, progress)
    arrays = load_arrays(file, obs_dim=cfg.data.obs_dim, action_dim=cfg.data.action_dim,
                         obs_slice=cfg.data.obs_slice, obs_keys=cfg.data.minari_obs_keys,
                         min_episode_length=cfg.relabel.delta_min + 1)
    return from_arrays(arrays)


__all__ = ["Dataset", "from_arrays", "load_dataset", "resolve_dataset_path", "generator_settings"]
