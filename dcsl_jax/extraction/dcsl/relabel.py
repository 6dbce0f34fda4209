"""Skill length relabeling (section 4.2): pure, jit-able, vmap-able over params, chunked.

    H'_t = 1 + (number of CONSECUTIVE alpha = 1, 2, ... with f(s_t, z_t, s_{t+alpha}) > eps)

clipped to [delta_min, delta_max] and to what t's episode has left (s_{t+H'} must exist).
`relabel` is the program; `relabel_stats` describes one relabel on a fixed probe of starts
(relabels.jsonl). `LengthRule` holds the Config fields of the length rule as data, so DCSL
variants that differ only there share one program (extraction/dcsl/variants.py). The readings (Algorithm 2's count, z_t, what eps is compared with) are in
the docstrings below; the argument for each: docs/extraction.md.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dcsl_jax.data.dataset import Dataset, even_key_offsets, steps_left
from dcsl_jax.extraction.dcsl.checks import check_dataset, check_lengths, check_params
from dcsl_jax.extraction.dcsl.losses import phi_logit_rep, psi_logit_rep
from dcsl_jax.extraction.dcsl.model import apply


class LengthRule(NamedTuple):
    """The skill-length rule's Config fields as data (scalars, or [M] on a member axis):
    whether lengths are relabeled at all (use_relabel: DCSL; False: fixed H, the "w/o
    relabel" ablation), the threshold eps, and delta_min (the initial lengths' and the
    relabel's floor). Every program reads these fields through it, so configs that differ
    only here are one program's members (variants.py)."""
    relabel: jax.Array      # bool
    eps: jax.Array          # f32
    delta_min: jax.Array    # i32


def length_rule(cfg) -> LengthRule:
    """cfg's length rule (constants under jit: the same program as reading cfg)."""
    return LengthRule(jnp.asarray(cfg.relabel.use_relabel), jnp.asarray(cfg.relabel.eps, jnp.float32),
                      jnp.asarray(cfg.relabel.delta_min, jnp.int32))


def _chunked(fn, n: int, chunk: int):
    """Apply fn to index blocks [chunk] covering 0..n-1 with lax.map; returns [n, ...]."""
    n_chunks = -(-n // chunk)
    idx = jnp.minimum(jnp.arange(n_chunks * chunk, dtype=jnp.int32), n - 1)
    out = jax.lax.map(fn, idx.reshape(n_chunks, chunk))
    return jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:])[:n], out)


def state_reps(params, observations: jax.Array, cfg) -> jax.Array:
    """psi(s) for every state as the logits use it (losses.psi_logit_rep): [N, rep_dim]."""
    chunk = min(cfg.relabel.relabel_chunk, observations.shape[0])
    return _chunked(lambda i: psi_logit_rep(params, observations[i], cfg),
                    observations.shape[0], chunk)


def relabel_skill(params, dataset: Dataset, lengths: jax.Array, left: jax.Array,
                  index: jax.Array, cfg):
    """z_t (the mean skill) for starts `index` from their current lengths: [C, Z].

    z_t is the mean of q (tanh of the pre-tanh mean) on key states at evenly spaced offsets
    of the current H_t, so relabel is deterministic (no sampled z). `left` is
    steps_left(dataset) ([N], computed once by the caller).
    """
    n = dataset.size
    h = jnp.minimum(lengths[index], left[index] + 1)   # keep the window inside the episode
    offsets = jax.vmap(even_key_offsets, in_axes=(0, None))(h, cfg.model.num_key_states)
    key_states = dataset.observations[jnp.minimum(index[:, None] + offsets, n - 1)]
    mean, _ = apply(cfg, params, "skill_encoder", key_states)
    return jnp.tanh(mean)


def similarity_run_lengths(params, dataset: Dataset, lengths: jax.Array, left: jax.Array,
                           psi: jax.Array, index: jax.Array, cfg, eps=None) -> jax.Array:
    """[C] number of consecutive alpha >= 1 with f(s_t, z_t, s_{t+alpha}) > eps.

    The count stops at the first alpha with f <= eps: the paper's equation ("1 + max{alpha
    | f > eps}") with its text's consecutive reading, as Algorithm 2's break does; not
    Algorithm 2's "H' = alpha + 1" after the break, one more than the equation gives.
    "f" is the NCE logit the loss trains (losses.phi_logit_rep / psi_logit_rep), so eps is
    a threshold on its log-odds. Only alpha <= delta_max - 1 can matter (H' <= delta_max),
    and alpha never leaves the episode. `eps`: the threshold (default cfg.relabel.eps).
    """
    n = dataset.size
    z = relabel_skill(params, dataset, lengths, left, index, cfg)
    phi = phi_logit_rep(params, dataset.observations[index], z, cfg)              # [C, R]
    alpha = jnp.arange(1, cfg.relabel.delta_max, dtype=jnp.int32)                        # [W-1]
    future = jnp.minimum(index[:, None] + alpha[None, :], n - 1)
    sims = jnp.einsum("cr,cwr->cw", phi, psi[future])
    in_episode = alpha[None, :] <= left[index][:, None]
    above = (sims > (cfg.relabel.eps if eps is None else eps)) & in_episode
    return jnp.sum(jnp.cumprod(above.astype(jnp.int32), axis=1), axis=1)


def clip_lengths(run: jax.Array, left: jax.Array, cfg, delta_min=None) -> jax.Array:
    """H' = 1 + run, clipped to [delta_min, delta_max] and to the steps left in the episode.
    Starts with fewer than delta_min states left cannot hold a skill: they are set to
    delta_min and stay invalid (data.dataset.valid_starts). `delta_min` default cfg's."""
    lo = cfg.relabel.delta_min if delta_min is None else delta_min
    h = jnp.clip(1 + run, lo, cfg.relabel.delta_max)
    return jnp.where(left >= lo, jnp.minimum(h, left), lo).astype(jnp.int32)


@functools.partial(jax.jit, static_argnames="cfg")
def relabel(params, dataset: Dataset, lengths: jax.Array, cfg,
            rule: LengthRule | None = None) -> jax.Array:
    """New skill lengths [N] i32 from the learned similarity f (section 4.2).

    Every start is relabeled (Algorithm 2 samples N_sample states; all is the limit).
    psi(s) is computed once per state ([N, 16]); each start then gathers the delta_max - 1
    following psi rows. Chunks of cfg.relabel.relabel_chunk starts run under lax.map, so memory is
    O(chunk * delta_max * 16) beyond the dataset. Pure and jit-compiled with `cfg` static.
    To relabel many seeds at once:
    `jax.vmap(lambda p: relabel(p, dataset, lengths, cfg))(stacked_params)`.
    Arguments that do not fit cfg (parameters of another model, a dataset of other dims,
    lengths of another size or dtype) raise a ValueError naming them, while tracing
    (checks.py). `rule`: eps and delta_min as data (default cfg's; its `relabel` flag is
    the caller's, relabel_state's).
    """
    check_dataset(dataset, cfg)
    check_lengths(lengths, dataset)
    check_params(params, cfg)
    rule = length_rule(cfg) if rule is None else rule
    psi = state_reps(params, dataset.observations, cfg)
    left = steps_left(dataset)
    chunk = min(cfg.relabel.relabel_chunk, dataset.size)
    run = _chunked(
        lambda idx: similarity_run_lengths(params, dataset, lengths, left, psi, idx, cfg,
                                           rule.eps),
        dataset.size, chunk)
    return clip_lengths(run, left, cfg, rule.delta_min)


def masked_quantiles(x: jax.Array, mask: jax.Array, qs) -> jax.Array:
    """Quantiles [len(qs)] of x over mask == 1 (all axes), NumPy's method="lower":
    the sorted value at floor(q (n - 1)). NaN where the mask is empty."""
    x, mask = jnp.ravel(x).astype(jnp.float32), jnp.ravel(mask).astype(bool)
    count = jnp.sum(mask)
    ordered = jnp.sort(jnp.where(mask, x, jnp.inf))
    at = jnp.floor(jnp.asarray(qs, jnp.float32) * (jnp.maximum(count, 1) - 1)).astype(jnp.int32)
    return jnp.where(count > 0, ordered[jnp.clip(at, 0)], jnp.nan)


def length_stats(lengths: jax.Array, valid: jax.Array, cfg=None, delta_min=None) -> dict:
    """Mean and percentiles of H over valid starts (for metrics.csv); with cfg also the
    fractions of valid starts at delta_max and at delta_min (default cfg's)."""
    h = lengths.astype(jnp.float32)
    w = valid.astype(jnp.float32)
    count = jnp.maximum(jnp.sum(w), 1.0)
    p5, p50, p95, lo, hi = masked_quantiles(h, valid, (0.05, 0.5, 0.95, 0.0, 1.0))
    out = {"H_mean": jnp.sum(h * w) / count, "H_p5": p5, "H_p50": p50,
           "H_p95": p95, "H_min": lo, "H_max": hi, "valid_starts": jnp.sum(w)}
    if cfg is not None:
        out["frac_at_max"] = jnp.sum(w * (lengths == cfg.relabel.delta_max)) / count
        lo = cfg.relabel.delta_min if delta_min is None else delta_min
        out["frac_at_min"] = jnp.sum(w * (lengths == lo)) / count
    return out


# ====================================================================== relabel statistics
QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)
PROBE_RANDOM = 8          # random states per probe start (the "random negatives")
PROBE_SEED = 0            # the probe is the same for every run, variant and relabel


class Probe(NamedTuple):
    starts: jax.Array     # [P] i32 start indices with >= delta_min steps left
    randoms: jax.Array    # [P, PROBE_RANDOM] i32 uniform dataset indices


def make_probe(dataset: Dataset, cfg) -> Probe:
    """cfg.relabel.relabel_probe starts (uniform with replacement over the starts that can hold a
    skill, i.e. valid under every relabel) and PROBE_RANDOM uniform states for each, from
    the fixed seed PROBE_SEED (NumPy, on the host: nothing to compile): every relabel, and
    every variant of a study on the same data, looks at the same starts."""
    rng = np.random.default_rng(PROBE_SEED)
    end = np.asarray(dataset.episode_end)
    (table,) = np.nonzero(end - np.arange(len(end)) >= cfg.relabel.delta_min)
    table = table if len(table) else np.zeros(1, np.int64)
    starts = table[rng.integers(0, len(table), cfg.relabel.relabel_probe)]
    randoms = rng.integers(0, len(end), (cfg.relabel.relabel_probe, PROBE_RANDOM))
    return Probe(jnp.asarray(starts, jnp.int32), jnp.asarray(randoms, jnp.int32))


def probe_logits(params, dataset: Dataset, lengths: jax.Array, probe: Probe, cfg):
    """What relabel sees on the probe, with z_t from `lengths` (the lengths relabel used):
    f [P, A] at alpha = 1..A (A = cfg.relabel.relabel_probe_horizon), in_episode [P, A], and
    f_random [P, PROBE_RANDOM] against uniform dataset states."""
    n, left, idx = dataset.size, steps_left(dataset), probe.starts
    z = relabel_skill(params, dataset, lengths, left, idx, cfg)
    phi = phi_logit_rep(params, dataset.observations[idx], z, cfg)
    alpha = jnp.arange(1, cfg.relabel.relabel_probe_horizon + 1, dtype=jnp.int32)
    future = dataset.observations[jnp.minimum(idx[:, None] + alpha[None, :], n - 1)]
    f = jnp.einsum("pr,par->pa", phi, psi_logit_rep(params, future, cfg))
    f_random = jnp.einsum("pr,pkr->pk", phi,
                          psi_logit_rep(params, dataset.observations[probe.randoms], cfg))
    return f, alpha[None, :] <= left[idx][:, None], f_random


@functools.partial(jax.jit, static_argnames="cfg")
def relabel_stats(params, dataset: Dataset, lengths: jax.Array, new_lengths: jax.Array,
                  probe: Probe, cfg) -> dict:
    """Statistics of one relabel `lengths` -> `new_lengths` (pure, jitted).

    Over all valid starts of new_lengths: `hist` [delta_max - delta_min + 1] (counts of
    H = delta_min..delta_max), and length_stats (mean, p5/p50/p95, frac_at_max/min).
    On the probe, with z_t from `lengths` (as relabel computed it) and H = lengths[t]:
      f_pos_b        f(s_t, z_t, s_{t+b}), b the even key offset relabel's z used
      f_pos_window   f(s_t, z_t, s_{t+alpha}) for 1 <= alpha < H (inside the window)
      f_neg_episode  f(s_t, z_t, s_{t+H-1+k}), 1 <= k <= episode_negative_gap, in episode
                     (the same-episode negatives' range, whether they are switched on)
      f_neg_random   f(s_t, z_t, s_r) for PROBE_RANDOM uniform states r
    each as QUANTILES (method "lower"); `first_fail`: QUANTILES of the first alpha <=
    relabel_probe_horizon with f <= eps over the probe starts that have one inside their
    episode, and `frac_fail`: the fraction that do; `f_profile` [3, A]: the 25/50/75 %
    quantiles of f at each alpha over the probe starts whose episode reaches it.
    """
    valid = new_lengths <= steps_left(dataset)
    counts = jnp.zeros(cfg.relabel.delta_max + 1, jnp.float32).at[new_lengths].add(
        valid.astype(jnp.float32))[cfg.relabel.delta_min:]
    f, in_ep, f_random = probe_logits(params, dataset, lengths, probe, cfg)
    h = lengths[probe.starts][:, None]
    alpha = jnp.arange(1, cfg.relabel.relabel_probe_horizon + 1)[None, :]
    offsets = jax.vmap(even_key_offsets, in_axes=(0, None))(h[:, 0], cfg.model.num_key_states)
    b = offsets[:, -2]
    f_b = jnp.take_along_axis(f, jnp.clip(b - 1, 0, f.shape[1] - 1)[:, None], 1)[:, 0]
    fails = (f <= cfg.relabel.eps) & in_ep
    has_fail = jnp.any(fails, -1)
    first = jnp.argmax(fails, -1) + 1
    q = lambda x, m: masked_quantiles(x, m, QUANTILES)
    profile = jax.vmap(lambda col, m: masked_quantiles(col, m, (0.25, 0.5, 0.75)),
                       in_axes=1, out_axes=1)(f, in_ep)
    return {**length_stats(new_lengths, valid, cfg), "hist": counts,
            "f_pos_b": q(f_b, b <= cfg.relabel.relabel_probe_horizon),
            "f_pos_window": q(f, in_ep & (alpha < h)),
            "f_neg_episode": q(f, in_ep & (alpha >= h) & (alpha <= h - 1 + cfg.loss.episode_negative_gap)),
            "f_neg_random": q(f_random, jnp.ones_like(f_random, bool)),
            "first_fail": q(first, has_fail), "frac_fail": jnp.mean(has_fail),
            "f_profile": profile}
