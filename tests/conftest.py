"""Session fixtures: a tiny config, a random-walk dataset and parameters; the `optimized`
mark; the files' order for the xdist workers; the run's XLA cache removed at its end."""
from tests import xla_cache  # noqa: F401  (first: XLA settings before any compile)

import contextlib  # noqa: E402
import os  # noqa: E402
import shutil  # noqa: E402
import uuid  # noqa: E402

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


# The files whose tests take the longest, longest first (from the slowest tests of full
# 2-worker runs; docs/ARCHITECTURE.md, "The test suite"). `make test` hands whole
# files to its 2 workers (--dist loadfile) in collection order (--no-loadscope-reorder;
# xdist's own order, most tests first, sent these few-test files last, so one worker ran
# them alone at the end while the other idled). Longest first, the short files fill in.
LONGEST_FIRST = (
    "tests/agents/test_downstream_learning.py",
    "tests/paper/test_row.py",
    "tests/agents/test_downstream.py",
    "tests/agents/test_cem_agent.py",
    "tests/paper/test_baselines.py",
    "tests/paper/test_baselines_readme.py",
    "tests/extraction/test_sweep.py",
    "tests/test_sharding.py",
    "tests/agents/test_host_envs.py",
    "tests/envs/test_metaworld.py",
    "tests/envs/test_mjx_fixes.py",
    "tests/envs/test_antmaze.py",
    "tests/extraction/test_extract.py",
    "tests/paper/test_task_scripts.py",
    "tests/extraction/test_variants.py",
    "tests/extraction/test_baseline_training.py",
    "tests/test_checkpoint_portable.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {path: i for i, path in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0], len(rank)))  # stable


def _compiled_as_marked(item):
    """The item's setup (its fixtures built there included) and call compile at the
    suite's LLVM level when it is marked `optimized`, else quick (tests/xla_cache.py)."""
    if item.get_closest_marker("optimized"):
        return xla_cache.optimized()
    return contextlib.nullcontext()


@pytest.hookimpl(wrapper=True)
def pytest_runtest_setup(item):
    with _compiled_as_marked(item):
        return (yield)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item):
    with _compiled_as_marked(item):
        return (yield)


def _controller() -> bool:
    return "PYTEST_XDIST_WORKER" not in os.environ


def pytest_configure(config):
    """The xdist controller names the run (its workers' XLA cache folder is named by it,
    tests/xla_cache.py), so that it knows the folder it removes at the end."""
    if _controller() and getattr(config.option, "testrunuid", "unset") is None:
        config.option.testrunuid = uuid.uuid4().hex


def pytest_sessionfinish(session):
    """The run's XLA cache (GBs over a suite, a fresh folder per run) goes with the run:
    the controller removes its workers' folder once they are done, a run without xdist
    its own."""
    if not _controller():
        return
    shutil.rmtree(xla_cache.CACHE_DIR, ignore_errors=True)
    uid = getattr(session.config.option, "testrunuid", None)
    if uid:
        shutil.rmtree(xla_cache.run_cache_dir(uid), ignore_errors=True)
