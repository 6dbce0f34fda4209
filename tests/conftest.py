"""Session fixtures: a tiny config, a random-walk dataset and parameters."""
from tests import xla_cache  # noqa: F401  (first: XLA settings before any compile)

import jax  # noqa: E402
import pytest  # noqa: E402

from dcsl_jax.data.dataset import from_arrays  # noqa: E402
from tests.helpers import random_arrays, tiny_config  # noqa: E402


@pytest.fixture(scope="session")
def cfg():
    return tiny_config()


@pytest.fixture(scope="session")
def arrays():
    return random_arrays()


@pytest.fixture(scope="session")
def dataset(arrays):
    return from_arrays(arrays)


@pytest.fixture(scope="session")
def params(cfg):
    from dcsl_jax.extraction.dcsl.model import init_params
    return init_params(jax.random.PRNGKey(1), cfg)
