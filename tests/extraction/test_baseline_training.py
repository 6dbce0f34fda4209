"""Each method learns on a tiny dataset, and its seed sweep equals its single runs
(extraction under the runner, SkillSet.load of one seed of the sweep)."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcsl_jax.data.dataset import from_arrays
from dcsl_jax.extraction.dcsl.train import init_train_state, train_chunk
from dcsl_jax.extraction.skillset import SkillSet
from dcsl_jax.extraction.stage import extract
from tests.extraction.method_configs import method_config

RUN = {"train.steps": 20, "train.scan_steps": 10, "relabel.relabel_every": 10, "train.checkpoint_every": 10}


@pytest.fixture(scope="module")
def blocks():
    """Episodes of 10-step blocks, each with one constant action (a random direction);
    the state is (position, velocity = the last action), so the actions of a window are
    one skill and the state tells the action except at a block's first step."""
    rng = np.random.default_rng(0)
    lengths = [120, 150, 130]
    obs, act, timeouts = [], [], []
    for n in lengths:
        theta = np.repeat(rng.uniform(0, 2 * np.pi, n // 10 + 1), 10)[:n]
        a = 0.8 * np.stack([np.cos(theta), np.sin(theta)], -1)
        vel = np.concatenate([np.zeros((1, 2)), a[:-1]])
        pos = np.cumsum(0.1 * vel, 0)
        obs.append(np.concatenate([pos, vel], -1))
        act.append(a)
        timeouts.append(np.arange(n) == n - 1)
    cat = lambda xs: np.concatenate(xs).astype(np.float32)
    return from_arrays(dict(observations=cat(obs), actions=cat(act),
                            timeouts=np.concatenate(timeouts)))


@pytest.mark.parametrize("method", ["spirl", "skimo", "bc"])
def test_each_method_learns_its_reconstruction(method, blocks):
    cfg = method_config(method, relabel=dict(relabel_every=300), train=dict(scan_steps=100, steps=300, checkpoint_every=300, lr=1e-3))
    state = init_train_state(jax.random.PRNGKey(0), cfg, blocks)
    state, first = train_chunk(state, blocks, cfg, jnp.int32(100))
    for _ in range(2):
        state, last = train_chunk(state, blocks, cfg, jnp.int32(100))
    # the actions back from the skill (SPiRL, SkiMo) or from the state (BC)
    assert float(last["action_mse"]) < 0.5 * float(first["action_mse"]), method
    if method == "skimo":   # and SkiMo's skill dynamics and state reconstruction
        assert float(last["target_prediction"]) < 0.5 * float(first["target_prediction"])
        assert float(last["reconstruction"]) < 0.5 * float(first["reconstruction"])


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory, dataset):
    """Per method: a 2-seed sweep in a run directory and the two single-seed runs."""
    tmp = tmp_path_factory.mktemp("methods")
    out = {}
    for method in ("spirl", "skimo", "bc"):
        cfg = method_config(method, **RUN)
        sweep, _ = extract(cfg, tmp / method, seeds=2, dataset=dataset, progress=False)
        single = [extract(cfg.replace(train=dict(seed=k)), None, dataset=dataset,
                          progress=False)[0] for k in (0, 1)]
        out[method] = dict(cfg=cfg, sweep=sweep, single=single, run=tmp / method)
    return out


@pytest.mark.parametrize("method", ["spirl", "skimo", "bc"])
def test_seed_k_of_a_method_sweep_equals_its_single_run(method, sweeps):
    """Float tolerance: the sweep's batched matmuls reduce in another order (test_sweep)."""
    run = sweeps[method]
    sweep, single = run["sweep"], run["single"]
    leaves = lambda t: [np.asarray(x) for x in jax.tree_util.tree_leaves(t)]
    for k in (0, 1):
        for a, b in zip(leaves(sweep), leaves(single[k])):
            np.testing.assert_allclose(a[k], b, rtol=1e-5, atol=1e-5)
    kernel = np.asarray(sweep.params["params"]["skill_decoder_head"]["mlp"]["dense_0"]["kernel"])
    assert not np.allclose(kernel[0], kernel[1])                 # the seeds differ


@pytest.mark.parametrize("method", ["spirl", "skimo", "bc"])
def test_a_method_run_loads_as_skills_with_its_execution_rule(method, sweeps):
    run = sweeps[method]
    skills = SkillSet.load(run["run"], seed=1)
    assert skills.cfg.method == method and skills.cfg.relabel.execution == "fixed"
    assert skills.max_skill_steps == run["cfg"].relabel.init_length
    for a, b in zip(jax.tree_util.tree_leaves(skills.params),
                    jax.tree_util.tree_leaves(run["sweep"].params)):   # seed 1 of the sweep
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[1])
    obs = jnp.zeros((3, 4))
    z = jax.random.uniform(jax.random.PRNGKey(0), (3, skills.skill_dim), minval=-1, maxval=1)
    a = skills.act(obs, z)
    assert a.shape == (3, 2) and not np.asarray(skills.reached(obs, obs)).any()
    if method == "bc":                                         # a flat policy: z is ignored
        np.testing.assert_array_equal(a, jnp.broadcast_to(a[:1], a.shape))
