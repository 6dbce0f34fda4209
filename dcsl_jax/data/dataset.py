"""The Dataset pytree and the sampling of skill windows (pure jnp, jit-able).

A Dataset holds N transitions as flat device arrays; episodes are contiguous and
`episode_end[t]` is the index of the last step of the episode that holds t. Skill lengths
`H_t` are *not* part of it: they change at every relabel and live in the train state.

A start t is valid iff t + H_t <= episode_end[t]: the window s_t..s_{t+H_t-1} and the
skill target state s_{t+H_t} (used by L_target) all lie in t's episode.
"""
from __future__ import annotations

from typing import Optional

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class Dataset:
    observations: jax.Array            # [N, D] f32
    actions: jax.Array                 # [N, A] f32
    episode_end: jax.Array             # [N] i32: index of the last step of t's episode
    rewards: Optional[jax.Array] = None
    terminals: Optional[jax.Array] = None
    goals: Optional[jax.Array] = None

    @property
    def size(self) -> int:
        return self.observations.shape[0]

    @property
    def obs_dim(self) -> int:
        return self.observations.shape[1]

    @property
    def action_dim(self) -> int:
        return self.actions.shape[1]


def episode_end_from_timeouts(timeouts: np.ndarray) -> np.ndarray:
    """episode_end[t] = index of the first timeout at or after t (the last index ends one)."""
    timeouts = np.asarray(timeouts, bool).copy()
    timeouts[-1] = True
    ends = np.flatnonzero(timeouts)
    return ends[np.searchsorted(ends, np.arange(len(timeouts)))].astype(np.int32)


def from_arrays(arrays: dict) -> Dataset:
    """A device Dataset from the loader's numpy dict (keys as in data/d4rl.py)."""
    opt = lambda k, dt: None if arrays.get(k) is None else jnp.asarray(arrays[k], dt)
    return Dataset(
        observations=jnp.asarray(arrays["observations"], jnp.float32),
        actions=jnp.asarray(arrays["actions"], jnp.float32),
        episode_end=jnp.asarray(episode_end_from_timeouts(arrays["timeouts"])),
        rewards=opt("rewards", jnp.float32),
        terminals=opt("terminals", jnp.bool_),
        goals=opt("goals", jnp.float32),
    )


def steps_left(dataset: Dataset) -> jax.Array:
    """[N] number of states after t in its episode: H_t may be at most this."""
    return dataset.episode_end - jnp.arange(dataset.size, dtype=jnp.int32)


def initial_lengths(dataset: Dataset, cfg, delta_min=None) -> jax.Array:
    """H_t = init_length everywhere it fits, else the longest that fits (>= delta_min).

    The paper sets every initial length to the same H. Near episode ends that H would not
    fit; keeping it would make the last H - delta_min starts of every episode unusable
    until the first relabel, so we shorten those (never below delta_min; starts with
    fewer than delta_min steps left are simply invalid). `delta_min`: default cfg's (a
    traced value where one program serves several length rules).
    """
    left = steps_left(dataset)
    lo = cfg.relabel.delta_min if delta_min is None else delta_min
    return jnp.clip(jnp.minimum(cfg.relabel.init_length, left), lo).astype(jnp.int32)


def valid_starts(dataset: Dataset, lengths: jax.Array) -> jax.Array:
    """[N] bool: t + H_t <= episode_end[t]."""
    return lengths <= steps_left(dataset)


def start_table(valid: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Indices of valid starts packed to the front (static size N) and their count.

    Built once per chunk of training steps (lengths only change at relabel, which falls on
    chunk boundaries), so each step samples in O(batch) instead of O(N).
    """
    (idx,) = jnp.nonzero(valid, size=valid.shape[0], fill_value=0)
    return idx.astype(jnp.int32), jnp.sum(valid).astype(jnp.int32)


def sample_starts(dataset: Dataset, lengths: jax.Array, cfg) -> tuple[jax.Array, jax.Array]:
    """The start table training samples from: starts whose skill fits its episode, or with
    cfg.loss.skill_sequence = L > 1 (SkiMo's rows of L consecutive skills; fixed lengths H)
    starts t with t + L H <= episode_end[t], so every skill of the row and its target lie
    in t's episode."""
    span = lengths if cfg.loss.skill_sequence == 1 else lengths * cfg.loss.skill_sequence
    return start_table(valid_starts(dataset, span))


def random_key_offsets(rng: jax.Array, length: jax.Array, num_key_states: int,
                       max_length: int) -> jax.Array:
    """Sorted offsets [K] of the key states of one window of `length` states.

    Offsets 0 and length-1 (s_t and s_{t+H_t-1}), plus K-2 distinct intermediate offsets
    drawn uniformly without replacement from 1..length-2 (the paper's 0 < a < b < H_t-1).
    Drawn as the K-2 smallest of i.i.d. uniform scores over the allowed positions, so one
    function serves every K (the key-state ablation uses 10).
    """
    pos = jnp.arange(max_length)
    scores = jax.random.uniform(rng, (max_length,))
    scores = jnp.where((pos >= 1) & (pos <= length - 2), scores, jnp.inf)
    middle = jnp.sort(jnp.argsort(scores)[: num_key_states - 2])
    return jnp.concatenate([jnp.zeros(1, middle.dtype), middle,
                            (length - 1)[None].astype(middle.dtype)])


def even_key_offsets(length: jax.Array, num_key_states: int) -> jax.Array:
    """Deterministic key offsets for relabeling: round(i (H-1) / (K-1)), i = 0..K-1.

    The paper draws a, b at random in training and does not say what relabel uses; we
    use evenly spaced ones so that relabel is a deterministic function of (params, H).
    Distinct whenever H >= K (Config enforces delta_min >= K).
    """
    i = jnp.arange(num_key_states)
    return jnp.round(i * (length - 1) / (num_key_states - 1)).astype(jnp.int32)


@chex.dataclass(frozen=True)
class SkillBatch:
    """One batch of skill windows (B windows, W = delta_max padded steps)."""
    index: jax.Array          # [B] start t
    length: jax.Array         # [B] H_t
    key_states: jax.Array     # [B, K, D]
    key_offsets: jax.Array    # [B, K]
    window_obs: jax.Array     # [B, W, D] s_t .. s_{t+W-1} (clipped at the dataset end)
    window_actions: jax.Array  # [B, W, A]
    key_actions: jax.Array    # [B, K, A]
    window_mask: jax.Array    # [B, W] f32: 1 for offsets < H_t
    target_state: jax.Array   # [B, D] s_{t+H_t}
    positive_state: jax.Array  # [B, D] s_{t+b}: the last intermediate key state
    # same-episode negatives (cfg.loss.episode_negatives = M > 0; None when off)
    negative_index: Optional[jax.Array] = None   # [B, M] i32 t + H_t - 1 + k
    negative_states: Optional[jax.Array] = None  # [B, M, D]
    negative_mask: Optional[jax.Array] = None    # [B, M] f32: 1 where inside t's episode


def sample_batch(rng: jax.Array, dataset: Dataset, lengths: jax.Array,
                 starts: jax.Array, num_starts: jax.Array, cfg) -> SkillBatch:
    """Sample `cfg.train.batch_size` skill windows uniformly from the valid starts. With
    cfg.loss.skill_sequence = L > 1, `cfg.train.batch_size` rows of L consecutive skills (start t,
    t + H, ..., t + (L-1) H, H = the fixed length; `starts` from `sample_starts`) as
    B * L windows, row-major: window b * L + l is skill l of row b."""
    rng_idx, rng_key = jax.random.split(rng)
    pick = jax.random.randint(rng_idx, (cfg.train.batch_size,), 0, jnp.maximum(num_starts, 1))
    index = starts[pick]
    if cfg.loss.skill_sequence > 1:
        steps = jnp.arange(cfg.loss.skill_sequence, dtype=index.dtype) * cfg.relabel.init_length
        index = (index[:, None] + steps[None, :]).reshape(-1)
    length = lengths[index]
    offsets = jax.vmap(random_key_offsets, in_axes=(0, 0, None, None))(
        jax.random.split(rng_key, index.shape[0]), length, cfg.model.num_key_states, cfg.relabel.delta_max)
    batch = gather_windows(dataset, index, length, offsets, cfg.relabel.delta_max)
    if cfg.loss.episode_negatives > 0:
        # its own stream (fold_in), so the windows drawn are those of the switch off
        neg_index, neg_mask = episode_negative_index(jax.random.fold_in(rng, 1), dataset,
                                                     index, length, cfg)
        batch = batch.replace(negative_index=neg_index, negative_mask=neg_mask,
                              negative_states=dataset.observations[neg_index])
    return batch


def episode_negative_index(rng: jax.Array, dataset: Dataset, index: jax.Array,
                           length: jax.Array, cfg) -> tuple[jax.Array, jax.Array]:
    """Same-episode negatives of windows (index, length): indices [B, M] and mask [B, M].

    Negative m of window t is s_{t+H_t-1+k}, k ~ U{1..cfg.loss.episode_negative_gap} i.i.d.
    (M = cfg.loss.episode_negatives, with replacement): a state of t's own episode that lies
    past the window s_t..s_{t+H_t-1}, so k = 1 is s_{t+H_t} (the target state). The paper
    (eq. 3) draws negatives from "states of other skill trajectories" and its Figure 2
    marks them on the skill's own trajectory; these are such states right after the
    skill, where relabeling must decide whether the behaviour goes on. Uniform k over a
    range as long as delta_max covers every alpha relabel can look at past H_t. Where the
    episode ends first (t + H_t - 1 + k > episode_end[t]) the negative is masked (index
    clipped to the episode end, mask 0); a window ending at its episode's end has none.
    """
    k = jax.random.randint(rng, (index.shape[0], cfg.loss.episode_negatives), 1,
                           cfg.loss.episode_negative_gap + 1)
    want = index[:, None] + length[:, None] - 1 + k
    end = dataset.episode_end[index][:, None]
    return jnp.minimum(want, end).astype(jnp.int32), (want <= end).astype(jnp.float32)


def gather_windows(dataset: Dataset, index: jax.Array, length: jax.Array,
                   key_offsets: jax.Array, window: int) -> SkillBatch:
    """Gather everything the losses need for starts `index` with lengths `length`."""
    last = dataset.size - 1
    obs, act = dataset.observations, dataset.actions
    steps = jnp.arange(window)
    window_idx = jnp.minimum(index[:, None] + steps[None, :], last)
    key_idx = jnp.minimum(index[:, None] + key_offsets, last)
    return SkillBatch(
        index=index,
        length=length,
        key_states=obs[key_idx],
        key_offsets=key_offsets,
        window_obs=obs[window_idx],
        window_actions=act[window_idx],
        key_actions=act[key_idx],
        window_mask=(steps[None, :] < length[:, None]).astype(jnp.float32),
        target_state=obs[jnp.minimum(index + length, last)],
        positive_state=obs[key_idx[:, -2]],
    )
