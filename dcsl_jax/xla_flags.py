"""An XLA:CPU setting applied by the project's entry points before jax starts.

`cpu_workaround()` turns XLA:CPU's fusion emitters off (`FLAG`): they compile MJX's
kinematics of Meta-World's Sawyer arm into code hundreds of times slower than the older
emitters. XLA reads `XLA_FLAGS` once, when jax's backends start, and aborts the process on
a flag it does not know, so the flag is added only where the CPU backend runs and every
XLA library that will read `XLA_FLAGS` registers it; anything not found means no flag.
Switch: `DCSL_XLA_CPU_FUSION_EMITTERS=1` keeps XLA's default. The measurements and the
evidence behind each check: docs/xla_cpu.md.
"""
from __future__ import annotations

import importlib.util
import mmap
import os
import sys
import warnings
from importlib import metadata
from pathlib import Path
from typing import Iterable, Mapping, MutableMapping

FLAG_NAME = "xla_cpu_use_fusion_emitters"
FLAG = f"--{FLAG_NAME}=false"
_LIBRARY_SUFFIXES = (".so", ".dylib", ".pyd", ".dll")


def cpu_workaround(environ: MutableMapping[str, str] | None = None, *,
                   libraries: Iterable[str | os.PathLike] | None = None,
                   accelerator: bool | None = None) -> bool:
    """Append ``FLAG`` to ``XLA_FLAGS`` in ``environ`` (default ``os.environ``); it must run
    before the first jax computation (`python -m dcsl_jax` and the test suite call it first
    thing).

    Returns whether it was added: not when opted out (``DCSL_XLA_CPU_FUSION_EMITTERS=1``),
    when ``XLA_FLAGS`` already mentions the flag, when the CPU backend is not the one that runs
    (``cpu_backend_runs``), or when any of ``libraries`` (default ``xla_libraries()``) lacks the
    flag or there are none: the cost of a wrong "no" is a slow MJX Meta-World on the CPU,
    of a wrong "yes" an abort (a fatal log, which Python cannot catch). An ``XLA_FLAGS``
    that already names the flag is left as it is. ``libraries`` and ``accelerator``
    (default ``accelerator_installed()``) are for tests."""
    env = os.environ if environ is None else environ
    if env.get("DCSL_XLA_CPU_FUSION_EMITTERS") == "1" or FLAG_NAME in env.get("XLA_FLAGS", ""):
        return False
    if not cpu_backend_runs(env, accelerator):
        return False
    libs = list(xla_libraries() if libraries is None else libraries)
    if not libs or not all(library_has_flag(p) for p in libs):
        return False
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {FLAG}".strip()
    if environ is None and _backend_started():
        warnings.warn(f"jax's backend already started: {FLAG} has no effect in this process; "
                      "call dcsl_jax.xla_flags.cpu_workaround() before the first jax computation")
    return True


def cpu_backend_runs(environ: Mapping[str, str], accelerator: bool | None = None) -> bool:
    """Whether jax will run on its CPU backend: ``JAX_PLATFORMS`` lists only ``cpu``, or it is
    unset/empty and no accelerator is installed (``accelerator``, default
    ``accelerator_installed()``). On a GPU the flag would do nothing (it touches only CPU
    code generation)."""
    named = environ.get("JAX_PLATFORMS", "").split(",")
    platforms = [p.strip().lower() for p in named if p.strip()]
    if platforms:
        return all(p == "cpu" for p in platforms)
    return not (accelerator_installed() if accelerator is None else accelerator)


def accelerator_installed() -> bool:
    """Whether a GPU/TPU backend for jax is installed, judged from package metadata only (jax
    is not imported): a ``jax_plugins`` entry point or module (jax-cuda*-plugin, rocm, ...),
    libtpu, or a jaxlib whose version names cuda/rocm (old bundled builds)."""
    if list(metadata.entry_points(group="jax_plugins")) or _plugin_libraries():
        return True
    for dist in metadata.distributions():
        name = (dist.metadata["Name"] or "").lower().replace("_", "-")
        if name.startswith(("jax-cuda", "jax-rocm", "libtpu")):
            return True
        if name == "jaxlib" and any(k in (dist.version or "") for k in ("cuda", "rocm")):
            return True
    return False


def xla_libraries() -> list[Path]:
    """The XLA shared libraries that would read ``XLA_FLAGS`` in this process: jaxlib's own
    (``libjax_common.*``, older ``xla_extension.*``) and the PJRT plugins' under the
    ``jax_plugins`` namespace package (jax loads every installed plugin at start, even with
    ``JAX_PLATFORMS=cpu``); [] without jaxlib or when jaxlib's library is not where
    expected (then the flag is not added)."""
    spec = importlib.util.find_spec("jaxlib")
    if spec is None or spec.origin is None:
        return []
    root = Path(spec.origin).parent
    own = [p for pattern in ("libjax_common*", "xla_extension*") for p in root.glob(pattern)
           if p.suffix in _LIBRARY_SUFFIXES]
    return own + _plugin_libraries() if own else []


def library_has_flag(path: str | os.PathLike, name: str = FLAG_NAME) -> bool:
    """Whether the library at ``path`` registers the flag ``name`` (default ``FLAG_NAME``).

    A registered flag's name is a NUL-terminated C string in the library, so its bytes are
    searched for NUL + name + NUL; the bare name is not enough, because ``DebugOptions``'
    proto descriptor keeps removed fields' names too (length-prefixed, not NUL-terminated;
    docs/xla_cpu.md). Unreadable or empty files count as 'no'."""
    needle = b"\0" + name.encode() + b"\0"
    try:
        with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
            return data.find(needle) >= 0
    except (OSError, ValueError):  # ValueError: mmap of an empty file
        return False


def _plugin_libraries() -> list[Path]:
    try:
        spec = importlib.util.find_spec("jax_plugins")
    except (ImportError, ValueError):
        return []
    dirs = list(spec.submodule_search_locations or []) if spec is not None else []
    return sorted(p for d in dirs for p in Path(d).glob("*/*") if p.suffix in _LIBRARY_SUFFIXES)


def _backend_started() -> bool:
    """Whether jax has created its backends (XLA_FLAGS is read then); private jax state,
    so any failure to look counts as 'not started'."""
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge
        return bool(getattr(xla_bridge, "_backends", {}))
    except Exception:  # noqa: BLE001 -- best effort only
        return False
