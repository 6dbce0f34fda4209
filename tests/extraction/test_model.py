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

# Tolerances from float32 rounding over the computation's depth, not from one machine:
# another CPU or jaxlib sums a dot product in another order (vector width, FMA) and takes
# other polynomial paths for tanh / sigmoid / exp, so each operation may differ by about
# one ulp, eps32 = 2^-23 = 1.19e-7, relative to the size of its operands; over a chain of
# D operations that adds up, at worst linearly, to D * eps32. The longest chain is a
# gradient through SPiRL's action LSTM: 10 steps of about 5 roundings (the gate's dot
# product, sigmoid / tanh, the cell and hidden updates), a head's 4 dense layers (dot,
# ELU), the sum of the outputs, then the backward pass along the same chain:
# D = 2 * (10 * 5 + 4 * 2) + a few ~ 120, RTOL = 120 * eps32 = 1.4e-5.
# The bound is relative to the terms a value sums, not to the value: a gradient entry can
# cancel to far below its terms (an AMD EPYC host differed from the fixture in single
# entries by 1.2e-7 to 2.7e-7, 4.6e-6 to 3.6e-5 of their value). So ATOL is the same bound
# on the array's scale, RTOL * max |saved| (>= 7.3e-7 for every nonzero array here); an
# array of exact zeros (a gradient no path reaches) must stay zero. A model change (another
# init, activation or layer) moves values by far more than 1e-5 of their array's scale.
EPS32 = float(np.finfo(np.float32).eps)
DEPTH = 120
RTOL = DEPTH * EPS32


def tolerances(want: np.ndarray) -> tuple[float, float]:
    """(rtol, atol) of one saved array: the depth bound, relative to each value and to
    the array's largest |value| (the size of the terms a value is a sum of)."""
    return RTOL, RTOL * float(np.max(np.abs(want), initial=0.0))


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
        rtol, atol = tolerances(want[key])
        np.testing.assert_allclose(got[key], want[key], rtol=rtol, atol=atol, err_msg=key)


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
        apply(cfg, {"params": {}}, "decoder", jnp.zeros((1, cfg.data.obs_dim)))
