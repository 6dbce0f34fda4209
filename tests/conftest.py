"""Shared tiny fixtures: small networks and datasets so the CPU suite stays fast."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MPLBACKEND", "Agg")

from dcsl_jax.xla_flags import cpu_workaround  # noqa: E402

cpu_workaround()  # before jax starts: MJX Meta-World on XLA:CPU (dcsl_jax/xla_flags.py)

import jax
import numpy as np
import pytest

# One persistent XLA cache for the session: the downstream tests build several identical
# programs from fresh closures (each run, its resume, its references); the cache turns the
# repeats into loads. A fresh folder per session, so no test depends on an earlier run.
import tempfile  # noqa: E402

jax.config.update("jax_compilation_cache_dir", tempfile.mkdtemp(prefix="dcsl_xla_cache_"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

from dcsl_jax.config import get_config
from dcsl_jax.data.dataset import from_arrays

TINY = dict(hidden=32, rep_hidden=16, state_latent=16, batch_size=16, init_length=6,
            delta_min=4, delta_max=12, skill_dim=3, scan_steps=5, relabel_every=10,
            checkpoint_every=10, steps=20, relabel_chunk=64)


def tiny_config(**overrides):
    return get_config("pointmaze-medium", **{**TINY, **overrides})


def random_arrays(seed=0, n=300, obs_dim=4, action_dim=2, episode_lengths=None):
    """Random walk observations in episodes of the given lengths (default 60, 90, 150)."""
    rng = np.random.default_rng(seed)
    episode_lengths = episode_lengths or [60, 90, n - 150]
    timeouts = np.zeros(sum(episode_lengths), bool)
    timeouts[np.cumsum(episode_lengths) - 1] = True
    obs = np.cumsum(rng.normal(scale=0.1, size=(len(timeouts), obs_dim)), 0).astype(np.float32)
    actions = rng.uniform(-1, 1, (len(timeouts), action_dim)).astype(np.float32)
    return dict(observations=obs, actions=actions, timeouts=timeouts,
                rewards=np.zeros(len(timeouts), np.float32))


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
    from dcsl_jax.model import init_params
    return init_params(jax.random.PRNGKey(1), cfg)
