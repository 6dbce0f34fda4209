"""The suite's XLA settings, applied by conftest.py before any test runs: MJX's CPU
workaround, LLVM -O1, and one persistent compilation cache shared by the xdist workers."""
import os
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MPLBACKEND", "Agg")

from dcsl_jax.xla_flags import cpu_workaround, library_has_flag, xla_libraries  # noqa: E402

cpu_workaround()  # before jax starts: MJX Meta-World on XLA:CPU (dcsl_jax/xla_flags.py)

# The suite only (not the package): LLVM at -O1 instead of XLA:CPU's default -O2. Most of
# the suite's time is compiling (docs/ARCHITECTURE.md, "The test suite", has the
# measurements, and why not -O0). Added only where jaxlib registers the flag (an unknown
# XLA flag aborts); DCSL_TEST_XLA_OPT=<level> picks another level, 2 leaves XLA's default.
_OPT, _LIBS = "xla_backend_optimization_level", xla_libraries()
_LEVEL = os.environ.get("DCSL_TEST_XLA_OPT", "1")
if _LEVEL not in ("0", "1", "2", "3"):
    raise ValueError(f"DCSL_TEST_XLA_OPT={_LEVEL!r}: an LLVM level 0-3")
if (_OPT not in os.environ.get("XLA_FLAGS", "") and _LEVEL != "2"
        and _LIBS and all(library_has_flag(p, _OPT) for p in _LIBS)):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --{_OPT}={_LEVEL}".strip()

# One persistent XLA cache for the test run: the downstream tests build several identical
# programs from fresh closures (each run, its resume, its references); the cache turns the
# repeats into loads. A fresh folder per run, so no test depends on an earlier run; under
# pytest-xdist the workers share it (the run's uid names it), so a program both compile is
# compiled once. A size bound makes jax lock the folder (filelock) around every read and
# write, which is what makes sharing it safe -- every process that writes there needs it
# (an entry written without the bound lacks the access time file the others' eviction scan
# reads, and their writes fail), so the settings are also in os.environ for the
# subprocesses the tests start (CACHE_ENV for a clean env).
_RUN = os.environ.get("PYTEST_XDIST_TESTRUNUID")
CACHE_DIR = (os.path.join(tempfile.gettempdir(), f"dcsl_xla_cache_{_RUN}") if _RUN
             else tempfile.mkdtemp(prefix="dcsl_xla_cache_"))
os.makedirs(CACHE_DIR, exist_ok=True)
CACHE_ENV = {"JAX_COMPILATION_CACHE_DIR": CACHE_DIR,
             "JAX_COMPILATION_CACHE_MAX_SIZE": str(16 << 30),
             "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "1"}
os.environ.update(CACHE_ENV)

import jax  # noqa: E402  (already imported by the dcsl_jax package: set this process too)

jax.config.update("jax_compilation_cache_dir", CACHE_DIR)
jax.config.update("jax_compilation_cache_max_size", int(CACHE_ENV["JAX_COMPILATION_CACHE_MAX_SIZE"]))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
