"""Shared tiny fixtures: small networks and datasets so the CPU suite stays fast."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MPLBACKEND", "Agg")

from dcsl_jax.xla_flags import cpu_workaround, library_has_flag, xla_libraries  # noqa: E402

cpu_workaround()  # before jax starts: MJX Meta-World on XLA:CPU (dcsl_jax/xla_flags.py)

# The suite only (not the package): LLVM at -O1 instead of XLA:CPU's default -O2. Most of
# the suite's time is compiling; measured 2026-12-17 on the 2-core CPU, one test each:
# a compile-bound downstream sweep 115 -> 83 s, a run-bound 2000-step extraction 60 -> 55 s
# (-O0 compiles faster still, 74 s, but runs the extraction at 101 s). Added only where
# jaxlib registers the flag (an unknown XLA flag aborts); DCSL_TEST_XLA_OPT=2 keeps -O2.
_OPT, _LIBS = "xla_backend_optimization_level", xla_libraries()
if (_OPT not in os.environ.get("XLA_FLAGS", "") and os.environ.get("DCSL_TEST_XLA_OPT") != "2"
        and _LIBS and all(library_has_flag(p, _OPT) for p in _LIBS)):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --{_OPT}=1".strip()

# One persistent XLA cache for the test run: the downstream tests build several identical
# programs from fresh closures (each run, its resume, its references); the cache turns the
# repeats into loads. A fresh folder per run, so no test depends on an earlier run; under
# pytest-xdist (`make test` runs 2 workers) the workers share it (the run's uid names it),
# so a program both compile is compiled once. A size bound makes jax lock the folder
# (filelock) around every read and write, which is what makes sharing it safe -- every
# process that writes there needs it (an entry written without the bound lacks the access
# time file the others' eviction scan reads, and their writes fail), so the settings are
# also in os.environ for the subprocesses the tests start (CACHE_ENV for a clean env).
import tempfile  # noqa: E402

_RUN = os.environ.get("PYTEST_XDIST_TESTRUNUID")
_CACHE = (os.path.join(tempfile.gettempdir(), f"dcsl_xla_cache_{_RUN}") if _RUN
          else tempfile.mkdtemp(prefix="dcsl_xla_cache_"))
os.makedirs(_CACHE, exist_ok=True)
CACHE_ENV = {"JAX_COMPILATION_CACHE_DIR": _CACHE,
             "JAX_COMPILATION_CACHE_MAX_SIZE": str(16 << 30),
             "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "1"}
os.environ.update(CACHE_ENV)

import jax  # noqa: E402  (already imported by the dcsl_jax package: set this process too)
import numpy as np  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_compilation_cache_max_size", int(CACHE_ENV["JAX_COMPILATION_CACHE_MAX_SIZE"]))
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
