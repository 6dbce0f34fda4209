"""Kitchen data: D4RL kitchen files split on terminals, Minari kitchen layout, the mixed
ordering invariant, scripted subtasks, generator determinism."""
import h5py
import numpy as np
import pytest

pytest.importorskip("gymnasium_robotics")

from dcsl_jax.data.loader import episode_lengths, load_arrays  # noqa: E402
from dcsl_jax.data.generate import kitchen as G  # noqa: E402
from dcsl_jax.envs import kitchen as K  # noqa: E402


def _d4rl_kitchen(path, lengths, timeouts):
    n = sum(lengths)
    obs = np.random.default_rng(0).normal(size=(n, 60)).astype(np.float32)
    terminals = np.zeros(n, bool)
    terminals[np.cumsum(lengths) - 1] = True
    with h5py.File(path, "w") as f:
        f["observations"], f["actions"] = obs, np.zeros((n, 9), np.float32)
        f["rewards"], f["terminals"] = np.zeros(n, np.float32), terminals
        if timeouts is not None:
            f["timeouts"] = np.zeros(n, bool)
    return obs


@pytest.mark.parametrize("timeouts", [None, "all_false"])
def test_d4rl_kitchen_file_splits_on_terminals(tmp_path, timeouts):
    path = tmp_path / "kitchen_mixed.hdf5"
    obs = _d4rl_kitchen(path, (12, 7, 9), timeouts)
    out = load_arrays(path, obs_dim=30, action_dim=9, obs_slice=30)
    assert list(episode_lengths(out["timeouts"])) == [12, 7, 9]
    np.testing.assert_array_equal(out["observations"], obs[:, :30])


def test_antmaze_style_terminals_do_not_split(tmp_path):
    path = tmp_path / "ant.hdf5"
    n = 20
    with h5py.File(path, "w") as f:
        f["observations"], f["actions"] = np.zeros((n, 29), np.float32), np.zeros((n, 8))
        t = np.zeros(n, bool)
        t[[3, 4, 11]] = True
        f["terminals"], f["timeouts"] = t, np.arange(n) == 9
    out = load_arrays(path)
    assert list(episode_lengths(out["timeouts"])) == [10, 10]


def test_minari_kitchen_layout_maps_to_d4rl_30(tmp_path):
    """gym's 59-dim observation + per-task goal dicts -> obs[:30] = robot qpos + obj qpos."""
    n = 6
    gym_obs = np.random.default_rng(1).normal(size=(n + 1, 59))
    main = tmp_path / "kitchen-mixed-v2" / "data" / "main_data.hdf5"
    main.parent.mkdir(parents=True)
    with h5py.File(main, "w") as f:
        ep = f.create_group("episode_0")
        o = ep.create_group("observations")
        o["observation"] = gym_obs
        for grp in ("achieved_goal", "desired_goal"):
            g = o.create_group(grp)
            g["kettle"], g["microwave"] = np.zeros((n + 1, 7)), np.ones((n + 1, 1))
        ep["actions"] = np.zeros((n, 9))
        ep["rewards"], ep["terminations"] = np.zeros(n), np.zeros(n, bool)
        ep["truncations"] = np.zeros(n, bool)
    out = load_arrays(main.parent.parent, obs_dim=30, action_dim=9, obs_slice=30,
                      obs_keys=K.MINARI_OBS_KEYS, min_episode_length=1)
    want = np.concatenate([gym_obs[:n, 0:9], gym_obs[:n, 18:39]], 1).astype(np.float32)
    np.testing.assert_array_equal(out["observations"], want)
    assert out["goals"].shape == (n, 8)      # kettle (7) + microwave (1), sorted keys


def test_mixed_plans_never_hold_the_full_ordering():
    rng = np.random.default_rng(0)
    plans = [G.episode_plan(rng) for _ in range(3000)]
    assert G.HELD_OUT not in plans
    assert {len(p) for p in plans} == set(G.SUBSET_SIZES)
    assert all(len(set(p)) == len(p) for p in plans)
    assert len(set(plans)) == 12                     # every ordered pair occurs


@pytest.mark.parametrize("task", K.SUBTASKS)
def test_scripted_subtask_succeeds(task):
    """Each subtask alone, no noise, with the default per-episode style jitter."""
    env = K.Kitchen(terminate_on_success=False)
    for e in range(3):
        r = G.run_episode(seed=7, episode=e, noise=0.0, length=120, plan=(task,), env=env)
        assert r["done"][K.SUBTASKS.index(task)], (task, e)
        assert r["done"].sum() == 1, (task, e, r["done"])     # nothing else turned


@pytest.mark.parametrize("plan", [("kettle", "microwave"), ("bottom burner", "light switch")])
def test_scripted_pair_succeeds(plan):
    """Two subtasks in one 280-step episode (the second starts from the joint-space home)."""
    r = G.run_episode(seed=7, episode=0, noise=0.0, plan=plan, env=K.Kitchen(
        terminate_on_success=False))
    assert all(r["done"][K.SUBTASKS.index(t)] for t in plan), (plan, r["done"])


def test_generator_is_seeded_and_records_plans():
    a1, m1 = G.generate(episodes=2, seed=3, progress=False, processes=1, episode_length=40)
    a2, m2 = G.generate(episodes=2, seed=3, progress=False, processes=1, episode_length=40)
    for k in a1:
        np.testing.assert_array_equal(a1[k], a2[k])
    assert a1["observations"].shape == (80, 59) and a1["timeouts"].sum() == 2
    assert m1["plans"] == m2["plans"] and set(m1["completion"]) >= set(K.SUBTASKS)
