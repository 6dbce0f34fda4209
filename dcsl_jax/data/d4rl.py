"""D4RL-layout HDF5 files: the reader (D4RL's own files and ours) and the writer.

Layout (flat datasets at the root, one row per transition, episodes contiguous):

    observations [N, D]   actions [N, A]   rewards [N]   terminals [N]   timeouts [N]
    infos/goal [N, G]     infos/qpos [N, Q]   infos/qvel [N, V]   (optional group)

Episodes are split on `timeouts` when the file marks at least one: `terminals` marks
"the task was solved / the MDP ended here" in D4RL (AntMaze sets it whenever the ant is at
the goal, mid-episode, and its `timeouts` are set), so splitting on it there would cut real
trajectories apart; it is kept as data. Exception (decision): when `timeouts` is absent or
never True, episodes end at `terminals` -- D4RL's kitchen files
(generate_kitchen_datasets.py) mark each demo's end only in `terminals`, and SPiRL /
SkiMo split kitchen there. The returned `timeouts` are then the file's terminals. Our generators
write this same layout (`write_d4rl`), so one reader serves D4RL files and ours.
"""
from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import Any, Iterator, Mapping

import h5py
import numpy as np

from dcsl_jax.data.errors import DatasetError

REQUIRED_KEYS = ("observations", "actions", "timeouts")  # timeouts: or terminals (above)
# reader output key -> (HDF5 path, dtype, per-step scalar); read only when present.
OPTIONAL_KEYS = {
    "rewards": ("rewards", np.float32, True),
    "terminals": ("terminals", np.bool_, True),
    "goals": ("infos/goal", np.float32, False),
}


def check_hdf5_file(path: str | os.PathLike) -> Path:
    """`path` as a Path if it is an existing HDF5 file, else a DatasetError saying why."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(path, "no such file or directory")
    if not path.is_file():
        raise DatasetError(path, "not a file (a Minari dataset is a folder holding "
                                 "data/main_data.hdf5)")
    if not h5py.is_hdf5(path):
        raise DatasetError(path, "not an HDF5 file (expected a D4RL-layout .hdf5 or a "
                                 "Minari data/main_data.hdf5)")
    return path


@contextlib.contextmanager
def open_hdf5(path: Path) -> Iterator[h5py.File]:
    """``h5py.File(path, "r")``, with the read failures of a damaged file turned into one
    DatasetError: h5py raises OSError (a truncated file fails at open: "truncated file:
    eof = ..., stored_eof = ...") or RuntimeError for what HDF5 cannot read, whether at
    open or while reading inside the ``with`` block. Every reader opens files through this.
    """
    try:
        with h5py.File(path, "r") as f:
            yield f
    except (OSError, RuntimeError) as err:
        detail = " ".join(str(err).split())
        raise DatasetError(path, "unreadable HDF5 file (truncated or corrupt?): "
                                 f"{detail}") from err


def read_numeric(path: Path, node: Any, name: str, dtype,
                 per_step_scalar: bool = False) -> np.ndarray:
    """The whole HDF5 dataset `node` as a numpy array of `dtype`.

    [N, 1] columns (some D4RL files store rewards/terminals that way) become [N], so
    every per-step scalar has the same shape whatever tool wrote the file.
    """
    if not isinstance(node, h5py.Dataset):
        raise DatasetError(path, f"'{name}' is an HDF5 group, expected an array")
    raw = node[()]
    if not (np.issubdtype(raw.dtype, np.number) or raw.dtype == np.bool_):
        raise DatasetError(path, f"'{name}' has non-numeric dtype {raw.dtype}")
    arr = np.asarray(raw, dtype=dtype)
    if per_step_scalar and arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    return arr


def force_last_timeout(timeouts: np.ndarray) -> np.ndarray:
    """Timeouts with the final step marked: the file's last episode ends where it stops.

    D4RL files often leave the trailing, cut-off episode unmarked; without this its steps
    would belong to no episode.
    """
    timeouts = np.asarray(timeouts, dtype=np.bool_).copy()
    if timeouts.ndim == 1 and timeouts.size:
        timeouts[-1] = True
    return timeouts


def read_d4rl(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Arrays of a D4RL-layout file: observations, actions, timeouts (+ rewards,
    terminals, goals when present). Read-only; lengths/values are validated by
    `dcsl_jax.data.loader.load_arrays`, not here.

    Episode ends: `timeouts`; if it is absent or never True, `terminals` (module
    docstring). A file with neither is reported as missing `timeouts`.
    """
    path = check_hdf5_file(path)
    with open_hdf5(path) as f:
        missing = [k for k in REQUIRED_KEYS if k not in f
                   and not (k == "timeouts" and "terminals" in f)]
        if missing:
            if any(k.startswith("episode_") for k in f.keys()):
                raise DatasetError(path, "looks like a Minari main_data.hdf5 (episode_<i> "
                                         "groups); read it with read_minari")
            raise DatasetError(path, f"missing keys {missing} (found {sorted(f.keys())}); "
                                     f"a D4RL-layout file needs {list(REQUIRED_KEYS)}")
        out = {
            "observations": read_numeric(path, f["observations"], "observations", np.float32),
            "actions": read_numeric(path, f["actions"], "actions", np.float32),
        }
        if "timeouts" in f:
            out["timeouts"] = read_numeric(path, f["timeouts"], "timeouts", np.bool_, True)
        for key, (h5key, dtype, scalar) in OPTIONAL_KEYS.items():
            if h5key in f:
                out[key] = read_numeric(path, f[h5key], h5key, dtype, scalar)
    if "terminals" in out and ("timeouts" not in out or not out["timeouts"].any()):
        out["timeouts"] = out["terminals"].copy()  # D4RL kitchen: demo ends in terminals
    out["timeouts"] = force_last_timeout(out["timeouts"])
    return out


def _json_default(obj):
    """JSON for the numpy scalars/arrays that end up in generator metadata."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def metadata_path(path: str | os.PathLike) -> Path:
    """Where the metadata JSON of a dataset file lives: next to it, suffix .json."""
    return Path(path).with_suffix(".json")


def _tmp_name(path: Path) -> Path:
    """A temporary sibling of `path`, unique per process so two writers never share one."""
    return path.with_name(f"{path.name}.{os.getpid()}.tmp")


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = _tmp_name(path)
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_d4rl(path: str | os.PathLike, arrays: Mapping[str, np.ndarray],
               metadata: Mapping[str, Any]) -> Path:
    """Write `arrays` in the D4RL layout to `path`, atomically, plus `<path>.json`.

    Keys containing "/" become groups (`infos/goal` -> group infos, dataset goal).
    The file is written to a temporary sibling and moved over `path` with os.replace,
    so an interrupted run (Ctrl-C, crash, full disk) leaves no partial `path`: a cache
    check that sees the file can trust it. The metadata JSON is written (atomically)
    first; a JSON without its .hdf5 is harmless and is overwritten by the next run.
    The metadata is also stored in the HDF5 root attribute `dcsl_metadata`, so the file
    stays self-describing if the JSON is lost.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(dict(metadata), indent=2, sort_keys=True, default=_json_default)
    _atomic_write_text(metadata_path(path), text + "\n")
    tmp = _tmp_name(path)
    try:
        with h5py.File(tmp, "w") as f:
            for key, value in arrays.items():
                f.create_dataset(key, data=np.asarray(value))
            f.attrs["dcsl_metadata"] = text
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
