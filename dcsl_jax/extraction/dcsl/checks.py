"""Input checks of the public extraction functions (`relabel`, `train_step`, `train_chunk`).

Each check reads only static facts -- shapes, dtypes, which parts of a state are present
-- so it runs while jax traces the function: under `jit` once per compilation, under
`vmap` on the per-seed shapes, and never on the device. A failure is a ValueError that
names the argument and says what the Config expects, instead of a wrong result (lengths
of another dataset) or a Flax shape error deep in the model (parameters of another
preset).
"""
from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp

from dcsl_jax.extraction.dcsl.model import init_params


def _shape(what: str, x, shape) -> None:
    """chex's shape check, raised as a ValueError that names `what`."""
    try:
        chex.assert_shape(x, shape)
    except AssertionError:
        raise ValueError(f"{what} has shape {tuple(x.shape)}, expected "
                         f"{tuple(shape)}") from None


def _kind(what: str, x, kind, name: str) -> None:
    if not jnp.issubdtype(x.dtype, kind):
        raise ValueError(f"{what} has dtype {x.dtype}, expected {name}")


def _preset(cfg) -> str:
    return f"cfg ({cfg.data.env}, method {cfg.method})"


def check_dataset(dataset, cfg, name: str = "dataset") -> None:
    """observations [N, cfg.data.obs_dim] float, actions [N, cfg.data.action_dim] float,
    episode_end [N] int."""
    obs, act, end = dataset.observations, dataset.actions, dataset.episode_end
    if obs.ndim != 2 or obs.shape[1] != cfg.data.obs_dim:
        raise ValueError(f"{name}.observations has shape {tuple(obs.shape)}; "
                         f"{_preset(cfg)} expects [N, {cfg.data.obs_dim}]")
    n = obs.shape[0]
    if act.ndim != 2 or act.shape[1] != cfg.data.action_dim:
        raise ValueError(f"{name}.actions has shape {tuple(act.shape)}; {_preset(cfg)} "
                         f"expects [{n}, {cfg.data.action_dim}]")
    _shape(f"{name}.actions", act, (n, cfg.data.action_dim))     # one row per observation
    _shape(f"{name}.episode_end", end, (n,))
    _kind(f"{name}.observations", obs, jnp.floating, "a float type")
    _kind(f"{name}.actions", act, jnp.floating, "a float type")
    _kind(f"{name}.episode_end", end, jnp.integer, "an integer type")


def check_lengths(lengths, dataset, name: str = "lengths") -> None:
    """One integer skill length per transition of `dataset`."""
    _shape(name, lengths, (dataset.observations.shape[0],))
    _kind(name, lengths, jnp.integer, "an integer type (int32)")


@functools.lru_cache(maxsize=32)
def _param_shapes(cfg) -> dict:
    """{path: shape} of the parameters cfg's model has (traced abstractly, no FLOPs)."""
    tree = jax.eval_shape(lambda: init_params(jax.random.PRNGKey(0), cfg))
    leaves, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {jax.tree_util.keystr(p): tuple(x.shape) for p, x in leaves}


def check_params(params, cfg, name: str = "params") -> None:
    """The model's parameter tree for cfg: the same leaves, each of the same shape."""
    want = _param_shapes(cfg)
    leaves, _ = jax.tree_util.tree_flatten_with_path(params)
    have = {jax.tree_util.keystr(p): tuple(jnp.shape(x)) for p, x in leaves}
    missing, extra = sorted(set(want) - set(have)), sorted(set(have) - set(want))
    if missing or extra:
        which = (f"lack {missing[0]}" if missing else f"have {extra[0]}, which it does not")
        raise ValueError(f"{name} are not the parameters of {_preset(cfg)}'s model: they "
                         f"{which} ({len(missing)} missing, {len(extra)} extra leaves)")
    for path, shape in want.items():
        if have[path] != shape:
            raise ValueError(f"{name}{path} has shape {have[path]}; {_preset(cfg)}'s model "
                             f"has {shape} (another preset or network size?)")


def check_state(state, dataset, cfg, name: str = "state") -> None:
    """A TrainState for cfg and dataset: its parameters, lengths, and the optional parts
    exactly when their switch is on."""
    check_params(state.params, cfg, f"{name}.params")
    check_lengths(state.lengths, dataset, f"{name}.lengths")
    for part, on, switch in (("target_params", cfg.model.target_encoder == "ema",
                              "target_encoder='ema'"),
                             ("obs_norm", cfg.data.obs_norm, "obs_norm=True")):
        if (getattr(state, part) is not None) != bool(on):
            has = "has" if getattr(state, part) is not None else "has no"
            raise ValueError(f"{name} {has} {part}, but {_preset(cfg)} has "
                             f"{'' if on else 'not '}{switch}: a state of another Config")


__all__ = ["check_dataset", "check_lengths", "check_params", "check_state"]
