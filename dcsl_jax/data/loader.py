"""Read any supported dataset and validate it: the one function the training code calls.

`load_arrays(path, ...)` accepts a D4RL-layout .hdf5 (D4RL's own files and the ones our
generators write), a Minari dataset folder, or a Minari main_data.hdf5, and returns the
reader dict (observations, actions, timeouts, + rewards/terminals/goals when present)
after checking everything that would otherwise fail later, deep inside a jitted training
step, with an unhelpful message. Every problem is one DatasetError "<path>: <problem>".
Nothing is ever written: files are opened read-only.
"""
from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np

from dcsl_jax.data.d4rl import check_hdf5_file, force_last_timeout, open_hdf5, read_d4rl
from dcsl_jax.data.errors import DatasetError
from dcsl_jax.data.minari import DEFAULT_OBS_KEYS, EPISODE_RE, read_minari

# key -> required rank (observations [N, D], timeouts [N], ...)
RANKS = {"observations": 2, "actions": 2, "timeouts": 1, "rewards": 1, "terminals": 1,
         "goals": 2}
FLOAT_KEYS = ("observations", "actions", "rewards", "goals")


def detect_format(path: str | os.PathLike) -> str:
    """"minari" for a folder or a file of episode_<i> groups, else "d4rl"."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(path, "no such file or directory")
    if path.is_dir():
        return "minari"
    check_hdf5_file(path)
    with open_hdf5(path) as f:
        keys = list(f.keys())
    if "observations" not in keys and any(EPISODE_RE.match(k) for k in keys):
        return "minari"
    return "d4rl"


def read_any(path: str | os.PathLike, obs_keys: Sequence[str]) -> dict[str, np.ndarray]:
    """The reader dict of a D4RL-layout file or a Minari dataset, by what is on disk."""
    if detect_format(path) == "minari":
        return read_minari(path, obs_keys)
    return read_d4rl(path)


def check_shapes(path: Path, arrays: dict[str, np.ndarray]) -> int:
    """Ranks and a common length N of every array; returns N."""
    for key, value in arrays.items():
        rank = RANKS.get(key)
        if rank is not None and value.ndim != rank:
            want = "[N, D]" if rank == 2 else "[N]"
            raise DatasetError(path, f"'{key}' has shape {value.shape}, expected {want}")
    lengths = {key: value.shape[0] for key, value in arrays.items()}
    if len(set(lengths.values())) != 1:
        raise DatasetError(path, f"mismatched lengths: {lengths} (every key needs one row "
                                 "per transition)")
    return lengths["observations"]


def apply_obs_slice(observations: np.ndarray, obs_slice: int | slice | None) -> np.ndarray:
    """obs[:, :k] for an int k (kitchen keeps the first 30 dims, as the paper does), obs[:, s]
    for a slice, unchanged for None."""
    if obs_slice is None:
        return observations
    cols = slice(0, obs_slice) if isinstance(obs_slice, (int, np.integer)) else obs_slice
    return observations[:, cols]


def check_dims(path: Path, arrays: dict[str, np.ndarray], obs_dim: int | None,
               action_dim: int | None, obs_slice) -> None:
    """The preset's observation/action sizes (observations after obs_slice)."""
    got_obs, got_act = arrays["observations"].shape[1], arrays["actions"].shape[1]
    if obs_dim is not None and got_obs != obs_dim:
        sliced = "" if obs_slice is None else f" after obs_slice={obs_slice!r}"
        raise DatasetError(path, f"observations are {got_obs}-dim{sliced}, the preset "
                                 f"expects {obs_dim}")
    if action_dim is not None and got_act != action_dim:
        raise DatasetError(path, f"actions are {got_act}-dim, the preset expects "
                                 f"{action_dim}")


def check_finite(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """No NaN/inf in any float array; the message names the key and both counts.

    Checked after obs_slice: columns the preset drops (kitchen's obs[30:]) may hold
    anything without harming training.
    """
    for key in FLOAT_KEYS:
        if key not in arrays:
            continue
        value = arrays[key]
        n_nan = int(np.isnan(value).sum())
        n_inf = int(np.isinf(value).sum())
        if n_nan or n_inf:
            rows = int((~np.isfinite(value)).reshape(value.shape[0], -1).any(1).sum())
            raise DatasetError(path, f"'{key}' has {n_nan} NaN and {n_inf} inf values "
                                     f"(in {rows} of {value.shape[0]} rows)")


def episode_lengths(timeouts: np.ndarray) -> np.ndarray:
    """Length of every episode, in order (timeouts True at each episode's last step)."""
    ends = np.flatnonzero(force_last_timeout(timeouts))
    return np.diff(np.concatenate([[-1], ends]))


def drop_short_episodes(path: Path, arrays: dict[str, np.ndarray],
                        min_episode_length: int) -> dict[str, np.ndarray]:
    """Arrays without the episodes shorter than `min_episode_length`, with ONE warning
    (a DatasetError when that leaves none).

    An episode with fewer than δmin+1 steps cannot hold a single skill window of δmin
    states plus its target state, so none of its steps can ever be a valid start; it
    would only sit in memory and in the relabel pass. Whole episodes go, so the
    remaining rows stay contiguous episodes with correct timeouts.
    """
    lengths = episode_lengths(arrays["timeouts"])
    short = lengths < min_episode_length
    if not short.any():
        return arrays
    if short.all():      # nothing left: the error alone says it (no warning before it)
        raise DatasetError(path, f"empty dataset: every episode is shorter than "
                                 f"{min_episode_length} steps")
    keep = np.repeat(~short, lengths)
    warnings.warn(f"{path}: dropped {int(short.sum())} of {len(lengths)} episodes shorter "
                  f"than {min_episode_length} steps ({int(lengths[short].sum())} of "
                  f"{len(keep)} steps)", stacklevel=3)
    return {key: value[keep] for key, value in arrays.items()}


def warn_if_unsplit(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Warn when timeouts mark no episode end but terminals mark several.

    The D4RL reader already splits on terminals when timeouts are absent or never set
    (D4RL kitchen); this warning is for other readers' output that still has no timeout
    but several terminals (read as ONE episode). Say so instead of guessing.
    """
    n_timeouts = int(np.asarray(arrays["timeouts"][:-1]).sum())
    n_terminals = int(np.asarray(arrays.get("terminals", np.zeros(0, bool))).sum())
    if n_timeouts == 0 and n_terminals > 1:
        warnings.warn(f"{path}: 'timeouts' marks no episode end but 'terminals' is True at "
                      f"{n_terminals} steps; episodes are split on timeouts only, so the "
                      "file is read as one episode", stacklevel=3)


def load_arrays(path: str | os.PathLike, *, obs_dim: int | None = None,
                action_dim: int | None = None, obs_slice: int | slice | None = None,
                obs_keys: Sequence[str] = DEFAULT_OBS_KEYS,
                min_episode_length: int = 5) -> dict[str, np.ndarray]:
    """Read, check and clean a dataset; raise one DatasetError on the first problem.

    Checks, in order: the path exists and is HDF5 (or a Minari folder); required keys;
    ranks and equal lengths; not empty; obs/action dims for the preset (after
    obs_slice); no NaN/inf; then drops too-short episodes (one counted warning) and
    checks it is still not empty. `min_episode_length` is δmin+1 for a preset (default 5 for δmin=4).
    Returned arrays: observations f32 [N, D], actions f32 [N, A], timeouts bool [N]
    (True at N-1), and rewards f32 [N] / terminals bool [N] / goals f32 [N, G] if present.
    """
    path = Path(path)
    arrays = read_any(path, obs_keys)
    if check_shapes(path, arrays) == 0:
        raise DatasetError(path, "empty dataset (0 transitions)")
    arrays["observations"] = np.ascontiguousarray(apply_obs_slice(arrays["observations"],
                                                                  obs_slice))
    check_dims(path, arrays, obs_dim, action_dim, obs_slice)
    check_finite(path, arrays)
    warn_if_unsplit(path, arrays)
    arrays["timeouts"] = force_last_timeout(arrays["timeouts"])
    return drop_short_episodes(path, arrays, min_episode_length)
