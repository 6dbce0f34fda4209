"""Observation normalisation (issue #14): statistics, the extraction's view of the states,
and SkillSet's mapping back to raw units, in memory and through a run directory."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcsl_jax.data.dataset import from_arrays
from dcsl_jax.data.normalize import model_view, obs_norm_stats
from dcsl_jax.extraction.stage import extract
from dcsl_jax.extraction.dcsl.train import init_train_state, relabel_state, train_step
from dcsl_jax.extraction.dcsl.model import apply, predicted_target_state
from dcsl_jax.extraction.skillset import SkillSet
from tests.helpers import random_arrays, tiny_config

NORM = {"data.obs_norm": True, "train.steps": 5, "train.scan_steps": 5, "relabel.relabel_every": 5, "train.checkpoint_every": 5}


@pytest.fixture(scope="module")
def far_dataset():
    """Random walks far from the origin on two dims (AntMaze-like x, y)."""
    arrays = random_arrays(seed=4)
    arrays["observations"][:, :2] += np.float32(30.0)
    return from_arrays(arrays)


def test_obs_norm_statistics_equal_numpys_with_the_floor():
    rng = np.random.default_rng(0)
    obs = rng.normal([30.0, -2.0, 0.0], [5.0, 0.1, 0.0], size=(500, 3)).astype(np.float32)
    obs[:, 2] = 1.5 + rng.normal(0.0, 1e-5, 500)                 # (almost) constant dim
    norm = obs_norm_stats(jnp.asarray(obs), min_std=1e-2)
    x = obs.astype(np.float64)
    np.testing.assert_allclose(norm.mean, x.mean(0), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(norm.std, np.maximum(x.std(0), 1e-2), rtol=1e-5)
    assert float(norm.std[2]) == pytest.approx(1e-2)


def test_extraction_sees_normalised_states_in_the_losses_and_in_relabel(far_dataset):
    """A normalised run = a plain run on the pre-normalised dataset (same params)."""
    cfg = tiny_config(data=dict(obs_norm=True))
    state = init_train_state(jax.random.PRNGKey(0), cfg, far_dataset)
    plain, view = state.replace(obs_norm=None), model_view(far_dataset, state.obs_norm)
    assert float(jnp.abs(jnp.mean(view.observations, 0)).max()) < 1e-4
    plain_cfg = cfg.replace(data=dict(obs_norm=False))     # the plain run's own Config
    a, _ = train_step(state, far_dataset, cfg)
    b, _ = train_step(plain, view, plain_cfg)
    for x, y in zip(jax.tree_util.tree_leaves(a.params), jax.tree_util.tree_leaves(b.params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    np.testing.assert_array_equal(relabel_state(state, far_dataset, cfg).lengths,
                                  relabel_state(plain, view, plain_cfg).lengths)


def test_a_normalised_skillset_maps_targets_back_to_raw_units(far_dataset):
    cfg = tiny_config(data=dict(obs_norm=True))
    state = init_train_state(jax.random.PRNGKey(0), cfg, far_dataset)
    skills = SkillSet.from_state(cfg, state)
    norm = state.obs_norm
    obs = far_dataset.observations[:7]
    z = jnp.tanh(jax.random.normal(jax.random.PRNGKey(1), (7, cfg.model.skill_dim)))
    model_obs = (obs - norm.mean) / norm.std
    expected = predicted_target_state(cfg, state.params, model_obs, z) * norm.std + norm.mean
    np.testing.assert_allclose(skills.target(obs, z), expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(skills.prior(obs)[0],
                               apply(cfg, state.params, "skill_prior", model_obs)[0], rtol=1e-6)
    raw = SkillSet(params=state.params, cfg=cfg)          # the same nets without the norm
    np.testing.assert_allclose(skills.target(obs, z),
                               raw.target(model_obs, z) * norm.std + norm.mean, rtol=1e-5)
    # the threshold is in raw units: a state 0.5 x threshold away on a termination dim
    s_hat = skills.target(obs, z)
    dim = cfg.data.termination_dims[0]
    assert bool(jnp.all(skills.reached(s_hat, s_hat.at[:, dim].add(0.5 * cfg.data.termination_threshold))))
    assert not bool(jnp.any(skills.reached(s_hat, s_hat.at[:, dim].add(2 * cfg.data.termination_threshold))))


def test_obs_norm_round_trips_through_a_run_directory(tmp_path, far_dataset):
    cfg = tiny_config(**NORM)
    state, _ = extract(cfg, tmp_path / "norm", dataset=far_dataset, progress=False)
    loaded = SkillSet.load(tmp_path / "norm")
    np.testing.assert_array_equal(loaded.obs_shift, state.obs_norm.mean)
    np.testing.assert_array_equal(loaded.obs_scale, state.obs_norm.std)
    obs = far_dataset.observations[:5]
    z = jnp.zeros((5, cfg.model.skill_dim))
    np.testing.assert_array_equal(loaded.target(obs, z),
                                  SkillSet.from_state(cfg, state).target(obs, z))
    extract(tiny_config(**{**NORM, "data.obs_norm": False}), tmp_path / "raw", dataset=far_dataset,
            progress=False)
    assert SkillSet.load(tmp_path / "raw").obs_shift is None


def test_mse_skills_refuse_the_sampling_decoder(far_dataset):
    cfg = tiny_config(loss=dict(bc_loss="mse"))
    state = init_train_state(jax.random.PRNGKey(0), cfg, far_dataset)
    with pytest.raises(ValueError, match="bc_loss='mse'"):
        SkillSet.from_state(cfg, state, decoder="sample")
    assert SkillSet.from_state(cfg, state).decoder == "mean"


# ---------------------------------------------------------------- execution as data, stacks

def _method_skills(method, seed=0, **overrides):
    from dcsl_jax.extraction.dcsl.model import init_params
    from tests.extraction.method_configs import method_config
    cfg = method_config(method, **overrides)
    return SkillSet(params=init_params(jax.random.PRNGKey(seed), cfg), cfg=cfg)


def test_a_stack_of_methods_carries_each_ones_execution_and_networks():
    from dcsl_jax.extraction.skillset import member, stack
    dcsl, spirl = _method_skills("dcsl"), _method_skills("spirl", seed=1)
    both = stack([dcsl, spirl])
    np.testing.assert_array_equal(both.rule.max_skill_steps, [dcsl.cfg.relabel.delta_max, 10])
    np.testing.assert_array_equal(both.rule.target_ended, [True, False])
    assert both.max_skill_steps == dcsl.cfg.relabel.delta_max and both.cfg == dcsl.cfg
    obs = jnp.linspace(-1.0, 1.0, 12).reshape(3, 4)
    z = jnp.full((3, dcsl.skill_dim), 0.3)
    for k, own in enumerate((dcsl, spirl)):
        one = member(both, k)
        np.testing.assert_array_equal(one.prior(obs)[0], own.prior(obs)[0])
        np.testing.assert_array_equal(one.act(obs, z), own.act(obs, z))
        np.testing.assert_array_equal(one.reached(obs, obs), own.reached(obs, obs))
    np.testing.assert_array_equal(member(both, 0).skill_target(obs, z), dcsl.target(obs, z))
    assert not np.asarray(member(both, 1).skill_target(obs, z)).any()   # SPiRL has no target
    assert member(both, 1).with_max_skill_steps(7).max_skill_steps == 7


def test_a_stack_refuses_skills_of_another_task_or_a_flat_policy():
    from dcsl_jax.extraction.skillset import stack
    dcsl = _method_skills("dcsl")
    with pytest.raises(ValueError, match="hidden"):
        stack([dcsl, _method_skills("dcsl", model=dict(hidden=8))])
    with pytest.raises(ValueError, match="flat policy"):
        stack([dcsl, _method_skills("bc")])
    with pytest.raises(ValueError, match="state_encoder"):        # CEM keeps each E
        stack([dcsl, _method_skills("skimo")], latent=True)
    kept = stack([dcsl, _method_skills("skimo")])                 # SAC: SkiMo's E unused
    assert "state_encoder_mlp" not in kept.params["params"]


def test_the_skills_alone_load_as_the_full_skill_set(tmp_path):
    full = _method_skills("dcsl")
    full.save(tmp_path / "alone", step=3, summary={"steps": 3})
    alone = SkillSet.load(tmp_path / "alone")
    assert set(alone.params["params"]) < set(full.params["params"])   # no q, phi, psi
    obs = jnp.linspace(-1.0, 1.0, 8).reshape(2, 4)
    z = jnp.full((2, full.skill_dim), -0.2)
    np.testing.assert_array_equal(alone.target(obs, z), full.target(obs, z))
    np.testing.assert_array_equal(alone.act(obs, z), full.act(obs, z))
    with pytest.raises(FileExistsError):
        full.save(tmp_path / "alone", step=3)
