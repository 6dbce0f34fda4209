"""The suite's XLA settings, applied by conftest.py before any test runs: MJX's CPU
workaround, quick compiles (jax_disable_most_optimizations) but for the tests marked
`optimized` (LLVM -O1), and one persistent compilation cache shared by the xdist workers."""
import contextlib
import os
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MPLBACKEND", "Agg")

from dcsl_jax.xla_flags import cpu_workaround, library_has_flag, xla_libraries  # noqa: E402

cpu_workaround()  # before jax starts: MJX Meta-World on XLA:CPU (dcsl_jax/xla_flags.py)

# The suite only (not the package): LLVM at -O1 instead of XLA:CPU's default -O2, for the
# tests marked `optimized` and the subprocesses (the rest compile quicker still, below).
# Most of the suite's time is compiling (docs/ARCHITECTURE.md, "The test suite", has the
# measurements). Added only where jaxlib registers the flag (an unknown XLA flag aborts);
# DCSL_TEST_XLA_OPT=<level> picks another level, 2 leaves XLA's default.
_OPT, _LIBS = "xla_backend_optimization_level", xla_libraries()
_LEVEL = os.environ.get("DCSL_TEST_XLA_OPT", "1")
if _LEVEL not in ("0", "1", "2", "3"):
    raise ValueError(f"DCSL_TEST_XLA_OPT={_LEVEL!r}: an LLVM level 0-3")
_LEVEL_FLAG = ""
if (_OPT not in os.environ.get("XLA_FLAGS", "") and _LEVEL != "2"
        and _LIBS and all(library_has_flag(p, _OPT) for p in _LIBS)):
    _LEVEL_FLAG = f"--{_OPT}={_LEVEL}"
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_LEVEL_FLAG}".strip()

# One persistent XLA cache for the test run: the downstream tests build several identical
# programs from fresh closures (each run, its resume, its references); the cache turns the
# repeats into loads. A fresh folder per run, so no test depends on an earlier run; under
# pytest-xdist the workers share it (the run's uid names it), so a program both compile is
# compiled once. A size bound makes jax lock the folder (filelock) around every read and
# write, which is what makes sharing it safe -- every process that writes there needs it
# (an entry written without the bound lacks the access time file the others' eviction scan
# reads, and their writes fail), so the settings are also in os.environ for the
# subprocesses the tests start (CACHE_ENV for a clean env), and so are quick compiles
# (below): a subprocess compiles as the tests around it do.
QUICK = os.environ.get("DCSL_TEST_XLA_QUICK", "1") != "0"   # quick compiles (below)
_RUN = os.environ.get("PYTEST_XDIST_TESTRUNUID")


def run_cache_dir(run_uid: str) -> str:
    """The XLA cache folder of the xdist run `run_uid`, which its workers share."""
    return os.path.join(tempfile.gettempdir(), f"dcsl_xla_cache_{run_uid}")


CACHE_DIR = run_cache_dir(_RUN) if _RUN else tempfile.mkdtemp(prefix="dcsl_xla_cache_")
os.makedirs(CACHE_DIR, exist_ok=True)
CACHE_ENV = {"JAX_COMPILATION_CACHE_DIR": CACHE_DIR,
             "JAX_COMPILATION_CACHE_MAX_SIZE": str(16 << 30),
             "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "1",
             "JAX_DISABLE_MOST_OPTIMIZATIONS": str(int(QUICK))}
os.environ.update(CACHE_ENV)
# For a subprocess started with a clean env (the CLI tests): the cache, the LLVM level and
# quick compiles (QUICK, below).
# jax's cache key holds the (sorted) XLA flags, so a subprocess at XLA's default level would
# compile everything again, slower, and load nothing this run compiled; the CLI adds the
# fusion-emitter flag itself (cpu_workaround), which makes its flags this process's.
SUBPROCESS_ENV = {**CACHE_ENV, **({"XLA_FLAGS": _LEVEL_FLAG} if _LEVEL_FLAG else {})}

import jax  # noqa: E402  (already imported by the dcsl_jax package: set this process too)

jax.config.update("jax_compilation_cache_dir", CACHE_DIR)
jax.config.update("jax_compilation_cache_max_size", int(CACHE_ENV["JAX_COMPILATION_CACHE_MAX_SIZE"]))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

# Quick compiles by default: jax_disable_most_optimizations (LLVM -O0 and none of its
# expensive passes; read at every compile, so it can change between tests). A compile-bound
# test takes ~3/4 of its -O1 time. Tests marked `optimized` (conftest.py) compile at the
# level above instead: the run-bound ones (a 2000-step extraction, the learning tests),
# and the CEM agent's, whose actor gradient turns NaN after two updates in XLA:CPU's -O0
# code of the fused program (finite at -O1 and -O2, and op by op at -O0).
# DCSL_TEST_XLA_QUICK=0 compiles every test at the level above.
jax.config.update("jax_disable_most_optimizations", QUICK)


@contextlib.contextmanager
def optimized():
    """Compile at the suite's LLVM level (above) inside, not quick: for a run-bound module
    fixture (a test is marked `optimized` instead). jax's in-memory caches do not key on the
    setting, so they are cleared on the way in and out: inside, the ops run eagerly and the
    module-level jitted functions that earlier tests compiled quick compile again, and
    after it, nothing compiled inside runs quick tests."""
    jax.clear_caches()
    jax.config.update("jax_disable_most_optimizations", False)
    try:
        yield
    finally:
        jax.config.update("jax_disable_most_optimizations", QUICK)
        jax.clear_caches()
