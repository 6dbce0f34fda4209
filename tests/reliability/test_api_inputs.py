"""The Python API checks its inputs: `relabel(params, dataset, lengths, cfg)` and
`train_step(state, dataset, cfg)` raise a ValueError naming the argument that does not fit
cfg, instead of a silently wrong result or a Flax shape error; the checks read static
shapes only, so both stay jittable and vmappable as the README shows."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcsl_jax.presets import get_config
from dcsl_jax.extraction.dcsl.relabel import relabel
from dcsl_jax.extraction.dcsl.train import init_train_state, train_step
from tests.helpers import tiny_config


@pytest.fixture(scope="module")
def state(dataset, cfg):
    return init_train_state(jax.random.PRNGKey(0), cfg, dataset)


def test_relabel_refuses_inputs_that_do_not_fit(state, dataset, cfg):
    cases = [
        ((state.params, dataset, state.lengths[:-8], cfg), r"^lengths has shape \(292,\), expected \(300,\)"),
        ((state.params, dataset, state.lengths.astype(jnp.float32), cfg), "^lengths has dtype float32"),
        ((state.params, dataset, state.lengths, tiny_config(model=dict(hidden=64))), r"^params\[.*has shape"),
        ((state.params, dataset, state.lengths, get_config("antmaze-large")),
         r"^dataset.observations has shape \(300, 4\); cfg \(antmaze-large"),
        ((state.params["params"], dataset, state.lengths, cfg), "^params are not the parameters"),
    ]
    for args, message in cases:
        with pytest.raises(ValueError, match=message):
            relabel(*args)


def test_train_step_refuses_a_config_of_another_preset(state, dataset, cfg):
    with pytest.raises(ValueError, match=r"^state.params\[.*has shape .*tiny|^state.params"):
        train_step(state, dataset, tiny_config(model=dict(hidden=64)))
    with pytest.raises(ValueError, match=r"^dataset.observations .*antmaze-large"):
        train_step(state, dataset, get_config("antmaze-large"))
    with pytest.raises(ValueError, match="^state has no target_params"):
        train_step(state, dataset, tiny_config(model=dict(target_encoder="ema")))
    with pytest.raises(ValueError, match=r"^state.lengths has shape"):
        train_step(state.replace(lengths=state.lengths[:10]), dataset, cfg)


def test_checked_relabel_still_vmaps_over_seeds(state, dataset, cfg, params):
    """The README's seed sweep of relabel (a jitted function under vmap)."""
    stacked = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), state.params, params)
    swept = jax.vmap(lambda p: relabel(p, dataset, state.lengths, cfg))(stacked)
    assert swept.shape == (2, dataset.size) and swept.dtype == jnp.int32
    np.testing.assert_array_equal(swept[1], relabel(params, dataset, state.lengths, cfg))
