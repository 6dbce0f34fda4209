"""Streaming collection (agents/stream.py): with one env it is the paper's loop exactly
(one episode, then its updates), the update count is episodes x updates_per_episode, the
budget is exact, and the metrics are the sync loop's."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcsl_jax.agents import replay
from dcsl_jax.agents.agent import Agent
from dcsl_jax.agents.config import AGENTS, DownstreamConfig
from dcsl_jax.agents.skill_env import stateless
from dcsl_jax.agents.train import dcfg_envs, make_train
from dcsl_jax.extraction.dcsl.model import init_params
from dcsl_jax.extraction.skillset import SkillSet
from tests.agents.test_cem_agent import toy_env
from tests.helpers import TINY_DOWNSTREAM, tiny_config

CFG = tiny_config(relabel=dict(delta_max=8))
SKILLS = SkillSet(params=init_params(jax.random.PRNGKey(0), CFG), cfg=CFG)


def counting_agent(dcfg, skills):
    """A probe: its state counts the updates, and its policy's z[0] is 0.01 x that count,
    so every stored skill says how many updates happened before it was chosen."""
    def policy(count, explore):
        return stateless(lambda obs, rng: jnp.zeros((obs.shape[0], skills.skill_dim))
                         .at[:, 0].set(0.01 * count))
    return Agent(init=lambda rng: jnp.zeros((), jnp.int32), policy=policy,
                 policy_state=lambda n: (),
                 init_buffer=lambda: replay.init_buffer(4096, skills.obs_dim, skills.skill_dim),
                 remember=replay.add, ready=lambda buffer: buffer.size > 0,
                 update=lambda count, buffer, rng: (count + 1, {"n": count.astype(jnp.float32)}),
                 streams=True)


@pytest.fixture
def probe(monkeypatch):
    monkeypatch.setitem(AGENTS, "probe", counting_agent)
    return "probe"


def _dcfg(agent, **kw):
    base = dict(TINY_DOWNSTREAM, task="pointmaze-medium", agent=agent, episodes=6,
                num_envs=1, eval_every=2, eval_episodes=2, episode_length=40,
                updates_per_episode=3, collect="stream", stream_steps=15)
    base.pop("sac")
    return DownstreamConfig(**{**base, **kw})


def test_one_env_streams_the_papers_loop_one_episode_then_its_updates(probe):
    dcfg = _dcfg(probe)
    _, _, train = make_train(dcfg, SKILLS, dcfg_envs(dcfg, toy_env()))
    state, metrics = jax.jit(train)(jax.random.PRNGKey(0))
    assert int(state.episodes) == int(state.counted) == 6
    assert int(state.updates) == int(state.agent) == 6 * 3
    n = int(state.buffer.size)
    counts = np.round(np.asarray(state.buffer.data.z[:n, 0]) / 0.01).astype(int)
    # skills in time order: episode k was collected entirely after exactly 3k updates
    assert counts.tolist() == sorted(counts.tolist())
    assert set(counts.tolist()) == {0, 3, 6, 9, 12, 15}
    assert np.asarray(metrics["train_skill_duration"]).min() >= 1.0


def test_streaming_updates_follow_the_completed_episodes_and_the_budget_is_exact(probe):
    dcfg = _dcfg(probe, num_envs=4, episodes=10, eval_every=4)
    _, _, train = make_train(dcfg, SKILLS, dcfg_envs(dcfg, toy_env()))
    state, metrics = jax.jit(train)(jax.random.PRNGKey(1))
    assert int(state.episodes) == int(state.counted) == 10           # not a wave of 12
    assert int(state.updates) == int(state.agent) == 10 * 3
    assert int(state.collection.started) == 10
    assert not np.asarray(state.collection.active).any()             # the budget drained
    assert metrics["eval_success"].shape == (3,)                     # 4, 8, 10 episodes


def test_sac_streams_with_the_sync_loops_metrics():
    dcfg = _dcfg("sac", num_envs=4, episodes=8, eval_every=4, updates_per_episode=1)
    dcfg = DownstreamConfig.for_task("pointmaze-medium", **{
        **{k: getattr(dcfg, k) for k in ("episodes", "num_envs", "eval_every", "eval_episodes",
                                         "episode_length", "collect", "stream_steps",
                                         "updates_per_episode")},
        "buffer_capacity": 512, "sac": dict(batch_size=8, critic_hidden=16)})
    init, chunk, _ = make_train(dcfg, SKILLS, dcfg_envs(dcfg, toy_env()))
    state, metrics = jax.jit(chunk)(jax.jit(init)(jax.random.PRNGKey(2)), 4)
    sync = DownstreamConfig.from_json(dcfg.to_json().replace('"stream"', '"sync"'))
    s_init, s_chunk, _ = make_train(sync, SKILLS, dcfg_envs(sync, toy_env()))
    _, sync_metrics = jax.jit(s_chunk)(jax.jit(s_init)(jax.random.PRNGKey(2)), 4)
    assert set(metrics) == set(sync_metrics)
    assert int(state.updates) == int(state.episodes) >= 4


def test_staggered_starts_spread_the_first_episodes_over_one_episode():
    from dcsl_jax.agents.stream import start_offsets
    assert start_offsets(4, 1000, 50, True).tolist() == [0, 250, 500, 750]
    assert start_offsets(4, 1000, 300, True).tolist() == [0, 0, 300, 600]   # chunk boundaries
    assert start_offsets(4, 1000, 50, False).tolist() == [0, 0, 0, 0]
    assert start_offsets(1, 1000, 50, True).tolist() == [0]
