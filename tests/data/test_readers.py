"""Readers and validation of the data layer on tiny real HDF5 files (D4RL and Minari layout)."""
from __future__ import annotations

import json
import os
import warnings

import h5py
import numpy as np
import pytest

from dcsl_jax.data.d4rl import metadata_path, read_d4rl, write_d4rl
from dcsl_jax.data.errors import DatasetError
from dcsl_jax.data.loader import episode_lengths, load_arrays
from dcsl_jax.data.minari import read_minari


# ------------------------------------------------------------------ file builders
def d4rl_arrays(lengths=(10, 10), obs_dim=4, act_dim=2, seed=0):
    """Episodes of the given lengths; timeouts at each end, terminals mid-episode."""
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    timeouts = np.zeros(n, bool)
    timeouts[np.cumsum(lengths) - 1] = True
    terminals = np.zeros(n, bool)
    terminals[::4] = True                 # "goal reached" flags that must not split
    return {
        "observations": rng.normal(size=(n, obs_dim)).astype(np.float32),
        "actions": rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32),
        "rewards": rng.normal(size=n).astype(np.float32),
        "terminals": terminals,
        "timeouts": timeouts,
        "infos/goal": rng.normal(size=(n, 2)).astype(np.float32),
    }


def write_h5(path, arrays):
    """A plain h5py writer, independent of write_d4rl, so the reader is tested on its own."""
    with h5py.File(path, "w") as f:
        for key, value in arrays.items():
            f.create_dataset(key, data=value)
    return path


def minari_episode(f, i, n, obs, extra_obs=None, terminal_at=None, seed=0):
    rng = np.random.default_rng(seed + i)
    g = f.create_group(f"episode_{i}")
    if isinstance(obs, dict):
        og = g.create_group("observations")
        for key, value in obs.items():
            og.create_dataset(key, data=value)
    else:
        g.create_dataset("observations", data=obs)
    g.create_dataset("actions", data=rng.uniform(-1, 1, size=(n, 2)))
    g.create_dataset("rewards", data=np.arange(n, dtype=np.float64) + 100 * i)
    term = np.zeros(n, bool)
    if terminal_at is not None:
        term[terminal_at] = True
    g.create_dataset("terminations", data=term)
    g.create_dataset("truncations", data=np.arange(n) == n - 1)
    g.create_group("infos")
    return g


def write_minari(folder, lengths, dict_obs=False):
    """A Minari dataset folder; observation row t of episode i is [i, t, ...] so alignment shows."""
    (folder / "data").mkdir(parents=True)
    with h5py.File(folder / "data" / "main_data.hdf5", "w") as f:
        for i, n in enumerate(lengths):
            t = np.arange(n + 1, dtype=np.float64)
            if dict_obs:
                obs = {
                    "achieved_goal": np.stack([np.full(n + 1, i), t], 1),           # 2
                    "observation": np.stack([t, t + 0.5, np.full(n + 1, -i)], 1),   # 3
                    "desired_goal": np.stack([np.full(n + 1, 7.0 + i), t], 1),      # 2
                }
            else:
                obs = np.stack([np.full(n + 1, i), t, t * 2], 1)
            minari_episode(f, i, n, obs, terminal_at=1)
    return folder


def snapshot(path):
    return path.read_bytes(), os.stat(path).st_mtime_ns


# ------------------------------------------------------------------ D4RL layout
def test_d4rl_shapes_dtypes_and_goals(tmp_path):
    path = write_h5(tmp_path / "d.hdf5", d4rl_arrays((10, 10)))
    out = load_arrays(path, obs_dim=4, action_dim=2)
    assert out["observations"].shape == (20, 4) and out["observations"].dtype == np.float32
    assert out["actions"].shape == (20, 2) and out["actions"].dtype == np.float32
    assert out["rewards"].shape == (20,) and out["terminals"].dtype == np.bool_
    assert out["goals"].shape == (20, 2)


def test_d4rl_splits_on_timeouts_not_terminals(tmp_path):
    arrays = d4rl_arrays((12, 8))
    path = write_h5(tmp_path / "d.hdf5", arrays)
    out = load_arrays(path)
    assert list(episode_lengths(out["timeouts"])) == [12, 8]
    np.testing.assert_array_equal(out["terminals"], arrays["terminals"])   # kept as data
    assert out["terminals"].sum() > 2


def test_d4rl_last_step_forced_timeout_and_column_vectors(tmp_path):
    arrays = d4rl_arrays((10, 7))
    arrays["timeouts"][-1] = False                          # trailing cut-off episode
    arrays["rewards"] = arrays["rewards"][:, None].astype(np.float64)   # [N, 1] float64
    path = write_h5(tmp_path / "d.hdf5", arrays)
    raw = read_d4rl(path)
    assert raw["timeouts"][-1] and raw["rewards"].shape == (17,)
    assert list(episode_lengths(load_arrays(path)["timeouts"])) == [10, 7]


def test_obs_slice_keeps_first_dims(tmp_path):
    arrays = d4rl_arrays((10, 10), obs_dim=60)
    path = write_h5(tmp_path / "kitchen.hdf5", arrays)
    out = load_arrays(path, obs_dim=30, obs_slice=30)
    np.testing.assert_array_equal(out["observations"], arrays["observations"][:, :30])
    with pytest.raises(DatasetError, match="60-dim"):
        load_arrays(path, obs_dim=30)


def test_write_d4rl_roundtrip_metadata_and_no_tmp(tmp_path):
    arrays = d4rl_arrays((6, 6))
    arrays["infos/qpos"] = np.zeros((12, 2))
    path = write_d4rl(tmp_path / "sub" / "gen.hdf5", arrays, {"seed": np.int64(3), "x": 1.5})
    out = read_d4rl(path)
    np.testing.assert_array_equal(out["observations"], arrays["observations"])
    np.testing.assert_array_equal(out["goals"], arrays["infos/goal"])
    with h5py.File(path, "r") as f:
        assert "qpos" in f["infos"] and json.loads(f.attrs["dcsl_metadata"])["seed"] == 3
    assert json.loads(metadata_path(path).read_text()) == {"seed": 3, "x": 1.5}
    assert sorted(p.name for p in path.parent.iterdir()) == ["gen.hdf5", "gen.json"]


def test_write_d4rl_interrupted_leaves_no_file(tmp_path):
    class Boom:
        def __array__(self, *a, **k):
            raise KeyboardInterrupt

    target = tmp_path / "gen.hdf5"
    with pytest.raises(KeyboardInterrupt):
        write_d4rl(target, {"observations": np.zeros((3, 2)), "actions": Boom()}, {})
    assert not target.exists()
    assert not [p for p in tmp_path.iterdir() if p.suffix == ".tmp"]


# ------------------------------------------------------------------ Minari layout
def test_minari_drops_final_observation_and_orders_episodes(tmp_path):
    lengths = [6] * 11 + [5]                                # episode_10, episode_11 exist
    folder = write_minari(tmp_path / "ds", lengths)
    out = load_arrays(folder, obs_dim=3, action_dim=2)
    n = sum(lengths)
    assert out["observations"].shape == (n, 3)
    assert list(episode_lengths(out["timeouts"])) == lengths
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    # row t of episode i is s_t (t < n_i): episode id in column 0, t in column 1
    np.testing.assert_array_equal(out["observations"][starts, 0], np.arange(len(lengths)))
    np.testing.assert_array_equal(out["observations"][starts, 1], 0)
    np.testing.assert_array_equal(out["observations"][starts + 4, 1], 4)
    ends = np.cumsum(lengths) - 1
    np.testing.assert_array_equal(out["observations"][ends, 1], np.array(lengths) - 1)
    np.testing.assert_array_equal(out["rewards"][starts], 100 * np.arange(len(lengths)))
    assert out["terminals"][starts + 1].all() and out["terminals"].sum() == len(lengths)
    # the main file itself reads the same
    direct = read_minari(folder / "data" / "main_data.hdf5")
    np.testing.assert_array_equal(direct["observations"], out["observations"])


def test_minari_dict_observations_concatenate_in_obs_keys_order(tmp_path):
    folder = write_minari(tmp_path / "ant", [6, 7], dict_obs=True)
    out = load_arrays(folder, obs_dim=5, obs_keys=("achieved_goal", "observation"))
    with h5py.File(folder / "data" / "main_data.hdf5", "r") as f:
        ob = f["episode_1/observations"]
        want = np.concatenate([ob["achieved_goal"][:7], ob["observation"][:7]], 1)
        goal = ob["desired_goal"][:7]
    np.testing.assert_allclose(out["observations"][6:], want)
    np.testing.assert_allclose(out["goals"][6:], goal)
    rev = load_arrays(folder, obs_keys=("observation", "achieved_goal"))
    np.testing.assert_allclose(rev["observations"][6:], np.concatenate([want[:, 2:],
                                                                        want[:, :2]], 1))


def test_minari_missing_obs_key_is_named(tmp_path):
    folder = write_minari(tmp_path / "ant", [6], dict_obs=True)
    with pytest.raises(DatasetError, match="without keys \\['qpos'\\]"):
        load_arrays(folder, obs_keys=("qpos",))


def test_minari_misaligned_observations(tmp_path):
    (tmp_path / "bad" / "data").mkdir(parents=True)
    main = tmp_path / "bad" / "data" / "main_data.hdf5"
    with h5py.File(main, "w") as f:
        minari_episode(f, 0, 6, np.zeros((6, 3)))          # n observations, not n+1
    with pytest.raises(DatasetError, match="6 observations for 6 actions") as err:
        load_arrays(tmp_path / "bad")
    assert str(main) in str(err.value)


# ------------------------------------------------------------------ errors
def _nan_file(p):
    a = d4rl_arrays((10,))
    a["observations"][2, 1] = np.nan
    a["observations"][5, 0] = np.nan
    a["actions"][0, 0] = np.inf
    return write_h5(p, a)


def _mismatch_file(p):
    a = d4rl_arrays((10,))
    a["actions"] = a["actions"][:9]
    return write_h5(p, a)


def _missing_file(p):
    a = d4rl_arrays((10,))
    del a["timeouts"], a["terminals"]   # with terminals, those end episodes (kitchen)
    return write_h5(p, a)


def _empty_file(p):
    return write_h5(p, {"observations": np.zeros((0, 4), np.float32),
                        "actions": np.zeros((0, 2), np.float32),
                        "timeouts": np.zeros(0, bool)})


ERROR_CASES = {
    "missing file": (lambda p: p, {}, "no such file"),
    "not hdf5": (lambda p: (p.write_text("obs,act\n1,2\n"), p)[1], {}, "not an HDF5 file"),
    "missing keys": (_missing_file, {}, "missing keys \\['timeouts'\\]"),
    "mismatched lengths": (_mismatch_file, {}, "mismatched lengths"),
    "nan": (_nan_file, {}, "'observations' has 2 NaN and 0 inf"),
    "wrong obs dim": (lambda p: write_h5(p, d4rl_arrays((10,))), {"obs_dim": 29},
                      "observations are 4-dim, the preset expects 29"),
    "wrong action dim": (lambda p: write_h5(p, d4rl_arrays((10,))), {"action_dim": 8},
                         "actions are 2-dim, the preset expects 8"),
    "empty": (_empty_file, {}, "empty dataset \\(0 transitions\\)"),
    "empty after drop": (lambda p: write_h5(p, d4rl_arrays((3, 2))), {},
                         "every episode is shorter than 5"),
}


@pytest.mark.parametrize("case", list(ERROR_CASES))
def test_bad_input_one_clear_error_and_file_untouched(tmp_path, case):
    make, kwargs, problem = ERROR_CASES[case]
    path = make(tmp_path / "data.hdf5")
    before = snapshot(path) if path.exists() else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(DatasetError, match=problem) as err:
            load_arrays(path, **kwargs)
    assert str(err.value).startswith(f"{path}: ")
    assert err.value.path == str(path)
    if before is not None:
        assert snapshot(path) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ([path.name] if before else [])


def test_inf_is_counted_per_key(tmp_path):
    a = d4rl_arrays((10,))
    a["rewards"][[1, 3, 4]] = -np.inf
    path = write_h5(tmp_path / "d.hdf5", a)
    with pytest.raises(DatasetError, match="'rewards' has 0 NaN and 3 inf"):
        load_arrays(path)


def test_short_episodes_dropped_with_one_counted_warning(tmp_path):
    arrays = d4rl_arrays((10, 3, 2, 10))
    path = write_h5(tmp_path / "d.hdf5", arrays)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = load_arrays(path, min_episode_length=5)
    assert len(caught) == 1
    message = str(caught[0].message)
    assert "dropped 2 of 4 episodes" in message and "(5 of 25 steps)" in message
    assert list(episode_lengths(out["timeouts"])) == [10, 10]
    keep = np.r_[0:10, 15:25]
    np.testing.assert_array_equal(out["observations"], arrays["observations"][keep])


def test_timeouts_without_episode_ends_split_on_terminals(tmp_path):
    # decision (D4RL kitchen files): timeouts never set -> terminals end episodes
    arrays = d4rl_arrays((20,))
    arrays["timeouts"][:] = False
    path = write_h5(tmp_path / "d.hdf5", arrays)
    out = load_arrays(path, min_episode_length=1)
    np.testing.assert_array_equal(np.flatnonzero(out["timeouts"][:-1]),
                                  np.flatnonzero(arrays["terminals"][:-1]))


def test_dataset_error_forms():
    assert str(DatasetError("a.h5", "bad")) == "a.h5: bad"
    err = DatasetError("antmaze: no generator")
    assert (err.path, err.problem) == ("antmaze", "no generator")
    assert isinstance(err, ValueError)


def test_load_dataset_without_a_preset_takes_the_file_as_it_is(tmp_path):
    # no cfg: dims come from the file (7-dim obs, 3-dim actions; pointmaze would expect 4/2)
    from dcsl_jax.presets import get_config
    from dcsl_jax.data import load_dataset
    path = write_h5(tmp_path / "d.hdf5", d4rl_arrays((10, 10), obs_dim=7, act_dim=3))
    dataset = load_dataset(path)
    assert dataset.observations.shape == (20, 7) and dataset.actions.shape == (20, 3)
    with pytest.raises(DatasetError, match="observations are 7-dim, the preset expects 4"):
        load_dataset(path, get_config("pointmaze-medium"))  # a preset checks the file


def cut_in_half(path):
    os.truncate(path, os.path.getsize(path) // 2)
    return path


def test_truncated_files_are_one_dataset_error(tmp_path):
    # a real file cut in half: h5py's OSError at open becomes "<path>: <problem>"
    d4rl = cut_in_half(write_d4rl(tmp_path / "d.hdf5", d4rl_arrays((10, 10)), {}))
    minari = write_minari(tmp_path / "minari", [5, 7])
    main = cut_in_half(minari / "data" / "main_data.hdf5")
    for path, where in ((d4rl, d4rl), (minari, main), (main, main)):
        with pytest.raises(DatasetError, match="unreadable HDF5 file .*truncated") as err:
            load_arrays(path)
        assert err.value.path == str(where) and "\n" not in str(err.value)
    with pytest.raises(DatasetError, match="unreadable HDF5 file"):
        read_d4rl(d4rl)
    with pytest.raises(DatasetError, match="unreadable HDF5 file"):
        read_minari(minari)
