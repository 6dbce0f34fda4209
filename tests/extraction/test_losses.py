"""Each loss term against values computed by hand or by an independent formula."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcsl_jax.extraction.dcsl import losses
from dcsl_jax.data.dataset import initial_lengths, sample_batch, start_table, valid_starts
from dcsl_jax.extraction.dcsl.model import apply
from dcsl_jax.nets import kl_tanh_gaussians
from tests.helpers import tiny_config


@pytest.fixture(scope="module")
def batch(dataset, cfg):
    lengths = initial_lengths(dataset, cfg)
    starts, count = start_table(valid_starts(dataset, lengths))
    return sample_batch(jax.random.PRNGKey(3), dataset, lengths, starts, count, cfg)


def test_kl_of_identical_gaussians_is_zero():
    mean = jnp.array([[0.3, -1.0, 2.0]])
    log_std = jnp.array([[-0.5, 0.0, 0.7]])
    assert float(kl_tanh_gaussians(mean, log_std, mean, log_std)[0]) == pytest.approx(0.0, abs=1e-6)


def test_kl_matches_closed_form():
    m1, s1, m2, s2 = 0.5, 0.8, -0.2, 1.3
    expected = np.log(s2 / s1) + (s1 ** 2 + (m1 - m2) ** 2) / (2 * s2 ** 2) - 0.5
    got = kl_tanh_gaussians(jnp.array([[m1]]), jnp.log(jnp.array([[s1]])),
                            jnp.array([[m2]]), jnp.log(jnp.array([[s2]])))
    assert float(got[0]) == pytest.approx(expected, rel=1e-5)


def test_nce_perfectly_separated_logits_give_zero_loss():
    logits = jnp.where(jnp.eye(8, dtype=bool), 50.0, -50.0)
    assert float(losses.nce_binary_loss(logits)) == pytest.approx(0.0, abs=1e-6)


def test_nce_uninformative_logits_give_two_log_two():
    assert float(losses.nce_binary_loss(jnp.zeros((5, 5)))) == pytest.approx(2 * np.log(2), rel=1e-6)


def test_nce_matches_explicit_formula():
    logits = jax.random.normal(jax.random.PRNGKey(0), (6, 6))
    sig = lambda x: 1 / (1 + np.exp(-x))
    L = np.asarray(logits, np.float64)
    expected = np.mean([-np.log(sig(L[i, i]))
                        - np.mean([np.log(1 - sig(L[i, j])) for j in range(6) if j != i])
                        for i in range(6)])
    assert float(losses.nce_binary_loss(logits)) == pytest.approx(expected, rel=1e-5)


def test_contrastive_negatives_are_other_windows(params, batch, cfg):
    """Column j of the logits depends only on window j's positive state."""
    skill = losses.encode_skill(params, batch, jax.random.PRNGKey(0), cfg)
    base = losses.contrastive_logits(params, batch, skill, cfg)
    moved = batch.replace(positive_state=batch.positive_state.at[2].add(1.0))
    new = losses.contrastive_logits(params, moved, skill, cfg)
    changed = np.any(np.abs(np.asarray(new - base)) > 1e-7, axis=0)
    assert changed[2] and not changed[np.arange(len(changed)) != 2].any()


@pytest.mark.parametrize("bc_loss", ["nll", "mse"])
def test_bc_ignores_steps_past_the_skill_length(params, batch, bc_loss):
    cfg = tiny_config(loss=dict(bc_loss=bc_loss))
    rng = jax.random.PRNGKey(5)
    loss, _ = losses.embedding_loss(params, batch, rng, cfg)
    past = batch.window_mask == 0
    assert past.any()
    junk = batch.replace(window_actions=jnp.where(past[..., None], 99.0, batch.window_actions))
    loss_junk, _ = losses.embedding_loss(params, junk, rng, cfg)
    assert float(loss_junk) == pytest.approx(float(loss), rel=1e-6)
    inside = batch.replace(window_actions=batch.window_actions.at[:, 0].add(0.5))
    assert float(losses.embedding_loss(params, inside, rng, cfg)[0]) != pytest.approx(float(loss))


def test_target_loss_matches_hand_computation(params, batch, cfg):
    skill = losses.encode_skill(params, batch, jax.random.PRNGKey(0), cfg)
    loss, m = losses.target_terms(params, batch, skill, cfg)
    s_t = batch.key_states[:, 0]
    h_t = apply(cfg, params, "state_encoder", s_t)
    h_T = apply(cfg, params, "state_encoder", batch.target_state)
    recon = np.mean(np.sum(np.square(s_t - apply(cfg, params, "obs_decoder", h_t)), -1))
    pred = np.mean(np.sum(np.square(apply(cfg, params, "target_predictor", h_t, skill.z) - h_T), -1))
    assert float(m["reconstruction"]) == pytest.approx(recon, rel=1e-5)
    assert float(loss) == pytest.approx(cfg.loss.lambda_re * recon + cfg.loss.lambda_st * pred, rel=1e-5)


def test_total_is_the_sum_of_the_terms(params, batch, cfg):
    total, m = losses.total_loss(params, batch, jax.random.PRNGKey(0), cfg)
    parts = m["loss_embedding"] + m["loss_contrastive"] + m["loss_target"]
    assert float(total) == pytest.approx(float(parts), rel=1e-6)
    for single in (losses.embedding_loss, losses.contrastive_loss, losses.target_loss):
        name = single.__name__.replace("_loss", "")
        assert float(single(params, batch, jax.random.PRNGKey(0), cfg)[0]) == pytest.approx(
            float(m[f"loss_{name}"]), rel=1e-5)


def test_skill_prior_term_does_not_train_the_encoder(params, batch):
    """KL(sg(q) || p): with every other weight 0, q's parameters get no gradient."""
    only_prior = tiny_config(loss=dict(lambda_bc=0.0, beta=0.0, lambda_cl=0.0, lambda_re=0.0, lambda_st=0.0))
    grads = jax.grad(lambda p: losses.total_loss(p, batch, jax.random.PRNGKey(0), only_prior)[0])(params)
    g = grads["params"]
    norm = lambda tree: float(sum(jnp.sum(x ** 2) for x in jax.tree_util.tree_leaves(tree)))
    assert norm(g["skill_encoder_head"]) == 0.0 and norm(g["key_state_lstm"]) == 0.0
    assert norm(g["skill_prior_head"]) > 0.0


def test_contrastive_switch_removes_the_term(params, batch):
    off = tiny_config(loss=dict(use_contrastive=False), relabel=dict(use_relabel=False))
    _, m = losses.total_loss(params, batch, jax.random.PRNGKey(0), off)
    assert float(m["loss_contrastive"]) == 0.0 and float(m["nce"]) > 0.0


def test_without_contrastive_relabeling_is_refused():
    """'w/o sim' would relabel with a random f: the Config says to turn relabel off."""
    with pytest.raises(ValueError, match="use_relabel=False"):
        tiny_config(loss=dict(use_contrastive=False))
    assert not tiny_config(loss=dict(use_contrastive=False), relabel=dict(use_relabel=False)).loss.use_contrastive


def test_key_state_bc_scope_uses_only_key_actions(params, batch):
    cfg_keys = tiny_config(loss=dict(bc_scope="key_states"))
    rng = jax.random.PRNGKey(2)
    loss, _ = losses.embedding_loss(params, batch, rng, cfg_keys)
    junk = batch.replace(window_actions=batch.window_actions + 5.0)
    assert float(losses.embedding_loss(params, junk, rng, cfg_keys)[0]) == pytest.approx(float(loss))


def test_predicted_target_state_has_the_observation_shape(params, batch, cfg):
    from dcsl_jax.extraction.dcsl.model import predicted_target_state
    z = jnp.zeros((batch.key_states.shape[0], cfg.model.skill_dim))
    pred = predicted_target_state(cfg, params, batch.key_states[:, 0], z)
    assert pred.shape == batch.key_states[:, 0].shape and bool(jnp.all(jnp.isfinite(pred)))


# ---------------------------------------------------------------- readings (issue #14)
def _masked_np(x, mask):
    x, mask = np.asarray(x, np.float64), np.asarray(mask, np.float64)
    return np.mean(np.sum(x * mask, -1) / np.maximum(np.sum(mask, -1), 1.0))


def test_default_bc_is_the_gaussian_nll_bit_for_bit(params, batch, cfg):
    from dcsl_jax.nets import gaussian_log_prob
    skill = losses.encode_skill(params, batch, jax.random.PRNGKey(0), cfg)
    loss, m = losses.embedding_terms(params, batch, skill, cfg)
    z = jnp.broadcast_to(skill.z[:, None, :], batch.window_obs.shape[:2] + skill.z.shape[-1:])
    mean, log_std = apply(cfg, params, "skill_decoder", batch.window_obs, z)
    nll = losses.masked_mean(-gaussian_log_prob(batch.window_actions, mean, log_std),
                             batch.window_mask)
    assert np.asarray(m["bc"]) == np.asarray(nll) == np.asarray(m["bc_nll"])
    expected = cfg.loss.lambda_bc * nll + cfg.loss.beta * m["kl_q_prior"] + cfg.loss.lambda_sp * m["kl_skill_prior"]
    assert np.asarray(loss) == np.asarray(expected)


def test_bc_mse_is_the_masked_mean_squared_error_of_the_decoder_mean(params, batch):
    cfg = tiny_config(loss=dict(bc_loss="mse"))
    skill = losses.encode_skill(params, batch, jax.random.PRNGKey(0), cfg)
    loss, m = losses.embedding_terms(params, batch, skill, cfg)
    z = jnp.broadcast_to(skill.z[:, None, :], batch.window_obs.shape[:2] + skill.z.shape[-1:])
    mean, _ = apply(cfg, params, "skill_decoder", batch.window_obs, z)
    sq = np.mean(np.square(np.asarray(mean, np.float64) - np.asarray(batch.window_actions)), -1)
    expected = _masked_np(sq, batch.window_mask)
    assert float(m["bc"]) == pytest.approx(expected, rel=1e-5)
    assert float(loss) == pytest.approx(cfg.loss.lambda_bc * expected + cfg.loss.beta * float(m["kl_q_prior"])
                                        + cfg.loss.lambda_sp * float(m["kl_skill_prior"]), rel=1e-5)
    # the decoder's log-std gets no gradient from the MSE
    only_bc = tiny_config(loss=dict(bc_loss="mse", beta=0.0, lambda_sp=0.0))
    g = jax.grad(lambda p: losses.embedding_terms(p, batch, skill, only_bc)[0])(params)
    out = g["params"]["skill_decoder_head"]["mlp"][f"dense_{cfg.model.mlp_layers - 1}"]
    a = cfg.data.action_dim            # the head's last layer: [mean (a) | log_std (a)]
    assert float(jnp.abs(out["kernel"][:, a:]).max()) == 0.0
    assert float(jnp.abs(out["bias"][a:]).max()) == 0.0
    assert float(jnp.abs(out["kernel"][:, :a]).max()) > 0.0


def _today_target_terms(params, batch, skill, cfg):
    """L_target as it was before the readings switches (online target, summed)."""
    s_t = batch.key_states[:, 0]
    both = apply(cfg, params, "state_encoder", jnp.stack([s_t, batch.target_state]))
    h_t, h_target = both[0], both[1]
    recon = jnp.mean(jnp.sum((s_t - apply(cfg, params, "obs_decoder", h_t)) ** 2, -1))
    pred = apply(cfg, params, "target_predictor", h_t, skill.z)
    target = jnp.mean(jnp.sum((pred - h_target) ** 2, -1))
    return cfg.loss.lambda_re * recon + cfg.loss.lambda_st * target


def test_default_target_terms_are_todays_bit_for_bit(params, batch, cfg):
    skill = losses.encode_skill(params, batch, jax.random.PRNGKey(0), cfg)
    loss, m = losses.target_terms(params, batch, skill, cfg)
    assert np.asarray(loss) == np.asarray(_today_target_terms(params, batch, skill, cfg))
    g_now = jax.grad(lambda p: losses.target_terms(p, batch, skill, cfg)[0])(params)
    g_old = jax.grad(lambda p: _today_target_terms(p, batch, skill, cfg))(params)
    for a, b in zip(jax.tree_util.tree_leaves(g_now), jax.tree_util.tree_leaves(g_old)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    h = np.asarray(apply(cfg, params, "state_encoder", batch.key_states[:, 0]), np.float64)
    assert float(m["latent_norm"]) == pytest.approx(np.mean(np.linalg.norm(h, axis=-1)), rel=1e-5)


def test_mean_reduction_averages_the_latent_error(params, batch):
    summed, mean = tiny_config(), tiny_config(loss=dict(target_reduction="mean"))
    skill = losses.encode_skill(params, batch, jax.random.PRNGKey(0), summed)
    _, m_sum = losses.target_terms(params, batch, skill, summed)
    loss, m_mean = losses.target_terms(params, batch, skill, mean)
    h_t = apply(summed, params, "state_encoder", batch.key_states[:, 0])
    h_T = np.asarray(apply(summed, params, "state_encoder", batch.target_state), np.float64)
    pred = np.asarray(apply(summed, params, "target_predictor", h_t, skill.z), np.float64)
    expected = np.mean(np.mean(np.square(pred - h_T), -1))
    assert float(m_mean["target_prediction"]) == pytest.approx(expected, rel=1e-5)
    assert float(m_mean["target_prediction"]) == pytest.approx(
        float(m_sum["target_prediction"]) / summed.model.state_latent, rel=1e-5)
    assert float(loss) == pytest.approx(mean.loss.lambda_re * float(m_mean["reconstruction"])
                                        + mean.loss.lambda_st * expected, rel=1e-5)


def test_stop_grad_and_ema_targets_send_no_gradient_into_e_through_the_target(params, batch):
    """online = stop_grad + the through-target path; ema (with E's own values) = stop_grad;
    nothing reaches the EMA params."""
    only_st = {"loss.lambda_re": 0.0}
    online, sg = tiny_config(**only_st), tiny_config(**only_st, model=dict(target_encoder="stop_grad"))
    ema = tiny_config(**only_st, model=dict(target_encoder="ema"))
    skill = losses.encode_skill(params, batch, jax.random.PRNGKey(0), online)
    target = losses.state_encoder_params(params)
    grad = lambda c, **kw: jax.grad(lambda p: losses.target_terms(p, batch, skill, c, **kw)[0])(params)
    g_on, g_sg, g_ema = grad(online), grad(sg), grad(ema, target_params=target)

    def through_target(p):          # lambda_ST ||sg(T(E(s_t), z)) - E(s_{t+H})||^2
        h_t = apply(online, params, "state_encoder", batch.key_states[:, 0])
        pred = jax.lax.stop_gradient(apply(online, params, "target_predictor", h_t, skill.z))
        h_T = apply(online, p, "state_encoder", batch.target_state)
        return online.loss.lambda_st * jnp.mean(jnp.sum((pred - h_T) ** 2, -1))
    g_path = jax.grad(through_target)(params)
    enc = lambda g: g["params"]["state_encoder_cell"]
    for on, s, path in zip(*(jax.tree_util.tree_leaves(enc(g)) for g in (g_on, g_sg, g_path))):
        np.testing.assert_allclose(np.asarray(on), np.asarray(s + path), rtol=1e-4, atol=1e-6)
    assert max(float(jnp.abs(x).max()) for x in jax.tree_util.tree_leaves(enc(g_path))) > 1e-4
    for a, b in zip(jax.tree_util.tree_leaves(g_sg), jax.tree_util.tree_leaves(g_ema)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)
    # same values as online (E's own params as the target)
    for c, kw in ((sg, {}), (ema, {"target_params": target})):
        assert float(losses.target_terms(params, batch, skill, c, **kw)[0]) == pytest.approx(
            float(losses.target_terms(params, batch, skill, online)[0]), rel=1e-6)
    g_target = jax.grad(lambda t: losses.target_terms(params, batch, skill, ema,
                                                      target_params=t)[0])(target)
    assert all(float(jnp.abs(x).max()) == 0.0 for x in jax.tree_util.tree_leaves(g_target))
    with pytest.raises(ValueError, match="target_params"):
        losses.target_terms(params, batch, skill, ema)


def test_ema_target_reads_the_target_params_not_e(params, batch):
    """With EMA params different from E, the target is E_ema(s_{t+H}), E(s_t) stays online."""
    ema = tiny_config(model=dict(target_encoder="ema"))
    skill = losses.encode_skill(params, batch, jax.random.PRNGKey(0), ema)
    other = losses.state_encoder_params(jax.tree_util.tree_map(lambda x: x * 0.5, params))
    _, m = losses.target_terms(params, batch, skill, ema, target_params=other)
    h_t = apply(ema, params, "state_encoder", batch.key_states[:, 0])
    h_T = np.asarray(apply(ema, other, "state_encoder", batch.target_state), np.float64)
    pred = np.asarray(apply(ema, params, "target_predictor", h_t, skill.z), np.float64)
    assert float(m["target_prediction"]) == pytest.approx(
        np.mean(np.sum(np.square(pred - h_T), -1)), rel=1e-5)


# ---------------------------------------------------------------- issue #14 switches
def _np_nce(L, E=None, M=None):
    """The binary NCE of a row-wise logit matrix in float64, one row at a time."""
    sig = lambda x: 1 / (1 + np.exp(-x))
    b = L.shape[0]
    rows = []
    for i in range(b):
        neg = [np.log(1 - sig(L[i, j])) for j in range(b) if j != i]
        if E is not None:
            neg += [np.log(1 - sig(E[i, m])) for m in range(E.shape[1]) if M[i, m] == 1]
        rows.append(-np.log(sig(L[i, i])) - np.mean(neg))
    return np.mean(rows)


@pytest.mark.parametrize("similarity,tau,m", [("dot", 1.0, 4), ("dot", 2.5, 0),
                                              ("dot", 0.5, 6), ("cosine", 0.2, 4)])
def test_nce_with_temperature_and_episode_negatives_equals_numpy(dataset, params, similarity, tau, m):
    cfg = tiny_config(loss=dict(similarity=similarity, nce_temperature=tau, episode_negatives=m, episode_negative_gap=40))
    lengths = initial_lengths(dataset, cfg)
    starts, count = start_table(valid_starts(dataset, lengths))
    batch = sample_batch(jax.random.PRNGKey(4), dataset, lengths, starts, count, cfg)
    skill = losses.encode_skill(params, batch, jax.random.PRNGKey(0), cfg)
    phi = np.asarray(apply(cfg, params, "skill_state_rep", batch.key_states[:, 0], skill.z), np.float64)
    psi = np.asarray(apply(cfg, params, "state_rep", batch.positive_state), np.float64)
    unit = (lambda x: x / np.linalg.norm(x, axis=-1, keepdims=True)) if similarity == "cosine" \
        else (lambda x: x)
    L = unit(phi) @ unit(psi).T / tau
    E = M = None
    if m:
        psi_neg = np.asarray(apply(cfg, params, "state_rep", batch.negative_states), np.float64)
        E = np.einsum("br,bmr->bm", unit(phi), unit(psi_neg)) / tau
        M = np.asarray(batch.negative_mask)
        assert 0 < M.sum() < M.size                      # some masked, some not
    _, metrics = losses.contrastive_terms(params, batch, skill, cfg)
    assert float(metrics["nce"]) == pytest.approx(_np_nce(L, E, M), rel=1e-5)
    np.testing.assert_allclose(np.asarray(losses.contrastive_logits(params, batch, skill, cfg)),
                               L, rtol=1e-4, atol=1e-5)


def test_masked_episode_negatives_do_not_count(params, batch):
    logits = jax.random.normal(jax.random.PRNGKey(1), (6, 6))
    extra = jax.random.normal(jax.random.PRNGKey(2), (6, 3))
    mask = jnp.array([[1, 0, 1]] * 6, jnp.float32)
    got = losses.nce_binary_loss(logits, extra, mask)
    junk = losses.nce_binary_loss(logits, extra.at[:, 1].set(40.0), mask)
    assert float(got) == pytest.approx(float(junk), rel=1e-6)
    none = losses.nce_binary_loss(logits, extra, jnp.zeros_like(mask))
    assert float(none) == pytest.approx(float(losses.nce_binary_loss(logits)), rel=1e-6)


def _todays_contrastive(params, batch, skill, cfg):
    """The contrastive term as it was before issue #14 (in-batch negatives, plain dot)."""
    phi = apply(cfg, params, "skill_state_rep", batch.key_states[:, 0], skill.z)
    logits = phi @ apply(cfg, params, "state_rep", batch.positive_state).T
    b = logits.shape[0]
    eye = jnp.eye(b, dtype=bool)
    positive = -jax.nn.log_sigmoid(jnp.diagonal(logits))
    negative = -jnp.sum(jnp.where(eye, 0.0, jax.nn.log_sigmoid(-logits)), -1) / (b - 1)
    return cfg.loss.lambda_cl * jnp.mean(positive + negative)


def test_switches_off_are_bit_equal_to_todays_loss(params, batch, cfg):
    assert (cfg.loss.episode_negatives, cfg.loss.nce_temperature, cfg.loss.similarity) == (0, 1.0, "dot")
    rng = jax.random.PRNGKey(0)

    today = lambda p: _todays_contrastive(p, batch, losses.encode_skill(p, batch, rng, cfg), cfg)
    now = lambda p: losses.contrastive_loss(p, batch, rng, cfg)[0]
    # separate programs, so XLA cannot merge the two computations into one
    new, old = jax.jit(now)(params), jax.jit(today)(params)
    assert np.asarray(new).tobytes() == np.asarray(old).tobytes()
    g_new, g_old = jax.jit(jax.grad(now))(params), jax.jit(jax.grad(today))(params)
    for a, b in zip(jax.tree_util.tree_leaves(g_new), jax.tree_util.tree_leaves(g_old)):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
