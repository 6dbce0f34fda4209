"""Downstream on host envs (agents/env_batch.HostBatch): plain-MuJoCo envs, kitchen
included. Same transitions as the jitted MJX make_train, env worker processes change
nothing, kitchen end to end with the subtask fraction, the CLI."""
import dataclasses
import json

import jax
import numpy as np
import pytest

from dcsl_jax.agents.config import DownstreamConfig
from dcsl_jax.agents.env_batch import HostBatch
from dcsl_jax.agents.skill_env import episode_stats, make_rollout
from dcsl_jax.agents.stage import downstream
from dcsl_jax.agents.train import dcfg_envs, make_train, random_policy
from dcsl_jax.presets import get_config
from dcsl_jax.extraction.dcsl.model import init_params
from dcsl_jax.extraction.skillset import SkillSet
from tests.helpers import TINY, TINY_DOWNSTREAM, leaves_equal, tiny_config
from tests.test_cli import _cli

TINY_DS = {**TINY_DOWNSTREAM, "episodes": 4}
KITCHEN_DS = dict(episodes=2, num_envs=2, eval_every=2, eval_episodes=2, episode_length=20,
                  updates_per_episode=1, buffer_capacity=256,
                  sac=dict(batch_size=4, critic_hidden=16))


@pytest.fixture(scope="module")
def point_skills():
    cfg = tiny_config(relabel=dict(delta_max=12))
    return SkillSet(params=init_params(jax.random.PRNGKey(0), cfg), cfg=cfg)


@pytest.fixture(scope="module")
def kitchen_skills():
    """Random-init skills at the kitchen preset's dims (obs 30, action 9, skill 5)."""
    tiny = {k: v for k, v in TINY.items() if k != "model.skill_dim"}
    cfg = get_config("kitchen", **tiny)
    return SkillSet(params=init_params(jax.random.PRNGKey(0), cfg), cfg=cfg)


def test_host_loop_gives_the_mjx_make_train_transitions(point_skills):
    """One iteration on pointmaze-medium: plain MuJoCo on the host vs the jitted MJX
    program, same keys. MJX and C agree to ~1e-5, so durations / counts exactly, obs
    to a tolerance."""
    dcfg = DownstreamConfig.for_task("pointmaze-medium", **TINY_DS, backend="mujoco")
    assert dcfg_envs(dcfg).host and not dcfg_envs(dataclasses.replace(dcfg, backend="mjx")).host
    init, chunk, _ = make_train(dcfg, point_skills)
    host, host_m = chunk(init(jax.random.PRNGKey(3)), 4)
    m_init, m_chunk, _ = make_train(dataclasses.replace(dcfg, backend="mjx"), point_skills)
    mjx, mjx_m = jax.jit(m_chunk)(jax.jit(m_init)(jax.random.PRNGKey(3)), 4)
    n = int(mjx.buffer.size)
    assert int(host.buffer.size) == n == int(mjx_m["skill_transitions"]) > 4
    a, b = host.buffer.data, mjx.buffer.data
    np.testing.assert_array_equal(a.duration[:n], b.duration[:n])
    np.testing.assert_array_equal(a.terminal[:n], b.terminal[:n])
    for name in ("obs", "next_obs", "z", "reward"):
        np.testing.assert_allclose(getattr(a, name)[:n], getattr(b, name)[:n], atol=1e-4,
                                   err_msg=name)
    assert int(host.episodes) == int(mjx.episodes) == 4 and int(host.updates) == 8
    for key in ("critic_loss", "alpha", "eval_timesteps", "eval_skills", "train_skills"):
        np.testing.assert_allclose(host_m[key], float(mjx_m[key]), rtol=1e-3, err_msg=key)


class _MicrowaveOpen:
    """Picklable env factory: kitchen whose reset has the microwave at its goal (one of
    the four subtasks done from the start, so the subtask fraction is 1/4 or more)."""

    def __call__(self):
        from dcsl_jax.envs import EpisodeWrapper, SuccessTermination, Wrapper
        from dcsl_jax.envs.kitchen import INIT_QPOS, Kitchen

        class Opened(Wrapper):
            def reset(self, rng):
                qpos = INIT_QPOS.copy()
                qpos[self.env.task_indices[0]] = self.env.task_goals[0]
                return self.env.reset_to(qpos)
        return EpisodeWrapper(SuccessTermination(Opened(Kitchen())), 20)


def test_env_workers_change_nothing_and_subtasks_are_counted(kitchen_skills):
    """Kitchen rollout with 2 worker processes == in-process, bit for bit; the subtask
    fraction reads info["completed"] / 4."""
    policy = lambda _: random_policy(kitchen_skills)
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    results = []
    for workers in (0, 2):
        envs = HostBatch(_MicrowaveOpen()(), workers, _MicrowaveOpen())
        carry, out = make_rollout(envs, kitchen_skills, policy, 20, 8)((), keys,
                                                                      jax.random.PRNGKey(2))
        results.append((carry, episode_stats(carry, 20), out))
        envs.close()
    (c0, s0, o0), (c1, s1, o1) = results
    assert leaves_equal((c0, s0, o0), (c1, s1, o1))
    assert int(o0.valid.sum()) >= 3 * 2            # skills of <= 8 steps in 20
    np.testing.assert_array_equal(s0["subtasks"], 0.25)


def test_kitchen_downstream_end_to_end(tmp_path, kitchen_skills):
    dcfg = DownstreamConfig.for_task("kitchen", **KITCHEN_DS)   # backend "mjx" asked
    _, summary = downstream(dcfg, tmp_path / "k", skills=kitchen_skills, progress=False)
    rows = (tmp_path / "k" / "metrics.csv").read_text().splitlines()
    head = rows[0].split(",")
    assert {"eval_subtasks", "train_subtasks", "eval_success", "critic_loss"} <= set(head)
    assert len(rows) == 1 + 1
    col = head.index("eval_subtasks")
    assert all(0.0 <= float(r.split(",")[col]) <= 1.0 for r in rows[1:])
    assert set(summary["final"]) >= {"success", "timesteps", "return", "subtasks"}
    assert "subtasks" in summary["references"]["prior"]
    assert json.loads((tmp_path / "k" / "config.json").read_text())["backend"] == "mujoco"
    assert "subtasks" in (tmp_path / "k" / "summary.txt").read_text()
    assert (tmp_path / "k" / "learning_curves.png").exists()


def test_kitchen_downstream_cli(tmp_path):
    """`downstream --env kitchen`: extraction on the generated kitchen data, then the host
    loop (2 env worker processes)."""
    run = tmp_path / "run"
    sets = []
    for k, v in {**TINY, "train.steps": 10}.items():
        if k != "model.skill_dim":            # the kitchen preset's 5
            sets += ["--extract-set", f"{k}={v!r}"]
    out = _cli("downstream", "--env", "kitchen", "--run", str(run), "--episodes", "2",
               "--num-envs", "2", "--env-workers", "2", "--extract-steps", "10",
               "--data-dir", str(tmp_path / "data"), "--no-progress",
               "--set", "eval_every=2", "--set", "episode_length=20",
               "--set", "eval_episodes=2", "--set", "sac.batch_size=4",
               "--set", "buffer_capacity=256", "--extract-set", "data.generator_episodes=6", *sets)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "subtasks" in out.stdout and "kitchen" in out.stdout
    summary = json.loads((run / "summary.json").read_text())
    assert "subtasks" in summary["final"] and summary["env_workers"] == 2
    assert (run / "extract" / "summary.json").exists()
