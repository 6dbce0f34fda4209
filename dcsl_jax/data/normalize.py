"""Observation normalisation from the dataset (opt-in: `Config.data.obs_norm`, default off).

The paper mentions no normalisation. Raw AntMaze states mix x, y positions that reach ~36
with joint angles and velocities of order 1, so the summed reconstruction error of
L_target (and every network input) is dominated by x, y. SkiMo, whose dynamics module
DCSL reuses, normalises maze states before every network (clvrai/skimo skimo_agent.py,
`preprocess`: x, y / 40 - 0.5 and velocities / 10; config/algo/skimo.yaml `ob_norm: false`
turns its running normaliser off). A fixed per-env constant does not carry to our other
tasks, so we take the statistics from the dataset instead:

    mean = mean_t s_t          std = max(sqrt(mean_t (s_t - mean)^2), cfg.data.obs_norm_min_std)

per dimension over ALL N states of the dataset (population std, two-pass, float32 on the
device: jittable and vmappable, so `make_extract` computes them inside its pure train).
The floor keeps (almost) constant dimensions -- an object the data never moves, a joint
at a limit -- from being blown up: a state downstream that moves such a dimension by d
reaches the networks as d / floor, not d / 1e-8. The floor, 1e-2 raw units by default,
is our choice: rolf's running normaliser (SkiMo's robot-learning submodule,
rolf/utils/normalizer.py) floors at eps = 1e-6, which bounds nothing for states the
dataset never shows.

The stats live in the extraction's TrainState (`obs_norm`, saved by Orbax as
{"mean", "std"}); the model sees `normalize(s)` everywhere in extraction (losses and
relabel, through `model_view`), and `skills.SkillSet` maps env states in and O's
predicted target back to raw units, so the termination threshold stays in the units the
paper states.
"""
from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
from flax import struct

from dcsl_jax.data.dataset import Dataset


class ObsNorm(struct.PyTreeNode):
    """Per-dimension shift and scale: model input = (s - mean) / std."""
    mean: jax.Array   # [D] f32
    std: jax.Array    # [D] f32, >= the floor


def obs_norm_stats(observations: jax.Array, min_std: float) -> ObsNorm:
    """Mean and floored population std over the leading axis of [N, D] observations."""
    x = jnp.asarray(observations, jnp.float32)
    mean = jnp.mean(x, axis=0)
    std = jnp.sqrt(jnp.mean(jnp.square(x - mean), axis=0))
    return ObsNorm(mean=mean, std=jnp.maximum(std, jnp.float32(min_std)))


def normalize(obs: jax.Array, norm: Optional[ObsNorm]) -> jax.Array:
    return obs if norm is None else (obs - norm.mean) / norm.std


def denormalize(model_obs: jax.Array, norm: Optional[ObsNorm]) -> jax.Array:
    return model_obs if norm is None else model_obs * norm.std + norm.mean


def model_view(dataset: Dataset, norm: Optional[ObsNorm]) -> Dataset:
    """The dataset as the model sees it: observations normalised (unchanged for None)."""
    if norm is None:
        return dataset
    return dataset.replace(observations=normalize(dataset.observations, norm))


def dataset_obs_norm(dataset: Dataset, cfg) -> Optional[ObsNorm]:
    """The run's normalisation: stats of `dataset` when cfg.data.obs_norm, else None."""
    return obs_norm_stats(dataset.observations, cfg.data.obs_norm_min_std) if cfg.data.obs_norm else None


__all__ = ["ObsNorm", "obs_norm_stats", "normalize", "denormalize", "model_view",
           "dataset_obs_norm"]
