"""The downstream collection modes hold their schedule or refuse: collect=stream where the
envs or the agent cannot stream is an error naming them (one CLI line), collect=sync
needs episodes in multiples of num_envs, and streaming runs exactly `episodes` episodes
when num_envs divides neither eval_every nor the budget."""
import jax
import numpy as np
import pytest

from dcsl_jax.agents import stage
from dcsl_jax.agents.config import AGENTS, DownstreamConfig
from dcsl_jax.agents.train import dcfg_envs, make_train
from dcsl_jax.extraction.provenance import skills_record
from tests.agents.test_cem_agent import SKILLS, dcfg_for, toy_env
from tests.agents.test_stream import counting_agent
from tests.helpers import TINY_DOWNSTREAM
from tests.reliability.common import main, one_line

ADVICE = "use collect=sync"


@pytest.fixture
def probe(monkeypatch):
    monkeypatch.setitem(AGENTS, "probe", counting_agent)
    return "probe"


def _stream(agent, **kw):
    base = dict(TINY_DOWNSTREAM, agent=agent, eval_episodes=2, episode_length=40,
                updates_per_episode=3, collect="stream", stream_steps=15)
    return DownstreamConfig.for_task("pointmaze-medium", **{**base, **kw})


# ------------------------------------------------------------------ stream: refused


def test_stream_with_an_agent_that_does_not_stream_is_refused():
    dcfg = dcfg_for(collect="stream")                               # CEM on MJX envs
    with pytest.raises(ValueError) as err:
        make_train(dcfg, SKILLS, dcfg_envs(dcfg, toy_env()))
    assert str(err.value) == ("collect=stream is not supported by agent 'cem' (streaming "
                              "needs MJX envs and an agent that streams, e.g. sac); "
                              f"{ADVICE}")


def test_stream_on_host_envs_is_refused_naming_them_and_the_agent():
    sac = _stream("sac", backend="mujoco")
    with pytest.raises(ValueError, match="not supported by pointmaze-medium's plain-MuJoCo "
                                         f"host envs \\(.*\\); {ADVICE}$"):
        make_train(sac, SKILLS, dcfg_envs(sac))
    cem = dcfg_for(collect="stream", backend="mujoco")
    with pytest.raises(ValueError, match="by pointmaze-medium's plain-MuJoCo host envs or "
                                         "agent 'cem'"):
        make_train(cem, SKILLS, dcfg_envs(cem))


def test_the_cli_prints_the_stream_refusal_as_one_error_line(capsys, tmp_path, monkeypatch):
    """Through `python -m dcsl_jax downstream` (the skills handed over in place of an
    extraction): exit 2, one `error:` line, no run directory left behind."""
    monkeypatch.setattr(stage, "_skills", lambda *a, **k: (SKILLS, skills_record(SKILLS)))
    run = tmp_path / "run"
    code, _, err = main(capsys, "downstream", "--env", "pointmaze-medium", "--run", run,
                        "--backend", "mujoco", "--episodes", 4, "--num-envs", 2,
                        "--no-progress", "--set", "collect='stream'", "--set", "eval_every=2",
                        "--set", "eval_episodes=2", "--set", "episode_length=20")
    assert code == 2 and one_line(err), err
    assert "collect=stream is not supported by pointmaze-medium's plain-MuJoCo host envs" \
        in err and err.rstrip().endswith(ADVICE)
    assert not run.exists()


def test_stream_on_host_envs_is_refused_before_an_extraction_runs(monkeypatch, tmp_path):
    """Kitchen's envs have no MJX model: downstream refuses from the task table, before it
    reaches the extraction (`_skills` is never called) or writes a run folder."""
    def no_extraction(*a, **k):
        raise AssertionError("an extraction ran before the refusal")
    monkeypatch.setattr(stage, "_skills", no_extraction)
    for task, backend in (("kitchen", "mjx"), ("pointmaze-medium", "mujoco")):
        dcfg = DownstreamConfig.for_task(task, backend=backend, collect="stream")
        with pytest.raises(ValueError, match=f"not supported by {task}'s plain-MuJoCo host "
                                             f"envs \\(.*\\); {ADVICE}$"):
            stage.downstream(dcfg, tmp_path / "run", progress=False)
        assert not (tmp_path / "run").exists()


# ------------------------------------------------------------------ sync: whole iterations


def test_sync_needs_episodes_in_multiples_of_num_envs(capsys, tmp_path):
    with pytest.raises(ValueError, match=r"episodes must be a multiple of num_envs with "
                                         r"collect=sync \(10 over 4 envs would roll out 12\)"):
        DownstreamConfig(episodes=10, num_envs=4, eval_every=4)
    DownstreamConfig(episodes=12, num_envs=4, eval_every=4)
    DownstreamConfig(episodes=10, num_envs=4, eval_every=4, collect="stream")
    code, _, err = main(capsys, "downstream", "--env", "pointmaze-medium", "--run",
                        tmp_path / "run", "--episodes", 10, "--num-envs", 4,
                        "--set", "eval_every=4", "--no-progress")
    assert code == 2 and one_line(err) and "episodes must be a multiple of num_envs" in err
    assert not (tmp_path / "run").exists()


# ------------------------------------------------------------------ stream: the exact budget


@pytest.mark.parametrize("num_envs,eval_every,episodes", [(3, 4, 10), (5, 4, 7)])
def test_stream_runs_exactly_the_budget_when_num_envs_divides_nothing(probe, num_envs,
                                                                      eval_every, episodes):
    """A chunk ends at most E - 1 episodes past its mark (3 envs: 5 by the mark 4), the
    next chunk catches up, and the last ends on the budget: no episode started past it,
    none left running, one update set per episode."""
    dcfg = _stream(probe, num_envs=num_envs, eval_every=eval_every, episodes=episodes)
    init, chunk, _ = make_train(dcfg, SKILLS, dcfg_envs(dcfg, toy_env()))
    chunk = jax.jit(chunk)
    state = jax.jit(init)(jax.random.PRNGKey(3))
    marks = list(range(eval_every, episodes, eval_every)) + [episodes]
    for mark in marks:
        state, metrics = chunk(state, np.int32(mark - int(state.counted)))
        assert int(state.counted) == mark
        assert mark <= int(state.episodes) <= mark + num_envs - 1
        assert int(state.collection.started) <= episodes
    assert int(state.episodes) == int(state.collection.started) == episodes
    assert not np.asarray(state.collection.active).any()
    assert int(state.updates) == int(state.agent) == episodes * dcfg.updates_per_episode
