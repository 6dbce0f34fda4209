"""DCSL extraction's device side (Algorithm 1): the train state, the jitted step, chunk,
relabel and length summary, and the whole run as one pure function of a PRNG key.

Every program takes cfg as a static argument. A seed sweep is `vmap` of exactly these
functions (extraction/stage.py's `sweep_programs`; `sweep_extract` below): nothing here is
re-implemented on the seed axis.
"""
from __future__ import annotations

import functools
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.flatten_util import ravel_pytree

from dcsl_jax import sharding
from dcsl_jax.config import Config
from dcsl_jax.data.dataset import (Dataset, initial_lengths, sample_batch, sample_starts,
                                   valid_starts)
from dcsl_jax.data.normalize import ObsNorm, dataset_obs_norm, model_view
from dcsl_jax.extraction.dcsl.checks import check_dataset, check_state
from dcsl_jax.extraction.dcsl.losses import state_encoder_params, total_loss
from dcsl_jax.extraction.dcsl.model import init_params
from dcsl_jax.extraction.dcsl.relabel import LengthRule, length_rule, length_stats, relabel
from dcsl_jax.nets import ema_update
from dcsl_jax.runner import chunk_plan


class TrainState(struct.PyTreeNode):
    """Everything a run needs to continue bit-identically; what Orbax saves.

    The two optional parts are None (absent from the pytree and from the checkpoint)
    unless their switch is on:
      target_params  cfg.model.target_encoder="ema": the EMA copy of the state encoder E's
                     variables (`losses.state_encoder_params` shape), L_target's target
      obs_norm       cfg.data.obs_norm: the dataset's per-dim mean / std (data/normalize.py);
                     saved as {"mean", "std"}, read by SkillSet
    """
    params: dict
    opt_state: optax.OptState
    lengths: jax.Array       # [N] i32 skill length H_t per start
    step: jax.Array          # i32 number of updates done
    rng: jax.Array           # PRNG key (raw uint32[2])
    target_params: Optional[dict] = None
    obs_norm: Optional[ObsNorm] = None


def make_optimizer(cfg: Config) -> optax.GradientTransformation:
    """Adam(lr) as in the paper; with cfg.train.flat_optimizer the ~60 parameter leaves are
    updated as one flat vector (same arithmetic, far fewer GPU kernel launches). The
    baselines' settings: cfg.train.optimizer="radam" (SPiRL's default optimizer, spirl/train.py;
    optax's RAdam, betas 0.9 / 0.999 as there) and cfg.train.grad_clip (a global-norm clip
    before the update: SkiMo's AdamAMP grad_clip, config/algo/skimo.yaml)."""
    opt = optax.adam(cfg.train.lr) if cfg.train.optimizer == "adam" else optax.radam(cfg.train.lr)
    if cfg.train.grad_clip is not None:
        opt = optax.chain(optax.clip_by_global_norm(cfg.train.grad_clip), opt)
    return optax.flatten(opt) if cfg.train.flat_optimizer else opt


def init_train_state(rng: jax.Array, cfg: Config, dataset: Dataset,
                     rule: Optional[LengthRule] = None) -> TrainState:
    """Fresh parameters, Adam state, initial lengths H_t = cfg.relabel.init_length (where it fits;
    floor: `rule`'s delta_min, default cfg's)."""
    check_dataset(dataset, cfg)
    rng_params, rng = jax.random.split(rng)
    params = init_params(rng_params, cfg)
    # The EMA target starts as a copy of E (SkiMo: copy_network(model_target, model)).
    target = state_encoder_params(params) if cfg.model.target_encoder == "ema" else None
    return TrainState(params=params, opt_state=make_optimizer(cfg).init(params),
                      lengths=initial_lengths(dataset, cfg,
                                              None if rule is None else rule.delta_min),
                      step=jnp.zeros((), jnp.int32),
                      rng=rng, target_params=target, obs_norm=dataset_obs_norm(dataset, cfg))


def _update(state: TrainState, dataset: Dataset, starts, num_starts, cfg: Config,
            unravel=None):
    """One update; `dataset` is the model's view (normalised when cfg.data.obs_norm). With
    `unravel` (cfg.train.flat_params, inside `_train_chunk`) state.params is the flat vector that
    `unravel` maps back to the parameter tree."""
    rng, rng_batch, rng_loss = jax.random.split(state.rng, 3)
    batch = sample_batch(rng_batch, dataset, state.lengths, starts, num_starts, cfg)
    loss = total_loss if unravel is None else lambda p, *a: total_loss(unravel(p), *a)
    grad_fn = jax.value_and_grad(loss, has_aux=True)
    (_, metrics), grads = grad_fn(state.params, batch, rng_loss, cfg, state.target_params)
    updates, opt_state = make_optimizer(cfg).update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics = {**metrics, "grad_norm": optax.global_norm(grads)}
    step = state.step + 1
    # SkiMo's schedule (skimo_agent.py: `_update_iter += 1; if _update_iter %
    # target_update_freq == 0: soft_copy_network(target, model, tau)`), on E only
    online = params if unravel is None else unravel(params)
    target = (None if state.target_params is None
              else ema_update(state.target_params, state_encoder_params(online),
                              cfg.model.target_ema_tau, due=step % cfg.model.target_ema_every == 0))
    return state.replace(params=params, opt_state=opt_state, step=step, rng=rng,
                         target_params=target), metrics


@functools.partial(jax.jit, static_argnames="cfg")
def train_step(state: TrainState, dataset: Dataset, cfg: Config):
    """One gradient step on a batch of valid skill windows: (state, metrics). A state or
    dataset that does not fit cfg raises a ValueError naming it, while tracing."""
    check_dataset(dataset, cfg)
    check_state(state, dataset, cfg)
    data = model_view(dataset, state.obs_norm)
    return _update(state, data, *sample_starts(dataset, state.lengths, cfg), cfg)


@functools.partial(jax.jit, static_argnames="cfg")
def train_chunk(state: TrainState, dataset: Dataset, cfg: Config, num_active):
    """cfg.chunk_steps updates in one lax.scan; steps >= num_active are masked out (state
    unchanged), so a run's last partial chunk compiles nothing new. Returns (state,
    metrics averaged over the active steps). The valid-start table and the model's view
    of the dataset (normalised when cfg.data.obs_norm) are built once per chunk. Checked as
    train_step."""
    check_dataset(dataset, cfg)
    check_state(state, dataset, cfg)
    starts, num_starts = sample_starts(dataset, state.lengths, cfg)
    dataset = model_view(dataset, state.obs_norm)
    # cfg.train.flat_params: the scan carries the parameters as the one vector flattened Adam
    # already works on (same order, same Adam state), so no per-leaf op is left in a step
    unravel = None
    if cfg.train.flat_params:
        flat, unravel = ravel_pytree(state.params)
        state = state.replace(params=flat)

    def body(carry, i):
        new, metrics = _update(carry, dataset, starts, num_starts, cfg, unravel)
        active = i < num_active
        carry = jax.tree_util.tree_map(lambda a, b: jnp.where(active, a, b), new, carry)
        return carry, jax.tree_util.tree_map(lambda m: jnp.where(active, m, 0.0), metrics)

    state, metrics = jax.lax.scan(body, state, jnp.arange(cfg.chunk_steps),
                                  unroll=cfg.train.scan_unroll)
    if unravel is not None:
        state = state.replace(params=unravel(state.params))
    count = jnp.maximum(jnp.minimum(num_active, cfg.chunk_steps), 1).astype(jnp.float32)
    return state, jax.tree_util.tree_map(lambda m: jnp.sum(m, 0) / count, metrics)


@functools.partial(jax.jit, static_argnames="cfg")
def relabel_state(state: TrainState, dataset: Dataset, cfg: Config,
                  rule: Optional[LengthRule] = None) -> TrainState:
    """The state with its lengths relabeled by the current similarity function, on the
    states the losses see (normalised when cfg.data.obs_norm), as its length rule says (`rule`,
    default cfg's): unchanged under a fixed-length rule (use_relabel False)."""
    rule = length_rule(cfg) if rule is None else rule
    data = model_view(dataset, state.obs_norm)
    new = relabel(state.params, data, state.lengths, cfg, rule)
    return state.replace(lengths=jnp.where(rule.relabel, new, state.lengths))


@functools.partial(jax.jit, static_argnames="cfg")
def lengths_summary(lengths, dataset: Dataset, cfg: Config,
                    rule: Optional[LengthRule] = None) -> dict:
    """Mean, percentiles and range of the lengths over the valid starts (the fraction at
    delta_min: `rule`'s, default cfg's)."""
    return length_stats(lengths, valid_starts(dataset, lengths), cfg,
                        None if rule is None else rule.delta_min)


def make_extract(cfg: Config, dataset: Dataset):
    """The whole extraction as one pure function: `train(rng, rule=None) -> (TrainState,
    metrics per chunk)`, cfg.train.steps updates in lax.scan chunks with the relabels of
    Algorithm 1; `rule` (relabel.LengthRule, default cfg's) makes the length rule data, so
    DCSL variants are `vmap(train)(keys, rules)` (variants.py).

    A seed sweep is `jax.jit(jax.vmap(train))(keys)`: one program, one dataset on the
    device, each seed its own params, optimizer state, lengths and PRNG stream. Relabels
    fall on the same chunks for every seed, so the relabel branch is chosen by the
    (unbatched) chunk schedule, not by the (batched) step counter: under vmap it stays a
    real branch. Equal to `extract(cfg, dataset=dataset)` with `cfg.train.seed` = the key's seed
    (tested)."""
    plan = np.array(chunk_plan(0, cfg.train.steps, cfg.chunk_steps, cfg.train.checkpoint_every), np.int32)
    relabel_after = cfg.relabel.use_relabel & (np.cumsum(plan) % cfg.relabel.relabel_every == 0)

    def train(rng, rule=None):
        state = init_train_state(rng, cfg, dataset, rule)

        def body(state, xs):
            n, again = xs
            state, metrics = train_chunk(state, dataset, cfg, n)
            state = jax.lax.cond(again, lambda s: relabel_state(s, dataset, cfg, rule),
                                 lambda s: s, state)
            return state, metrics
        return jax.lax.scan(body, state, (jnp.asarray(plan), jnp.asarray(relabel_after)))
    return train


def sweep_extract(cfg: Config, dataset: Dataset, keys: jax.Array, mesh=None):
    """A seed sweep of the whole extraction: `make_extract`'s train vmapped over `keys`
    [S, 2], returning (TrainState, metrics) with a leading seed axis. With a mesh of
    several devices (sharding.seed_mesh) the seeds are split over them (S must be a
    multiple of the device count) and the dataset is replicated: one copy per device,
    passed as an argument (not baked into the program as a constant). One call, no
    checkpoints (under the runner: extraction/stage.py)."""
    sweep = sharding.seed_vmap(lambda key, data: make_extract(cfg, data)(key), mesh,
                               in_axes=(0, None))
    if mesh is not None and mesh.size > 1:
        sharding.check_even(keys.shape[0], mesh)
        keys, dataset = sharding.shard_seeds(keys, mesh), sharding.replicate(dataset, mesh)
    return sweep(keys, dataset)
