"""An XLA:CPU setting applied by the project's entry points before jax starts.

XLA:CPU's fusion emitters (the default code generator for fused ops in jaxlib 0.10.2; not
checked whether 0.11 keeps them on by default) compile MJX's kinematics of the Sawyer arm
(Meta-World: 34 bodies, tree depth 13, ~14k scalar ops) into code that runs ~350x slower
than the older emitters. Measured on the 2-core dev CPU, jax 0.10.2, 2026-12-15:
`jit(mjx.kinematics)` 394 ms -> 1.1 ms per call; one MJX pick-place env step 0.110 -> 0.0071
s; `jit(vmap(step))` of 16 pick-place envs 20.3 -> 0.074 s per batched step; AntMaze is
unaffected (0.050 vs 0.048 s for 16 envs). Results agree to float32 rounding (max |obs diff|
1.2e-7 after 6 steps). This is why vmapped MJX Meta-World "crawled" on the CPU
(docs/envs_metaworld.md).

XLA reads `XLA_FLAGS` once, when jax's CPU backend starts, so this must run before the first
jax computation; `python -m dcsl_jax` and the test suite call it first thing. The flag exists
in jaxlib 0.10.2 and 0.11.2 (checked in the wheels); XLA aborts on unknown flags, so it is
not added for other versions. It touches only CPU code generation (GPU kernels are
unaffected). Switch: `DCSL_XLA_CPU_FUSION_EMITTERS=1` keeps XLA's default; an `XLA_FLAGS`
that already names the flag is left as it is.
"""
from __future__ import annotations

import os
import sys
import warnings
from importlib import metadata
from typing import MutableMapping

FLAG_NAME = "xla_cpu_use_fusion_emitters"
FLAG = f"--{FLAG_NAME}=false"
KNOWN_JAXLIB = ("0.10.", "0.11.")  # versions whose XLA has the flag (checked)


def cpu_workaround(environ: MutableMapping[str, str] | None = None,
                   jaxlib_version: str | None = None) -> bool:
    """Append ``FLAG`` to ``XLA_FLAGS`` in ``environ`` (default ``os.environ``).

    Returns whether it was added: not when opted out (``DCSL_XLA_CPU_FUSION_EMITTERS=1``),
    when ``XLA_FLAGS`` already mentions the flag, or when jaxlib is missing or a version
    not known to have it (XLA would abort on an unknown flag)."""
    env = os.environ if environ is None else environ
    if env.get("DCSL_XLA_CPU_FUSION_EMITTERS") == "1" or FLAG_NAME in env.get("XLA_FLAGS", ""):
        return False
    if jaxlib_version is None:
        try:
            jaxlib_version = metadata.version("jaxlib")
        except metadata.PackageNotFoundError:
            return False
    if not jaxlib_version.startswith(KNOWN_JAXLIB):
        return False
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {FLAG}".strip()
    if environ is None and _backend_started():
        warnings.warn(f"jax's backend already started: {FLAG} has no effect in this process; "
                      "call dcsl_jax.xla_flags.cpu_workaround() before the first jax computation")
    return True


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
