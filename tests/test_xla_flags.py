"""The XLA:CPU workaround of the entry points (dcsl_jax/xla_flags.py)."""
import os
from importlib import metadata

import pytest

from dcsl_jax.xla_flags import (FLAG, FLAG_NAME, cpu_backend_runs, cpu_workaround,
                                library_has_flag, xla_libraries)


@pytest.fixture
def libs(tmp_path):
    """Fake XLA libraries: one registering the flag (a C string, as in jaxlib 0.10.2), one
    with the name only in a proto descriptor's reserved names (as in jaxlib 0.11.2)."""
    name = FLAG_NAME.encode()
    has = tmp_path / "libjax_common.so"
    has.write_bytes(b"\x7fELF...\0maximal_mesh[device_id=\0" + name + b"\0Dump LLVM IR.\0")
    lacks = tmp_path / "xla_cuda_plugin.so"
    lacks.write_bytes(b"\x7fELF...R\x1c" + b"xla_cpu_enable_mlir_lowering" + b"R\x1b" + name
                      + b"R\x19xla_cpu_use_thunk_runtime\0")
    return has, lacks


def test_adds_the_flag_once_and_keeps_other_flags(libs):
    has, _ = libs
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    assert cpu_workaround(env, libraries=[has], accelerator=False)
    assert env["XLA_FLAGS"] == f"--xla_force_host_platform_device_count=2 {FLAG}"
    assert not cpu_workaround(env, libraries=[has], accelerator=False)  # already there: unchanged
    assert env["XLA_FLAGS"].count(FLAG) == 1
    env = {}
    assert cpu_workaround(env, libraries=[has], accelerator=False) and env["XLA_FLAGS"] == FLAG


def test_the_flag_is_found_as_a_registered_name_only(libs, tmp_path):
    has, lacks = libs
    empty = tmp_path / "empty.so"
    empty.write_bytes(b"")
    assert library_has_flag(has)
    assert not library_has_flag(lacks)  # the name, but not as a flag: 0.11.2 would abort
    assert not library_has_flag(empty) and not library_has_flag(tmp_path / "missing.so")
    # another flag's name (the suite's LLVM -O1, tests/xla_cache.py): C strings only, too
    assert library_has_flag(has, "maximal_mesh[device_id=")
    assert not library_has_flag(has, "xla_backend_optimization_level")
    assert not library_has_flag(lacks, "xla_cpu_enable_mlir_lowering")


def test_env_is_left_alone_where_the_flag_could_abort_or_does_nothing(libs):
    has, lacks = libs
    cases = [  # (env, libraries, accelerator installed)
        ({"DCSL_XLA_CPU_FUSION_EMITTERS": "1"}, [has], False),             # opted out
        ({"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"}, [has], False),  # user's own
        ({}, [lacks], False),                                              # jaxlib lacks it
        ({}, [has, lacks], False),                                         # a plugin lacks it
        ({}, [], False),                                                   # no jaxlib found
        ({}, [has], True),                                                 # a GPU plugin runs
        ({"JAX_PLATFORMS": "cuda"}, [has], False),                         # GPU asked for
        ({"JAX_PLATFORMS": "cuda,cpu"}, [has], False),
        ({"JAX_PLATFORMS": "cpu"}, [has, lacks], True),                    # cpu, plugin lacks it
    ]
    for env, libraries, accelerator in cases:
        before = dict(env)
        assert not cpu_workaround(env, libraries=libraries, accelerator=accelerator), env
        assert env == before


def test_jax_platforms_cpu_overrides_an_installed_accelerator(libs):
    has, _ = libs
    assert cpu_backend_runs({"JAX_PLATFORMS": "cpu"}, accelerator=True)
    assert cpu_backend_runs({"JAX_PLATFORMS": ""}, accelerator=False)
    assert not cpu_backend_runs({"JAX_PLATFORMS": ""}, accelerator=True)
    env = {"JAX_PLATFORMS": "cpu"}
    assert cpu_workaround(env, libraries=[has], accelerator=True) and env["XLA_FLAGS"] == FLAG


@pytest.mark.skipif(not metadata.version("jaxlib").startswith("0.10."),
                    reason="checked for the dev machine's jaxlib 0.10.2 only")
def test_the_installed_jaxlib_0_10_registers_the_flag():
    libraries = xla_libraries()
    assert libraries and all(library_has_flag(p) for p in libraries)


def test_the_suite_runs_with_the_flag_where_xla_has_it():
    # conftest applies it before jax starts; the MJX Meta-World tests rely on its speed
    if os.environ.get("DCSL_XLA_CPU_FUSION_EMITTERS") == "1":
        pytest.skip("opted out")
    libraries = xla_libraries()
    if not (cpu_backend_runs(os.environ) and libraries and all(map(library_has_flag, libraries))):
        pytest.skip("the installed XLA has no such flag (or the CPU backend does not run)")
    assert FLAG_NAME in os.environ.get("XLA_FLAGS", "")


def test_a_started_backend_is_detected():
    # the late-call warning depends on reading jax's private backend table correctly
    import jax.numpy as jnp

    from dcsl_jax.xla_flags import _backend_started
    (jnp.ones(2) + 1).block_until_ready()
    assert _backend_started()
