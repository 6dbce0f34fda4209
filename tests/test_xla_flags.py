"""The XLA:CPU workaround of the entry points (dcsl_jax/xla_flags.py)."""
import os

from dcsl_jax.xla_flags import FLAG, cpu_workaround


def test_adds_the_flag_once_and_keeps_other_flags():
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    assert cpu_workaround(env, jaxlib_version="0.10.2")
    assert env["XLA_FLAGS"] == f"--xla_force_host_platform_device_count=2 {FLAG}"
    assert not cpu_workaround(env, jaxlib_version="0.10.2")  # already there: unchanged
    assert env["XLA_FLAGS"].count(FLAG) == 1
    env = {}
    assert cpu_workaround(env, jaxlib_version="0.11.2") and env["XLA_FLAGS"] == FLAG


def test_opt_out_user_setting_and_unknown_jaxlib_leave_the_env_alone():
    for env, version in [({"DCSL_XLA_CPU_FUSION_EMITTERS": "1"}, "0.10.2"),
                         ({"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"}, "0.10.2"),
                         ({}, "0.13.0")]:
        before = dict(env)
        assert not cpu_workaround(env, jaxlib_version=version)
        assert env == before


def test_the_suite_runs_with_the_flag():
    # conftest applies it before jax starts; the MJX Meta-World tests rely on its speed
    assert FLAG in os.environ.get("XLA_FLAGS", "") or os.environ.get("DCSL_XLA_CPU_FUSION_EMITTERS") == "1"


def test_a_started_backend_is_detected():
    # the late-call warning depends on reading jax's private backend table correctly
    import jax.numpy as jnp

    from dcsl_jax.xla_flags import _backend_started
    (jnp.ones(2) + 1).block_until_ready()
    assert _backend_started()
