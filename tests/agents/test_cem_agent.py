"""The CEM agent inside make_train: end to end on MJX PointMaze (tiny nets); the vmapped
seed sweep of the downstream stage, killed and resumed, equals single-seed runs; planning
only the envs that need a skill equals planning all of them; the warm-up acts with the
prior and does not plan; no update during the warm-up, then the distillation and SkiMo's
burst once. (CPU compile time dominates: the stand-in env and one compile per program keep
it down.)"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcsl_jax.agents import cem_agent, seq_replay
from dcsl_jax.agents.cem import CEMConfig
from dcsl_jax.agents.config import AGENTS, DownstreamConfig
from dcsl_jax.agents.train import dcfg_envs, make_train
from dcsl_jax.agents.skill_env import SkillTransition, StepOut
from dcsl_jax.agents.skill_model.networks import SkillModelConfig
from dcsl_jax.envs import Env, EpisodeWrapper, State, SuccessTermination
from dcsl_jax.extraction.dcsl.model import init_params
from dcsl_jax.extraction.skillset import SkillSet
from tests.helpers import tiny_config

GOAL = jnp.array([0.6, 0.6])


class PointGoal(Env):
    """A pure-jnp stand-in for PointMaze (compiles in a fraction of MJX's time): 4-d obs
    (position, velocity), pos += 0.1 a, success and reward 1 within 0.3 of GOAL."""
    observation_size, action_size = 4, 2

    def reset(self, rng):
        pos = jax.random.uniform(rng, (2,), minval=-0.1, maxval=0.1)
        return State(data=pos, obs=jnp.concatenate([pos, jnp.zeros(2)]),
                     reward=jnp.float32(0), done=jnp.float32(0),
                     info={"success": jnp.float32(0)})

    def step(self, state, action):
        pos = state.data + 0.1 * action
        success = (jnp.linalg.norm(pos - GOAL) < 0.3).astype(jnp.float32)
        return State(data=pos, obs=jnp.concatenate([pos, 0.1 * action]), reward=success,
                     done=jnp.float32(0), info={"success": success})


def toy_env(length=40):
    return EpisodeWrapper(SuccessTermination(PointGoal()), length)


CFG = tiny_config()
SKILLS = SkillSet(params=init_params(jax.random.PRNGKey(0), CFG), cfg=CFG)
TINY_CEM = dict(iterations=2, num_samples=16, num_policy=4, num_elites=4, horizon=3,
                horizon_steps=200, min_std_steps=200, warmup_episodes=4)
TINY_MODEL = dict(horizon=3, heads_hidden=16, heads_layers=2, batch_size=8, distill_steps=2)


def dcfg_for(**kw):
    base = dict(task="pointmaze-medium", agent="cem", episodes=12, num_envs=4, eval_every=4,
                eval_episodes=4, episode_length=40, buffer_capacity=400, updates_per_episode=1,
                cem=CEMConfig(**TINY_CEM), model=SkillModelConfig(**TINY_MODEL))
    return DownstreamConfig(**{**base, **kw})


def test_cem_agent_runs_in_make_train_on_pointmaze():
    dcfg = dcfg_for(episodes=8)
    _, _, train = make_train(dcfg, SKILLS)
    state, m = jax.jit(train)(jax.random.PRNGKey(0))
    m = jax.device_get(m)
    assert all(np.all(np.isfinite(v)) for v in m.values())
    assert int(state.episodes) == 8 and int(state.updates) == 8
    # iteration 0 is the warm-up (4 episodes, no model update); iteration 1's 4 calls: the
    # first adds the burst (4 warm-up episodes x 1 update) -> 4 + 4 model updates
    assert cem_agent.warmup_burst(dcfg) == 4
    assert int(state.agent.model.step) == 4 + 4 and int(state.agent.episodes) == 8
    np.testing.assert_allclose(m["model_updates"], [0, (4 + 4) / 4])   # chunk means of calls
    buf = state.buffer
    # every env's episode is stored, each with the skills it completed
    assert int(buf.size) == 8 and int(buf.dropped) == 0
    assert np.array_equal(np.asarray(buf.count).sum(), np.sum(m["skill_transitions"]))
    assert int(state.agent.env_steps) == int(buf.env_steps) > 0
    assert m["plan_horizon"][-1] >= m["plan_horizon"][0]
    assert np.isfinite(m["model_loss"]).all() and np.all(m["eval_skills"] >= 1)


@pytest.fixture(scope="module")
def singles():
    """Single-seed runs (one compile of `train`) with keys 0 and 1 on the stand-in env."""
    dcfg = dcfg_for()
    _, _, train = make_train(dcfg, SKILLS, dcfg_envs(dcfg, toy_env()))
    run = jax.jit(train)
    return [run(jax.random.PRNGKey(k)) for k in (0, 1)]


def _close(a, b, rtol=1e-4, atol=1e-5):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(x, np.float64), np.asarray(y, np.float64),
                                   rtol=rtol, atol=atol)


class Killed(Exception):
    pass


@pytest.mark.optimized   # the CEM agent's -O0 code turns NaN (tests/xla_cache.py)
def test_vmapped_sweep_killed_and_resumed_equals_single_seed_runs(tmp_path, singles):
    """The downstream stage (agents/stage.py: jit(vmap(chunk)) over seeds 0, 1, checkpoints
    through the runner) killed after its first chunk and resumed ends where the single-seed
    runs of `train` with keys 0 and 1 end. One Stage object serves both runs, so the
    vmapped chunk compiles once (stage.downstream is make_stage + runner.run)."""
    from dcsl_jax.agents.stage import make_stage
    from dcsl_jax.runner import run
    dcfg = dcfg_for(seeds=2)
    stage = make_stage(dcfg, SKILLS, toy_env())

    def kill_after_first(count, state):
        if count == dcfg.eval_every:
            raise Killed()
    with pytest.raises(Killed):
        run(stage, tmp_path / "run", progress=False, on_chunk=kill_after_first)
    resumed, summary = run(stage, tmp_path / "run", progress=False, resume=True)
    assert np.asarray(resumed.episodes).tolist() == [dcfg.episodes] * 2
    for k, (state, metrics) in enumerate(singles):
        _close(jax.tree.map(lambda x: x[k], resumed), state)
    # the seeds differ (the sweep does not repeat one seed)
    assert not np.allclose(np.asarray(resumed.buffer.data.obs[0]),
                           np.asarray(resumed.buffer.data.obs[1]))
    rows = (tmp_path / "run" / "metrics.csv").read_text().splitlines()
    col = rows[0].split(",").index("eval_success/s1")
    assert [int(float(r.split(",")[0])) for r in rows[1:]] == [4, 8, 12]
    np.testing.assert_allclose(float(rows[-1].split(",")[col]),
                               float(singles[1][1]["eval_success"][-1]), atol=1e-6)
    assert summary["agent"] == "cem" and set(summary["references"]) == {"prior", "random"}


def test_planning_only_the_needing_envs_equals_planning_all():
    dcfg = dcfg_for()
    agent = AGENTS["cem"](dcfg, SKILLS)
    state = agent.init(jax.random.PRNGKey(0))
    state = state.replace(episodes=jnp.int32(100), env_steps=jnp.int32(150))  # past warm-up
    e = 7
    obs = jax.random.normal(jax.random.PRNGKey(1), (e, 4))
    need = jnp.array([1, 0, 1, 1, 0, 0, 1], bool)
    prev = 0.3 * jnp.ones((e, 3, CFG.model.skill_dim))
    rng = jax.random.PRNGKey(2)
    out, policies = {}, {}
    for plan_all in (False, True):
        cfg = dcfg_for(cem=CEMConfig(**{**TINY_CEM, "plan_all": plan_all, "plan_chunk": 2}))
        make = cem_agent.make_policy(cfg, SKILLS)
        policies[plan_all] = jax.jit(lambda s, *a, make=make: make(s, True)(*a))
        out[plan_all] = policies[plan_all](state, obs, need, rng, prev)
    (z_some, m_some), (z_all, m_all) = out[False], out[True]
    np.testing.assert_allclose(z_some[need], z_all[need], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(m_some, m_all, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(m_some[~need], prev[~need])      # untouched means
    assert not np.allclose(m_some[need], prev[need])
    # warm-up: no planning, means untouched
    z_w, m_w = policies[False](state.replace(episodes=jnp.int32(0)), obs, need, rng, prev)
    np.testing.assert_array_equal(m_w, prev)
    assert not np.allclose(z_w[need], z_some[need])


def test_warmup_acts_with_the_prior():
    """SkiMo's warm-up acts with pi sampled, and its pi is the prior's copy then: ours
    draws z ~ p(z|s), the DCSL prior (the policy key's first half), not the fresh pi."""
    dcfg = dcfg_for()
    agent = AGENTS["cem"](dcfg, SKILLS)
    state = agent.init(jax.random.PRNGKey(0))       # episodes 0 < warmup_episodes 4
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, 4))
    need, rng = jnp.ones(5, bool), jax.random.PRNGKey(2)
    prev = jnp.zeros((5, 3, CFG.model.skill_dim))
    z, _ = jax.jit(lambda s: agent.policy(s, True)(obs, need, rng, prev))(state)
    mean, log_std = SKILLS.prior(obs)
    eps = jax.random.normal(jax.random.split(rng)[0], mean.shape)
    np.testing.assert_allclose(z, jnp.tanh(mean + jnp.exp(log_std) * eps), rtol=1e-5,
                               atol=1e-6)


def _rollout_out(key, num_envs=4, steps=6):
    """A fake rollout: every env ends a skill at every step (T x E valid skills)."""
    k = jax.random.split(key, 4)
    shape = (steps, num_envs)
    t = SkillTransition(obs=jax.random.normal(k[0], shape + (4,)),
                        z=jax.random.uniform(k[1], shape + (CFG.model.skill_dim,), minval=-0.9,
                                             maxval=0.9),
                        reward=jax.random.uniform(k[2], shape),
                        next_obs=jax.random.normal(k[3], shape + (4,)),
                        terminal=jnp.zeros(shape), duration=jnp.full(shape, 3.0))
    return StepOut(t, jnp.ones(shape, bool))


def test_no_update_in_warmup_then_distillation_and_burst_once():
    """rolf's trainer: no update while collecting the warm-up; SkiMo's first update after
    it adds warm_up_step * train_iter // train_every updates (here warmup_burst = 3), and
    our prior distillation (distill_steps = 5, actor only) runs once before them."""
    dcfg = dcfg_for(cem=CEMConfig(**{**TINY_CEM, "warmup_episodes": 8, "warmup_burst": 3}),
                    model=SkillModelConfig(**{**TINY_MODEL, "distill_steps": 5}))
    agent = AGENTS["cem"](dcfg, SKILLS)
    update = jax.jit(agent.update)
    state, buffer = agent.init(jax.random.PRNGKey(0)), agent.init_buffer()
    runs = []
    for i in range(4):                       # 4 rollouts of 4 episodes
        buffer = agent.remember(buffer, _rollout_out(jax.random.PRNGKey(10 + i)))
        new, m = update(state, buffer, jax.random.PRNGKey(20 + i))
        runs.append((state, new, {k: float(v) for k, v in m.items()}))
        state = new
    for before, after, m in runs[:2]:        # rollouts 0, 1: the warm-up (8 episodes)
        jax.tree.map(np.testing.assert_array_equal, after.model, before.model)
        assert m["model_updates"] == 0 and m["distill_steps"] == 0
    assert [int(s.episodes) for _, s, _ in runs] == [4, 8, 12, 16]
    before, after, m = runs[2]               # the first planned rollout
    assert m["distill_steps"] == 5 and m["model_updates"] == 3 + 1
    assert int(after.model.step) == 4
    before, after, m = runs[3]
    assert m["distill_steps"] == 0 and m["model_updates"] == 1 and int(after.model.step) == 5
    assert seq_replay.has_data(buffer)


def test_config_round_trip_and_cli_settings():
    from dcsl_jax.agents.config import downstream_config
    d = downstream_config("pointmaze-medium", {"agent": "cem", "cem.num_samples": 64,
                                               "model.batch_size": 32, "sac.target_kl": 2.0})
    assert (d.agent, d.cem.num_samples, d.model.batch_size, d.sac.target_kl) == ("cem", 64, 32, 2.0)
    assert DownstreamConfig.from_json(d.to_json()) == d
    with pytest.raises(ValueError, match="unknown downstream setting"):
        downstream_config("pointmaze-medium", {"cem.nope": 1})
    assert cem_agent.warmup_episodes(dcfg_for(cem=CEMConfig())) == 125    # 5000 / 40 steps


@pytest.mark.optimized   # the CEM agent's -O0 code turns NaN (tests/xla_cache.py)
def test_the_plan_sees_the_episodes_goal():
    """A task with goal dims (pick-place: 3, after the skills' view): at init R and Q are
    blind to the goal, so the same key plans the same skill for any goal, exactly; after
    updates on transitions that carry goals the goal rows have moved, and changing only
    the goal changes the plan."""
    dcfg = dcfg_for(task="pickplace-rp", cem=CEMConfig(**{**TINY_CEM, "warmup_episodes": 0}))
    assert len(dcfg.goal_dims) == 3
    agent = AGENTS["cem"](dcfg, SKILLS)
    e, d = 6, SKILLS.obs_dim
    obs = jax.random.normal(jax.random.PRNGKey(1), (e, d + 3))
    moved = obs.at[:, d:].add(jnp.array([0.3, -0.2, 0.1]))
    need, rng = jnp.ones(e, bool), jax.random.PRNGKey(2)
    prev = jnp.zeros((e, 3, CFG.model.skill_dim))
    act = jax.jit(lambda s, o: agent.policy(s, True)(o, need, rng, prev))
    state = agent.init(jax.random.PRNGKey(0)).replace(episodes=jnp.int32(100),
                                                      env_steps=jnp.int32(150))
    z_a, mean_a = act(state, obs)
    z_b, mean_b = act(state, moved)
    np.testing.assert_array_equal(z_a, z_b)
    np.testing.assert_array_equal(mean_a, mean_b)

    buffer = agent.init_buffer()
    assert buffer.data.obs.shape[-1] == d + 3
    out = _rollout_out(jax.random.PRNGKey(3))
    k = jax.random.split(jax.random.PRNGKey(4), 2)
    t = out.transition
    goal = jnp.broadcast_to(jax.random.normal(k[0], (1, 4, 3)), t.obs.shape[:2] + (3,))
    with_goal = lambda o: jnp.concatenate([o, goal], -1)       # one goal per env
    t = t.replace(obs=with_goal(t.obs), next_obs=with_goal(t.next_obs), reward=goal[..., 0])
    buffer = agent.remember(buffer, StepOut(t, out.valid))
    update = jax.jit(agent.update)
    for i in range(3):
        state, _ = update(state, buffer, jax.random.fold_in(k[1], i))
    rows = state.model.model["reward"]["params"]["head_0"]["dense_in"]["kernel"][-3:]
    assert np.abs(rows).max() > 0
    z_a, mean_a = act(state, obs)
    z_b, mean_b = act(state, moved)
    assert np.abs(np.asarray(mean_a) - np.asarray(mean_b)).max() > 1e-4
