"""Speed switches, options of the one model definition: fused_lstm, fused_heads and
flat_params are the same math as the default (every method's output and gradient, losses,
metrics, a train chunk's parameters, to float tolerance); matmul_dtype="bfloat16" is opt-in
and only close; kernel counts are sane."""
import dataclasses
import functools
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcsl_jax.extraction.dcsl import losses
from dcsl_jax.data.dataset import initial_lengths, sample_batch, start_table, valid_starts
from dcsl_jax.extraction.dcsl.train import init_train_state, train_chunk
from tests.extraction import model_fixture as fx
from tests.helpers import tiny_config

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
from hlo import kernel_counts  # noqa: E402

SAME_MATH = [{"model.fused_lstm": True}, {"model.fused_heads": True},
             {"model.fused_lstm": True, "model.fused_heads": True}]
tree_leaves = jax.tree_util.tree_leaves


def _close(a, b, rtol=1e-5, atol=1e-6):
    for x, y in zip(tree_leaves(a), tree_leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol)


@pytest.fixture(scope="module")
def batch(dataset, cfg):
    lengths = initial_lengths(dataset, cfg)
    starts, count = start_table(valid_starts(dataset, lengths))
    return sample_batch(jax.random.PRNGKey(3), dataset, lengths, starts, count, cfg)


@pytest.mark.parametrize("name", list(fx.CONFIGS))
def test_same_math_switches_equal_the_default_method_by_method(name):
    """Every method's output and gradient (model_fixture's calls) with each switch, for each
    skill / state encoder (fused_lstm reaches both LSTMs: q's and E's)."""
    base, params = fx.fixture_config(name), fx.init(name)
    inputs = fx.fixture_inputs(base)
    want = fx.outputs_and_grads(base, params, inputs)
    for switches in SAME_MATH:
        _close(want, fx.outputs_and_grads(base.replace(switches), params,
                                          inputs))


@functools.partial(jax.jit, static_argnames="cfg")
def _loss_and_grads(params, batch, cfg):
    return jax.value_and_grad(losses.total_loss, has_aux=True)(
        params, batch, jax.random.PRNGKey(4), cfg)


@pytest.mark.parametrize("switches", SAME_MATH)
def test_losses_metrics_and_gradients_equal_the_default(params, batch, cfg, switches):
    (want_loss, want_metrics), want_grads = _loss_and_grads(params, batch, cfg)
    (got_loss, got_metrics), got_grads = _loss_and_grads(
        params, batch, cfg.replace(switches))
    np.testing.assert_allclose(got_loss, want_loss, rtol=1e-6)
    assert set(got_metrics) == set(want_metrics)
    _close(want_metrics, {k: got_metrics[k] for k in want_metrics})
    _close(want_grads, got_grads, rtol=1e-4, atol=1e-6)    # the same parameter tree


READINGS = {"model.target_encoder": "ema", "model.target_ema_every": 1,
            "loss.target_reduction": "mean", "data.obs_norm": True, "loss.bc_loss": "mse"}


@pytest.mark.parametrize("readings", [{}, READINGS], ids=["default", "ema-norm-mse"])
def test_a_train_chunk_with_every_same_math_switch_gives_the_same_params(dataset, cfg,
                                                                         readings):
    """fused_lstm + fused_heads + flat_params (the chunk carries one flat vector): the same
    params, Adam state, EMA target and metrics -- also with the readings switches on (the
    EMA blends the unravelled params); and the fused program has fewer matmuls."""
    cfg = cfg.replace(readings)
    fast = cfg.replace(model=dict(fused_lstm=True, fused_heads=True), train=dict(flat_params=True))
    state = init_train_state(jax.random.PRNGKey(0), cfg, dataset)
    n = jnp.int32(cfg.chunk_steps)
    out, counts = [], []
    for c in (cfg, fast):
        compiled = train_chunk.lower(state, dataset, c, n).compile()
        out.append(compiled(state, dataset, n))
        counts.append(kernel_counts(compiled.as_text()))
    (want, want_m), (got, got_m) = out
    assert jax.tree_util.tree_structure(got) == jax.tree_util.tree_structure(want)
    _close(want.params, got.params, rtol=1e-4, atol=1e-5)
    _close(want.opt_state, got.opt_state, rtol=1e-4, atol=1e-6)
    _close(want.target_params, got.target_params, rtol=1e-4, atol=1e-5)
    _close(want_m, got_m, rtol=1e-4, atol=1e-5)
    assert int(got.step) == cfg.chunk_steps
    assert counts[1]["matmuls"] < counts[0]["matmuls"]
    assert counts[1]["kernels_per_step"] < counts[0]["kernels_per_step"]


def test_bfloat16_matmuls_run_and_stay_close(params, batch, cfg):
    (want, _), g_want = _loss_and_grads(params, batch, cfg)
    (got, metrics), g_got = _loss_and_grads(
        params, batch, cfg.replace(train=dict(matmul_dtype="bfloat16")))
    assert got.dtype == jnp.float32 and got != want           # it does change the numbers
    np.testing.assert_allclose(got, want, rtol=2e-2)
    assert all(np.isfinite(float(v)) for v in metrics.values())
    a = np.concatenate([np.ravel(x) for x in tree_leaves(g_want)])
    b = np.concatenate([np.ravel(x) for x in tree_leaves(g_got)])
    assert np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)) > 0.99


def test_kernel_counts_of_a_known_program():
    def f(x, w):
        def body(c, _):
            return jnp.tanh(c @ w) @ w + 1.0, None
        return jax.lax.scan(body, x, None, length=7)[0]
    x, w = jnp.ones((4, 8)), jnp.ones((8, 8)) * 0.1
    counts = kernel_counts(jax.jit(f).lower(x, w).compile().as_text())
    assert counts["while_loops"] == 1 and counts["conditionals"] == 0
    assert counts["matmuls"] == 2
    assert 2 <= counts["kernels_per_step"] < 20
    assert counts["kernels_per_call"] >= 7 * counts["kernels_per_step"]
    assert counts["kernels"] >= counts["matmuls"] + 1


def test_config_checks_the_switches():
    with pytest.raises(ValueError, match="matmul_dtype"):
        tiny_config(train=dict(matmul_dtype="float16"))
    with pytest.raises(ValueError, match="flat_params"):
        tiny_config(train=dict(flat_params=True, flat_optimizer=False))
