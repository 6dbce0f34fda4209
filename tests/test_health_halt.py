"""A non-finite update halts only its own member: agents/health.py's guard under vmap.

Three members (seeds) of SAC over a flat replay go through the guarded update
(health.guarded_update) and through train.py's learn step (make_learn: remember a
rollout, then the guarded updates, then health.halt), once clean and once with a NaN
injected into member 1 only: its rewards, its next observations, its parameters or
its optimiser state.
Member 1 must come out halted with its agent state exactly as it went in; members 0 and
2 must be bit for bit what the clean run gave them. Each test names in its docstring the
broken guard it catches; each was checked to fail against that break.
"""
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcsl_jax.agents import health, replay, sac
from dcsl_jax.agents.agent import Agent
from dcsl_jax.agents.skill_env import SkillTransition, StepOut, stateless
from dcsl_jax.agents.train import make_learn
from dcsl_jax.nets import GaussianHead

D, Z, M = 3, 2, 3                 # obs dim, skill dim, members
T, E, U = 3, 4, 2                 # rollout steps, envs, updates per episode
BAD = 1                           # the member that gets the NaN
SCFG = sac.SACConfig(batch_size=8, critic_hidden=16, critic_layers=3, policy_hidden=16,
                     policy_layers=3, lr=1e-2, alpha_lr=1e-2)
PRIOR = GaussianHead(SCFG.policy_hidden, SCFG.policy_layers, Z, SCFG.log_std_min,
                     SCFG.log_std_max).init(jax.random.PRNGKey(0), jnp.zeros((1, D)))["params"]
PRIOR_FN = sac.make_prior_fn(SCFG, PRIOR)


def sac_update(state, buffer, rng):
    """SAC's agent update (sac_agent.make_sac_agent's, without the skills' obs view)."""
    k_batch, k_update = jax.random.split(rng)
    return sac.update(SCFG, state, replay.sample(buffer, k_batch, SCFG.batch_size),
                      PRIOR_FN, k_update)


# capacity = one rollout's rows: each rollout replaces the whole buffer, so a NaN rollout
# breaks the first update after it for sure, and a clean one clears it
AGENT = Agent(init=lambda rng: sac.init_sac(rng, SCFG, PRIOR, D, Z),
              policy=lambda state, explore: stateless(lambda obs, rng: jnp.zeros(
                  obs.shape[:-1] + (Z,))),
              policy_state=lambda num_envs: (),
              init_buffer=lambda: replay.init_buffer(T * E, D, Z),
              remember=replay.add, ready=lambda b: b.size >= SCFG.batch_size,
              update=sac_update, streams=True)


def rollouts(key):
    """[M] members' rollouts: StepOut leaves [M, T, E, ...], every row a valid skill."""
    k = jax.random.split(key, 5)
    tr = SkillTransition(
        obs=jax.random.normal(k[0], (M, T, E, D)),
        z=jax.random.uniform(k[1], (M, T, E, Z), minval=-1, maxval=1),
        reward=jax.random.normal(k[2], (M, T, E)),
        next_obs=jax.random.normal(k[3], (M, T, E, D)),
        terminal=(jax.random.uniform(k[4], (M, T, E)) < 0.2).astype(jnp.float32),
        duration=jnp.broadcast_to(jnp.arange(1, E + 1, dtype=jnp.float32), (M, T, E)))
    return StepOut(transition=tr, valid=jnp.ones((M, T, E), bool),
                   reason=jnp.zeros((M, T, E), jnp.int32))


def member(tree, k):
    return jax.tree.map(lambda x: x[k], tree)


def with_nan(tree, k, where):
    """`tree` with member k's leaves at `where` (a function tree -> subtree) all NaN."""
    def poison(sub):
        return jax.tree.map(lambda x: x.at[k].set(jnp.nan), sub)
    leaves, treedef = jax.tree.flatten(tree)
    marked = jax.tree.flatten(where(jax.tree.unflatten(treedef, range(len(leaves)))))[0]
    for i in marked:
        leaves[i] = poison(leaves[i])
    return jax.tree.unflatten(treedef, leaves)


def trees_equal(a, b, equal_nan=False) -> bool:
    """Same structure, every leaf bit-equal (NaN == NaN where `equal_nan`)."""
    la, lb = (map(np.asarray, jax.tree.leaves(t)) for t in (a, b))
    return jax.tree.structure(a) == jax.tree.structure(b) and all(
        x.shape == y.shape and x.dtype == y.dtype and np.array_equal(
            x, y, equal_nan=equal_nan and np.issubdtype(x.dtype, np.floating))
        for x, y in zip(la, lb))


INJECTIONS = {   # where the NaN goes: (into the buffer (rollout), into the agent state)
    "reward": (lambda out: out.transition.reward, None),
    "next_obs": (lambda out: out.transition.next_obs, None),
    "q_params": (None, lambda agent: jax.tree.leaves(agent.q_params)[0]),
    "log_alpha": (None, lambda agent: agent.log_alpha),
    # Adam's first moment of the actor: the new parameters are NaN, every metric finite
    "policy_opt": (None, lambda agent: jax.tree.leaves(agent.policy_opt[0].mu)[0]),
}

guarded = jax.jit(jax.vmap(health.guarded_update(sac_update)))


@pytest.mark.parametrize("injection", list(INJECTIONS))
def test_guarded_update_halts_only_the_poisoned_member(injection):
    """health.guarded_update vmapped over 3 members: the NaN member's update is dropped
    (ok False, broke True, state exactly its input) and the others' results are bit for bit
    the clean run's; a member not `live` is left as it was without being marked broken.
    Catches: no guard (the NaN state kept); the guard reading the metrics only (the
    "policy_opt" NaN leaves every metric finite); `live` ignored (an idle member updated);
    `broke` set for a member that was not live."""
    into_out, into_agent = INJECTIONS[injection]
    agents = jax.vmap(AGENT.init)(jax.random.split(jax.random.PRNGKey(1), M))
    buffers = jax.vmap(AGENT.remember)(jax.vmap(lambda _: AGENT.init_buffer())(jnp.arange(M)),
                                       rollouts(jax.random.PRNGKey(2)))
    keys = jax.random.split(jax.random.PRNGKey(3), M)
    live = jnp.ones(M, bool)
    clean, clean_metrics, ok, broke = guarded(agents, buffers, keys, live)
    assert ok.tolist() == [True] * M and broke.tolist() == [False] * M
    assert not trees_equal(member(clean, BAD), member(agents, BAD))    # it does update

    bad_agents = with_nan(agents, BAD, into_agent) if into_agent else agents
    bad_buffers = with_nan(buffers, BAD, lambda b: into_out(
        StepOut(transition=b.data, valid=None))) if into_out else buffers
    new, metrics, ok, broke = guarded(bad_agents, bad_buffers, keys, live)
    assert ok.tolist() == [k != BAD for k in range(M)]
    assert broke.tolist() == [k == BAD for k in range(M)]
    assert trees_equal(member(new, BAD), member(bad_agents, BAD), equal_nan=True)
    for k in range(M):
        if k != BAD:
            assert trees_equal(member(new, k), member(clean, k))
            assert trees_equal(member(metrics, k), member(clean_metrics, k))

    # members that are not live (0 clean, 1 poisoned): untouched, and not marked broken
    idle = jnp.array([False, False, True])
    new, _, ok, broke = guarded(bad_agents, bad_buffers, keys, idle)
    assert ok.tolist() == [False, False, True] and broke.tolist() == [False] * M
    for k in (0, BAD):
        assert trees_equal(member(new, k), member(bad_agents, k), equal_nan=True)
    assert trees_equal(member(new, 2), member(clean, 2))


@pytest.mark.parametrize("injection", ["reward", "q_params"])
def test_train_learn_step_halts_the_member_and_keeps_the_others_bit_identical(injection):
    """train.py's learn step (make_learn: remember, E * U guarded updates, health.halt)
    vmapped over 3 members, three rounds. Round 1 clean; round 2 member 1 gets a NaN
    (rewards in its rollout, or its critics' parameters): it halts at episode 8 with its
    agent state and update count exactly as round 1 left them and finite reported
    metrics; round 3 clean data (the buffer fully replaced): it stays halted and frozen.
    Members 0 and 2: every field (agent, buffer, rng, counters, halted) and every metric
    bit for bit the run without the NaN. Catches: `halted` not recorded, or not read
    back (the member trains again once its data are clean); the halting episode recorded
    before the round's episodes are counted; metrics of dropped updates reported (NaN in
    the row); updates counted whether kept or not."""
    into_out, into_agent = INJECTIONS[injection]
    init, learn = make_learn(SimpleNamespace(num_envs=E, updates_per_episode=U), AGENT,
                             hist_steps=E)
    learn = jax.jit(jax.vmap(learn))
    states = jax.jit(jax.vmap(init))(jax.random.split(jax.random.PRNGKey(1), M))
    outs = [rollouts(jax.random.PRNGKey(10 + i)) for i in range(3)]
    keys = [(jax.random.split(jax.random.PRNGKey(20 + i), M),
             jax.random.split(jax.random.PRNGKey(30 + i), M)) for i in range(3)]

    s1, _ = learn(states, outs[0], *keys[0])
    assert s1.halted.tolist() == [-1] * M and s1.updates.tolist() == [E * U] * M

    def rounds(s, poison):
        out2 = with_nan(outs[1], BAD, into_out) if (poison and into_out) else outs[1]
        if poison and into_agent:
            s = s.replace(agent=with_nan(s.agent, BAD, into_agent))
        s2, info2 = learn(s, out2, *keys[1])
        s3, info3 = learn(s2, outs[2], *keys[2])
        return s, (s2, info2), (s3, info3)

    _, *clean = rounds(s1, poison=False)
    s_in, *bad = rounds(s1, poison=True)
    assert clean[-1][0].halted.tolist() == [-1] * M
    assert clean[-1][0].updates.tolist() == [3 * E * U] * M
    halted_at = 2 * E                                      # episodes after round 2
    for (s_clean, info_clean), (s_bad, info_bad) in zip(clean, bad):
        assert s_bad.halted.tolist() == [halted_at if k == BAD else -1 for k in range(M)]
        assert int(s_bad.updates[BAD]) == E * U            # none kept after round 1
        assert trees_equal(member(s_bad.agent, BAD), member(s_in.agent, BAD), equal_nan=True)
        assert all(bool(jnp.all(jnp.isfinite(v[BAD]))) for v in info_bad.values())
        for k in range(M):
            if k != BAD:
                assert trees_equal(member(s_bad, k), member(s_clean, k))
                assert trees_equal(member(info_bad, k), member(info_clean, k))
    # round 3 trains the clean members on: the halted one's stillness is not for lack of data
    assert not trees_equal(member(clean[1][0].agent, 0), member(clean[0][0].agent, 0))


def test_a_chunk_of_no_updates_reduces_to_zeros():
    """BC's downstream takes no update (updates_per_episode 0): its chunk's metrics are
    0, not the max of an empty array; kept updates alone count otherwise."""
    none = health.reduce_metrics({"q_abs_max": jnp.zeros((0,)), "q": jnp.zeros((0,))},
                                 jnp.zeros((0,)))
    assert float(none["q_abs_max"]) == 0.0 and float(none["q"]) == 0.0
    some = health.reduce_metrics({"q_abs_max": jnp.array([1.0, 5.0, 3.0]),
                                  "q": jnp.array([1.0, 2.0, 3.0])}, jnp.array([1, 0, 1]))
    assert float(some["q_abs_max"]) == 3.0 and float(some["q"]) == 2.0
