"""Skill length relabeling (section 4.2): pure, jit-able, vmap-able over params, chunked.

    H'_t = 1 + (number of CONSECUTIVE alpha = 1, 2, ... with f(s_t, z_t, s_{t+alpha}) > eps)

clipped to [delta_min, delta_max] and to what t's episode has left (s_{t+H'} must exist).

Decisions:
  * The paper's equation says "1 + max{alpha | f > eps}" and its text says "the maximum
    number of consecutive time steps where the similarity remains above eps"; its
    Algorithm 2 breaks at the first alpha with f <= eps and then sets H' = alpha + 1, one
    more than the equation gives. We follow the equation with the consecutive reading
    (count the run of alpha >= 1 before the first failure), as Algorithm 2's break does.
  * z_t is the mean of q (tanh of the pre-tanh mean) on key states at evenly spaced
    offsets of the current H_t: relabel is deterministic (no sampled z).
  * Only alpha <= delta_max - 1 can matter (H' <= delta_max), and alpha never leaves the
    episode. Starts with fewer than delta_min states left cannot hold a skill; they are
    set to delta_min and stay invalid (see data.dataset.valid_starts).
  * Every start is relabeled (Algorithm 2 samples N_sample states; all is the limit).

Cost: psi(s) is computed once per state ([N, 16]); each start then gathers the
delta_max - 1 following psi rows. Chunks of cfg.relabel_chunk starts run under lax.map,
so memory is O(chunk * delta_max * 16) beyond the dataset.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from dcsl_jax.data.dataset import Dataset, even_key_offsets, steps_left
from dcsl_jax.model import apply


def _chunked(fn, n: int, chunk: int):
    """Apply fn to index blocks [chunk] covering 0..n-1 with lax.map; returns [n, ...]."""
    n_chunks = -(-n // chunk)
    idx = jnp.minimum(jnp.arange(n_chunks * chunk, dtype=jnp.int32), n - 1)
    out = jax.lax.map(fn, idx.reshape(n_chunks, chunk))
    return jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:])[:n], out)


def state_reps(params, observations: jax.Array, cfg) -> jax.Array:
    """psi(s) for every state: [N, rep_dim]."""
    chunk = min(cfg.relabel_chunk, observations.shape[0])
    return _chunked(lambda i: apply(cfg, params, "state_rep", observations[i]),
                    observations.shape[0], chunk)


def relabel_skill(params, dataset: Dataset, lengths: jax.Array, left: jax.Array,
                  index: jax.Array, cfg):
    """z_t (the mean skill) for starts `index` from their current lengths: [C, Z].

    `left` is steps_left(dataset) ([N], computed once by the caller).
    """
    n = dataset.size
    h = jnp.minimum(lengths[index], left[index] + 1)   # keep the window inside the episode
    offsets = jax.vmap(even_key_offsets, in_axes=(0, None))(h, cfg.num_key_states)
    key_states = dataset.observations[jnp.minimum(index[:, None] + offsets, n - 1)]
    mean, _ = apply(cfg, params, "skill_encoder", key_states)
    return jnp.tanh(mean)


def similarity_run_lengths(params, dataset: Dataset, lengths: jax.Array, left: jax.Array,
                           psi: jax.Array, index: jax.Array, cfg) -> jax.Array:
    """[C] number of consecutive alpha >= 1 with f(s_t, z_t, s_{t+alpha}) > eps."""
    n = dataset.size
    z = relabel_skill(params, dataset, lengths, left, index, cfg)
    phi = apply(cfg, params, "skill_state_rep", dataset.observations[index], z)   # [C, R]
    alpha = jnp.arange(1, cfg.delta_max, dtype=jnp.int32)                        # [W-1]
    future = jnp.minimum(index[:, None] + alpha[None, :], n - 1)
    sims = jnp.einsum("cr,cwr->cw", phi, psi[future])
    in_episode = alpha[None, :] <= left[index][:, None]
    above = (sims > cfg.eps) & in_episode
    return jnp.sum(jnp.cumprod(above.astype(jnp.int32), axis=1), axis=1)


def clip_lengths(run: jax.Array, left: jax.Array, cfg) -> jax.Array:
    """H' = 1 + run, clipped to [delta_min, delta_max] and to the steps left in the episode."""
    h = jnp.clip(1 + run, cfg.delta_min, cfg.delta_max)
    return jnp.where(left >= cfg.delta_min, jnp.minimum(h, left), cfg.delta_min).astype(jnp.int32)


@functools.partial(jax.jit, static_argnames="cfg")
def relabel(params, dataset: Dataset, lengths: jax.Array, cfg) -> jax.Array:
    """New skill lengths [N] i32 from the learned similarity f (section 4.2).

    Pure and jit-compiled with `cfg` static. To relabel many seeds at once:
    `jax.vmap(lambda p: relabel(p, dataset, lengths, cfg))(stacked_params)`.
    """
    psi = state_reps(params, dataset.observations, cfg)
    left = steps_left(dataset)
    chunk = min(cfg.relabel_chunk, dataset.size)
    run = _chunked(
        lambda idx: similarity_run_lengths(params, dataset, lengths, left, psi, idx, cfg),
        dataset.size, chunk)
    return clip_lengths(run, left, cfg)


def length_stats(lengths: jax.Array, valid: jax.Array) -> dict:
    """Mean and percentiles of H over valid starts (for metrics.csv)."""
    h = lengths.astype(jnp.float32)
    w = valid.astype(jnp.float32)
    count = jnp.maximum(jnp.sum(w), 1.0)
    sorted_h = jnp.sort(jnp.where(valid, h, jnp.inf))
    q = lambda p: sorted_h[jnp.clip(jnp.floor(p * (count - 1)).astype(jnp.int32), 0)]
    return {"H_mean": jnp.sum(h * w) / count, "H_p5": q(0.05), "H_p50": q(0.5),
            "H_p95": q(0.95), "H_min": q(0.0), "H_max": q(1.0), "valid_starts": jnp.sum(w)}
