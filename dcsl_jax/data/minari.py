"""Minari datasets: `<dataset folder>/data/main_data.hdf5` with one group per episode.

Each group `episode_<i>` holds `observations` (an array, or for goal-conditioned envs a
group of arrays such as achieved_goal / observation / desired_goal), `actions`,
`rewards`, `terminations`, `truncations`. Minari stores n+1 observations for n actions:
the reset observation plus one after every step. We keep s_0..s_{n-1} and drop the final
observation, so row t of the result is the pair (s_t, a_t) exactly as in a D4RL file;
the final s_n has no action and the skill model never needs a state without one (a
skill target s_{t+H} is required to lie inside the same episode, see data/dataset.py).

Every episode ends with a timeout at its last step, whatever `truncations` says: an
episode group is one trajectory by construction, and the DCSL windows only need to know
where it stops. `terminations` becomes `terminals` (kept as data, never split on).
"""
from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Sequence

import h5py
import numpy as np

from dcsl_jax.data.d4rl import check_hdf5_file, open_hdf5, read_numeric
from dcsl_jax.data.errors import DatasetError

MAIN_DATA = Path("data") / "main_data.hdf5"
EPISODE_RE = re.compile(r"^episode_(\d+)$")
KEY_SLICE_RE = re.compile(r"^(.+)\[(\d*):(\d*)\]$")
DEFAULT_OBS_KEYS = ("achieved_goal", "observation")


def minari_main_file(path: str | os.PathLike) -> Path:
    """The main_data.hdf5 of a Minari dataset folder (or `path` itself if it is a file)."""
    path = Path(path)
    if path.is_dir():
        main = path / MAIN_DATA
        if not main.exists():
            raise DatasetError(path, f"not a Minari dataset folder: no {MAIN_DATA} in it")
        return check_hdf5_file(main)
    return check_hdf5_file(path)


def episode_names(path: Path, f: h5py.File) -> list[str]:
    """The `episode_<i>` groups in numeric order (episode_10 after episode_9)."""
    found = [(int(m.group(1)), k) for k in f.keys() if (m := EPISODE_RE.match(k))]
    if not found:
        raise DatasetError(path, f"no episode_<i> groups (found {sorted(f.keys())[:10]}); "
                                 "not a Minari main_data.hdf5")
    return [k for _, k in sorted(found)]


def flat_columns(x: np.ndarray) -> np.ndarray:
    """[T, ...] -> [T, prod(...)]: scalars per step become one column."""
    return x.reshape(x.shape[0], -1)


def split_key(key: str) -> tuple[str, slice]:
    """``"observation[18:39]"`` -> ("observation", slice(18, 39)); a plain key -> all
    columns. Lets a dict observation be re-ordered by column ranges (kitchen: gym's 59-dim
    ``observation`` -> D4RL's qpos-first layout, ``envs.kitchen.MINARI_OBS_KEYS``)."""
    m = KEY_SLICE_RE.match(key)
    if not m:
        return key, slice(None)
    lo, hi = m.group(2), m.group(3)
    return m.group(1), slice(int(lo) if lo else None, int(hi) if hi else None)


def goal_columns(path: Path, node, name: str) -> np.ndarray:
    """``desired_goal`` as [n+1, G]: an array, or a group of per-task arrays (kitchen)
    concatenated in sorted key order."""
    if isinstance(node, h5py.Dataset):
        return flat_columns(read_numeric(path, node, name, np.float32))
    return np.concatenate([goal_columns(path, node[k], f"{name}/{k}") for k in sorted(node)],
                          axis=1)


def episode_observations(path: Path, ep: h5py.Group, name: str,
                         obs_keys: Sequence[str]) -> tuple[np.ndarray, np.ndarray | None]:
    """(observations [n+1, D], desired goals [n+1, G] or None) of one episode group.

    A dict observation is the concatenation of `obs_keys` in that order (AntMaze:
    achieved_goal(2) + observation(27) = the 29-dim D4RL state); a key may name a column
    range, ``"observation[18:39]"`` (:func:`split_key`); `desired_goal`, when
    present, becomes `goals`. A plain array observation ignores `obs_keys`.
    """
    node = ep["observations"]
    if isinstance(node, h5py.Dataset):
        return flat_columns(read_numeric(path, node, f"{name}/observations", np.float32)), None
    missing = [k for k in obs_keys if split_key(k)[0] not in node]
    if missing:
        raise DatasetError(path, f"{name}/observations is a dict without keys {missing} "
                                 f"(has {sorted(node.keys())}); set obs_keys to the ones to "
                                 "concatenate")
    parts = []
    for k in obs_keys:
        key, cols = split_key(k)
        parts.append(flat_columns(read_numeric(path, node[key], f"{name}/observations/{key}",
                                               np.float32))[:, cols])
    if len({p.shape[0] for p in parts}) != 1:
        raise DatasetError(path, f"{name}/observations: keys {list(obs_keys)} have different "
                                 f"lengths {[p.shape[0] for p in parts]}")
    goals = None
    if "desired_goal" in node:
        goals = goal_columns(path, node["desired_goal"], f"{name}/observations/desired_goal")
    return np.concatenate(parts, axis=1), goals


def read_episode(path: Path, ep: h5py.Group, name: str,
                 obs_keys: Sequence[str]) -> dict[str, np.ndarray]:
    """One episode as aligned rows (s_t, a_t, r_t, terminal_t), t < n; timeout at n-1."""
    for key in ("observations", "actions"):
        if key not in ep:
            raise DatasetError(path, f"{name} is missing '{key}' (has {sorted(ep.keys())})")
    actions = flat_columns(read_numeric(path, ep["actions"], f"{name}/actions", np.float32))
    obs, goals = episode_observations(path, ep, name, obs_keys)
    n = actions.shape[0]
    if obs.shape[0] != n + 1 or (goals is not None and goals.shape[0] != n + 1):
        raise DatasetError(path, f"{name}: {obs.shape[0]} observations for {n} actions; "
                                 "a Minari episode stores n+1 observations for n actions")
    out = {"observations": obs[:n], "actions": actions,
           "timeouts": np.arange(n) == n - 1}
    if goals is not None:
        out["goals"] = goals[:n]
    for key, h5key, dtype in (("rewards", "rewards", np.float32),
                              ("terminals", "terminations", np.bool_)):
        if h5key in ep:
            value = read_numeric(path, ep[h5key], f"{name}/{h5key}", dtype, True)
            if value.shape[0] != n:
                raise DatasetError(path, f"{name}: '{h5key}' has {value.shape[0]} rows for "
                                         f"{n} actions")
            out[key] = value
    return out


def concat_episodes(path: Path, episodes: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Stack episodes; an optional key is kept only if every episode has it."""
    keys = set.intersection(*(set(e) for e in episodes))
    out = {}
    for key in sorted(keys):
        widths = {e[key].shape[1:] for e in episodes}
        if len(widths) != 1:
            raise DatasetError(path, f"episodes disagree on the shape of '{key}': "
                                     f"{sorted(widths)}")
        out[key] = np.concatenate([e[key] for e in episodes], axis=0)
    return out


def read_minari(path: str | os.PathLike,
                obs_keys: Sequence[str] = DEFAULT_OBS_KEYS) -> dict[str, np.ndarray]:
    """Arrays of a Minari dataset folder (or its main_data.hdf5), in the D4RL-reader keys.

    Read-only. Episodes are concatenated in numeric order of their ids; see the module
    docstring for the n+1-observation alignment and the timeout convention.
    """
    main = minari_main_file(path)
    with open_hdf5(main) as f:
        episodes = [read_episode(main, f[name], name, tuple(obs_keys))
                    for name in episode_names(main, f)]
    return concat_episodes(main, episodes)
