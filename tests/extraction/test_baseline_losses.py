"""The baselines' loss terms (SPiRL, SkiMo, BC: rows of extraction/methods.py) against NumPy
on tiny data, their batches, and the method table's values against the references."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcsl_jax.presets import get_config
from dcsl_jax.data.dataset import initial_lengths, sample_batch, sample_starts
from dcsl_jax.extraction.dcsl import losses
from dcsl_jax.extraction.dcsl.model import apply, init_params
from dcsl_jax.extraction.methods import METHODS, family, method_fields
from dcsl_jax.tasks import TASKS
from tests.extraction.method_configs import method_config


def _batch(dataset, cfg, key=3):
    lengths = initial_lengths(dataset, cfg)
    starts, count = sample_starts(dataset, lengths, cfg)
    return sample_batch(jax.random.PRNGKey(key), dataset, lengths, starts, count, cfg)


def _np(x):
    return np.asarray(x, np.float64)


def _log_normal(x, mean, log_std):
    """log N(x; mean, diag sigma^2) summed over the last axis, in float64."""
    x, mean, log_std = _np(x), _np(mean), _np(log_std)
    return np.sum(-0.5 * ((x - mean) / np.exp(log_std)) ** 2 - log_std
                  - 0.5 * np.log(2 * np.pi), -1)


def _kl_unit(mean, log_std):
    """Per-dim KL(N(mean, sigma^2) || N(0, 1))."""
    mean, log_std = _np(mean), _np(log_std)
    return -log_std + (np.exp(2 * log_std) + mean ** 2) / 2 - 0.5


# ------------------------------------------------------------------------- the table
def test_every_method_builds_a_valid_config_for_every_task():
    for name in METHODS:
        for task in TASKS:
            cfg = get_config(task, method=name)
            assert cfg.method == name and cfg.relabel.execution == METHODS[name].execution
            assert cfg.relabel.use_relabel == (METHODS[name].length == "relabel")


def test_the_table_carries_the_references_values():
    """Each value against the reference file cited in extraction/methods.py."""
    maze, kitchen = get_config("antmaze-large", method="spirl"), get_config("kitchen", method="spirl")
    assert (maze.loss.beta, kitchen.loss.beta) == (1e-2, 5e-4)        # hierarchical_cl kl_div_weight
    assert maze.relabel.init_length == maze.relabel.delta_min == 10 and maze.relabel.execution == "fixed"
    assert (maze.model.skill_encoder, maze.loss.prior_loss, maze.loss.kl_reduction) == ("actions", "nll", "mean")
    assert (maze.train.lr, maze.train.batch_size, maze.train.optimizer) == (1e-3, 128, "radam")   # spirl/train.py
    sk = get_config("pointmaze-large", method="skimo")
    assert (sk.loss.skill_sequence, sk.loss.target_rho, sk.loss.lambda_bc, sk.loss.beta) == (10, 0.5, 2.0, 1e-4)
    assert (sk.loss.lambda_st, sk.loss.lambda_re) == pytest.approx((2.0 / 10, 0.5 / 10))
    assert (sk.model.target_encoder, sk.model.target_ema_tau, sk.model.target_ema_every) == ("ema", 0.99, 2)
    assert (sk.train.lr, sk.train.grad_clip, sk.train.batch_size) == (1e-3, 100.0, 512)
    assert sk.model.skill_encoder == "actions_mlp"                              # skimo_maze lstm: false
    assert get_config("kitchen", method="skimo").model.skill_encoder == "actions"   # lstm: true
    assert family("pickplace-rp") == "kitchen" and family("antmaze-medium") == "maze"
    assert get_config("pointmaze-medium", method="dcsl-eps-m30").relabel.eps == -30.0
    k10 = get_config("kitchen", method="dcsl-k10")
    assert (k10.model.num_key_states, k10.relabel.delta_min, k10.relabel.use_relabel) == (10, 10, True)
    nosim = get_config("kitchen", method="dcsl-nosim")
    assert not nosim.loss.use_contrastive and not nosim.relabel.use_relabel and nosim.relabel.delta_min == 10
    assert get_config("kitchen") == get_config("kitchen", method="dcsl")
    assert method_fields("dcsl", "kitchen") == {"relabel.execution": "target", "method": "dcsl"}


def test_action_encoders_and_skill_rows_refuse_variable_lengths():
    with pytest.raises(ValueError, match="fixed-length"):
        method_config("spirl", relabel=dict(use_relabel=True))
    with pytest.raises(ValueError, match="fixed-length"):
        method_config("skimo", relabel=dict(delta_min=4))
    with pytest.raises(ValueError, match="use_contrastive=False"):
        method_config("bc", loss=dict(use_contrastive=True))


# ------------------------------------------------------------------------- SPiRL
@pytest.fixture(scope="module")
def spirl(dataset):
    cfg = method_config("spirl")
    return cfg, init_params(jax.random.PRNGKey(1), cfg), _batch(dataset, cfg)


def test_spirl_encodes_the_action_sequence_with_its_states(spirl, dataset):
    """q reads (a_t, s_t), t = 0..H-1 of the window, actions first."""
    cfg, params, batch = spirl
    x = losses.encoder_inputs(batch, cfg)
    assert x.shape == (cfg.train.batch_size, 10, cfg.data.action_dim + cfg.data.obs_dim)
    t = np.asarray(batch.index)[:, None] + np.arange(10)
    np.testing.assert_array_equal(x[..., :2], np.asarray(dataset.actions)[t])
    np.testing.assert_array_equal(x[..., 2:], np.asarray(dataset.observations)[t])
    np.testing.assert_array_equal(batch.window_mask, 1.0)     # every window exactly H
    # q depends on the actions (an action-sequence VAE), the decoder is closed-loop pi(a|s,z)
    moved = batch.replace(window_actions=batch.window_actions.at[:, 3].add(0.5))
    z0 = losses.encode_skill(params, batch, jax.random.PRNGKey(0), cfg).mean
    z1 = losses.encode_skill(params, moved, jax.random.PRNGKey(0), cfg).mean
    assert np.abs(np.asarray(z0 - z1)).max() > 1e-6


def test_spirl_embedding_terms_equal_numpy(spirl):
    """0.5 * MSE (unit-variance NLL) + beta * mean-over-dims KL + NLL prior fit."""
    cfg, params, batch = spirl
    skill = losses.encode_skill(params, batch, jax.random.PRNGKey(0), cfg)
    loss, m = losses.embedding_terms(params, batch, skill, cfg)
    obs, act = batch.window_obs, batch.window_actions
    z = jnp.broadcast_to(skill.z[:, None], obs.shape[:2] + skill.z.shape[-1:])
    a_mean, _ = apply(cfg, params, "skill_decoder", obs, z)
    mse = np.mean((_np(a_mean) - _np(act)) ** 2)
    kl = np.mean(_kl_unit(skill.mean, skill.log_std))
    p_mean, p_log_std = apply(cfg, params, "skill_prior", batch.key_states[:, 0])
    nll = np.mean(-np.clip(_log_normal(skill.pre_tanh, p_mean, p_log_std), -20, 10))
    assert float(m["bc"]) == pytest.approx(mse, rel=1e-5)
    assert float(m["kl_q_prior"]) == pytest.approx(kl, rel=1e-5)
    assert float(m["kl_skill_prior"]) == pytest.approx(nll, rel=1e-5)
    assert float(loss) == pytest.approx(0.5 * mse + cfg.loss.beta * kl + nll, rel=1e-5)
    np.testing.assert_allclose(skill.z, np.tanh(_np(skill.pre_tanh)), rtol=1e-6, atol=1e-7)


def test_spirl_prior_nll_is_clamped_and_does_not_train_q(spirl):
    cfg, params, batch = spirl
    skill = losses.encode_skill(params, batch, jax.random.PRNGKey(0), cfg)
    far = skill._replace(pre_tanh=skill.pre_tanh + 100.0)      # log p << -20: clamped
    _, prior = losses.kl_terms(params, batch, far, cfg)
    assert float(prior) == pytest.approx(20.0)
    only_prior = method_config("spirl", loss=dict(lambda_bc=0.0, beta=0.0))
    g = jax.grad(lambda p: losses.total_loss(p, batch, jax.random.PRNGKey(0), only_prior)[0])(
        params)["params"]
    norm = lambda tree: float(sum(jnp.sum(x ** 2) for x in jax.tree_util.tree_leaves(tree)))
    assert norm(g["skill_encoder_head"]) == 0.0 and norm(g["action_lstm"]) == 0.0
    assert norm(g["skill_prior_head"]) > 0.0
    for off in ("state_encoder_cell", "obs_decoder_mlp", "target_predictor_mlp",
                "skill_state_rep_mlp", "state_rep_mlp"):   # no E/O/T, no contrastive term
        assert norm(g[off]) == 0.0, off


def test_kl_reduction_mean_is_the_sum_over_the_skill_dims(spirl):
    cfg, params, batch = spirl
    skill = losses.encode_skill(params, batch, jax.random.PRNGKey(0), cfg)
    mean_kl, _ = losses.kl_terms(params, batch, skill, cfg)
    sum_kl, _ = losses.kl_terms(params, batch, skill, method_config("spirl", loss=dict(kl_reduction="sum")))
    assert float(sum_kl) == pytest.approx(cfg.model.skill_dim * float(mean_kl), rel=1e-5)


# ------------------------------------------------------------------------- SkiMo
@pytest.fixture(scope="module")
def skimo(dataset):
    cfg = method_config("skimo")
    params = init_params(jax.random.PRNGKey(1), cfg)
    target = jax.tree_util.tree_map(lambda x: x * 0.9, losses.state_encoder_params(params))
    return cfg, params, target, _batch(dataset, cfg)


def test_skimo_rows_are_consecutive_skills_of_one_episode(skimo, dataset):
    cfg, _, _, batch = skimo
    L, H = cfg.loss.skill_sequence, cfg.relabel.init_length
    index = np.asarray(batch.index).reshape(-1, L)
    assert index.shape == (cfg.train.batch_size, L)
    np.testing.assert_array_equal(index - index[:, :1], np.tile(np.arange(L) * H, (len(index), 1)))
    end = np.asarray(dataset.episode_end)
    assert (index[:, 0] + L * H <= end[index[:, 0]]).all()       # the whole row fits
    starts = np.asarray(batch.key_states[:, 0]).reshape(cfg.train.batch_size, L, -1)
    targets = np.asarray(batch.target_state).reshape(cfg.train.batch_size, L, -1)
    np.testing.assert_array_equal(targets[:, :-1], starts[:, 1:])   # s_{t+(l+1)H}
    # SkiMo's maze q: the H actions flattened and s_0
    x = losses.encoder_inputs(batch, cfg)
    t = np.asarray(batch.index)
    np.testing.assert_array_equal(x[:, :, 2:][:, 0], np.asarray(dataset.observations)[t])


def test_skimo_consistency_and_reconstruction_equal_numpy(skimo):
    cfg, params, target, batch = skimo
    skill = losses.encode_skill(params, batch, jax.random.PRNGKey(0), cfg)
    loss, m = losses.target_terms(params, batch, skill, cfg, target_params=target)
    L, B = cfg.loss.skill_sequence, cfg.train.batch_size
    s = _np(batch.key_states[:, 0]).reshape(B, L, -1)
    bounds = np.concatenate([s, _np(batch.target_state).reshape(B, L, -1)[:, -1:]], 1)
    E = lambda p, x: _np(apply(cfg, p, "state_encoder", jnp.asarray(x, jnp.float32)))
    h = E(params, bounds)
    recon = np.mean(np.sum((bounds - _np(apply(cfg, params, "obs_decoder",
                                               jnp.asarray(h, jnp.float32)))) ** 2, -1))
    z = _np(skill.z).reshape(B, L, -1)
    pred, cons = h[:, 0], np.zeros(B)
    for l in range(L):                       # the latent rollout feeds T its own output
        pred = _np(apply(cfg, params, "target_predictor", jnp.asarray(pred, jnp.float32),
                         jnp.asarray(z[:, l], jnp.float32)))
        cons += 0.5 ** l * np.mean((pred - E(target, bounds[:, l + 1])) ** 2, -1)
    assert float(m["reconstruction"]) == pytest.approx(recon, rel=1e-4)
    assert float(m["target_prediction"]) == pytest.approx(np.mean(cons), rel=1e-4)
    assert float(loss) == pytest.approx(0.05 * recon + 0.2 * np.mean(cons), rel=1e-4)


def test_skimo_target_is_the_ema_encoder_without_gradient(skimo):
    cfg, params, target, batch = skimo
    skill = losses.encode_skill(params, batch, jax.random.PRNGKey(0), cfg)
    g = jax.grad(lambda t: losses.target_terms(params, batch, skill, cfg, t)[0])(target)
    assert all(float(jnp.abs(x).max()) == 0.0 for x in jax.tree_util.tree_leaves(g))
    with pytest.raises(ValueError, match="target_params"):
        losses.target_terms(params, batch, skill, cfg)


def test_skimo_single_skill_rows_are_dcsls_target_loss(dataset):
    """skill_sequence = 1 leaves L_target as DCSL's (one T step to E'(s_{t+H}))."""
    cfg = method_config("skimo", model=dict(target_encoder="online"), loss=dict(skill_sequence=1, target_reduction="sum", lambda_re=1.0, lambda_st=2.0), train=dict(batch_size=16))
    params = init_params(jax.random.PRNGKey(1), cfg)
    batch = _batch(dataset, cfg)
    skill = losses.encode_skill(params, batch, jax.random.PRNGKey(0), cfg)
    s_t = batch.key_states[:, 0]
    h_t, h_T = (apply(cfg, params, "state_encoder", x) for x in (s_t, batch.target_state))
    pred = np.mean(np.sum(np.square(_np(apply(cfg, params, "target_predictor", h_t, skill.z))
                                    - _np(h_T)), -1))
    recon = np.mean(np.sum((_np(s_t) - _np(apply(cfg, params, "obs_decoder", h_t))) ** 2, -1))
    loss, _ = losses.target_terms(params, batch, skill, cfg)
    assert float(loss) == pytest.approx(recon + 2.0 * pred, rel=1e-5)


# ------------------------------------------------------------------------- BC
def test_bc_is_a_regression_of_the_action_on_the_state_alone(dataset):
    cfg = method_config("bc")
    params = init_params(jax.random.PRNGKey(1), cfg)
    assert "skill_encoder_head" not in params["params"]
    assert params["params"]["skill_decoder_head"]["mlp"]["dense_0"]["kernel"].shape[0] == 4
    batch = _batch(dataset, cfg)
    assert batch.window_obs.shape[1] == 2
    total, m = losses.total_loss(params, batch, jax.random.PRNGKey(0), cfg)
    a_mean, _ = apply(cfg, params, "skill_decoder", batch.window_obs,
                      jnp.zeros(batch.window_obs.shape[:2] + (cfg.model.skill_dim,)))
    mse = np.mean((_np(a_mean) - _np(batch.window_actions)) ** 2)
    assert float(total) == pytest.approx(mse, rel=1e-5)
    assert float(m["kl_q_prior"]) == 0.0
    z = jax.random.uniform(jax.random.PRNGKey(2), (5, cfg.model.skill_dim), minval=-1, maxval=1)
    obs = jnp.broadcast_to(batch.window_obs[0, :1], (5, cfg.data.obs_dim))
    out, _ = apply(cfg, params, "skill_decoder", obs, z)
    np.testing.assert_array_equal(out, jnp.broadcast_to(out[:1], out.shape))   # z ignored
