"""The skill model against the values saved from the Flax modules that first defined it
(tests/extraction/model_fixture.py): for each skill / state encoder, the same parameter
tree from the same key (names, shapes, values), the same output of every method and the
same gradient."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcsl_jax.extraction.dcsl.model import apply, init_params
from tests.extraction import model_fixture as fx
from tests.helpers import leaves_equal

# The fixture's float32 values are reproduced bit for bit on the machine that wrote them;
# another CPU or jax version may round a matmul or the orthogonal init's QR in the last
# bits, hence a few float32 ulps rather than equality.
RTOL, ATOL = 2e-6, 1e-7


@pytest.fixture(scope="module")
def saved():
    return fx.saved()


@pytest.mark.optimized   # -O0 moves a saved value by 1.5e-7
@pytest.mark.parametrize("name", list(fx.CONFIGS))
def test_model_equals_the_saved_flax_values(saved, name):
    """Same parameter tree and init values, same outputs and gradients; the outputs are
    computed from the saved parameters, so they test the forward pass alone."""
    want = {k: v for k, v in saved.items() if k.startswith(name + "/")}
    params = fx.init(name)
    saved_params = jax.tree_util.tree_map_with_path(
        lambda path, _: jnp.asarray(want[f"{name}/params" + jax.tree_util.keystr(path)]),
        params)
    got = fx.entries(name, params, at=saved_params)
    assert set(got) == set(want)
    for key in sorted(want):
        assert got[key].shape == want[key].shape and got[key].dtype == want[key].dtype, key
        np.testing.assert_allclose(got[key], want[key], rtol=RTOL, atol=ATOL, err_msg=key)


@pytest.mark.optimized   # quick compiles: the batched and the lone draws differ in bits
def test_a_vmapped_init_is_each_keys_init():
    """A seed sweep's init (vmap over keys) draws exactly what each key draws alone."""
    cfg = fx.fixture_config("dcsl")
    keys = jax.random.split(jax.random.PRNGKey(5), 3)
    swept = jax.jit(jax.vmap(lambda k: init_params(k, cfg)))(keys)
    for i, key in enumerate(keys):
        assert leaves_equal(jax.tree_util.tree_map(lambda x: x[i], swept),
                            init_params(key, cfg))


def test_an_unknown_method_is_refused(cfg):
    with pytest.raises(ValueError, match="unknown model method 'decoder'"):
        apply(cfg, {"params": {}}, "decoder", jnp.zeros((1, cfg.obs_dim)))
