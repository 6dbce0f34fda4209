"""Meta-World dataset generators (dcsl_jax.data.generate.metaworld): layout, determinism,
quality ordering. Plain MuJoCo via metaworld's own env, a few episodes only."""

import numpy as np
import pytest

pytest.importorskip("metaworld")

from dcsl_jax.data.generate import metaworld as gen  # noqa: E402


@pytest.mark.parametrize("task", gen.TASKS)
def test_layout_and_determinism(task):
    a1, m1 = gen.generate(episodes=2, seed=7, progress=False, task=task, quality="rp")
    a2, m2 = gen.generate(episodes=2, seed=7, progress=False, task=task, quality="rp")
    assert set(a1) == set(a2)
    for k in a1:
        np.testing.assert_array_equal(a1[k], a2[k], err_msg=k)
    n = 2 * gen.env_episode_length(task)
    assert a1["observations"].shape == (n, 39) and a1["observations"].dtype == np.float32
    assert a1["actions"].shape == (n, 4) and np.abs(a1["actions"]).max() <= 1.0
    assert a1["rewards"].shape == (n,) and a1["infos/goal"].shape == (n, 3)
    assert a1["infos/qpos"].shape == (n, 16) and a1["infos/qvel"].shape == (n, 15)
    assert np.flatnonzero(a1["timeouts"]).tolist() == [199, 399]
    assert not a1["terminals"].any()
    # the goal is visible (MT1 convention) and constant within an episode
    np.testing.assert_allclose(a1["observations"][:, -3:], a1["infos/goal"], atol=1e-6)
    # frame stacking: obs[18:36] of step t+1 is obs[:18] of step t
    np.testing.assert_allclose(a1["observations"][1:200, 18:36], a1["observations"][:199, :18],
                               atol=1e-6)
    a3, _ = gen.generate(episodes=2, seed=8, progress=False, task=task, quality="rp")
    assert not np.array_equal(a1["actions"], a3["actions"])
    assert m1["success"]["episodes"] == 2 and "success_rate" in m1["success"]


def test_me_beats_mr_pick_place():
    _, me = gen.generate(episodes=6, seed=0, progress=False, task="pick-place-v3", quality="me")
    _, mr = gen.generate(episodes=6, seed=0, progress=False, task="pick-place-v3", quality="mr")
    assert me["success"]["success_rate"] >= 0.8
    assert me["success"]["success_rate"] > mr["success"]["success_rate"]
    assert me["success"]["return_mean"] > mr["success"]["return_mean"]


def test_registry_entries_point_here():
    from dcsl_jax.data.generate import GENERATORS

    for short, task in (("pickplace", "pick-place-v3"), ("peginsert", "peg-insert-side-v3")):
        for q in gen.QUALITIES:
            module, fn, kwargs = GENERATORS[f"{short}-{q}"]
            assert module == gen.__name__ and fn == "generate"
            assert kwargs == {"task": task, "quality": q}
