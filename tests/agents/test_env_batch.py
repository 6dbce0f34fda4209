"""The env batches' loop interface (agents/env_batch.py): HostBatch's Python `scan` and
`members` compute what MjxBatch's `lax.scan` and `vmap` do, so the training loop's one
body means the same on both."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcsl_jax.agents.env_batch import HostBatch, MjxBatch

LOOPS = [MjxBatch.__new__(MjxBatch), HostBatch.__new__(HostBatch)]   # no envs needed


def _body(carry, x):
    return {"sum": carry["sum"] + x, "n": carry["n"] + 1}, x * x


@pytest.mark.parametrize("active", [None, np.array([True, True, False, False])])
def test_scan_of_both_batches_agrees(active):
    """Same carry and outputs; with `active`, the inactive iterations leave the carry and
    weigh nothing (host: not run; MJX: run and masked)."""
    xs = jnp.arange(4.0) + 1.0
    out = []
    for envs in LOOPS:
        carry, ys, w = envs.program(lambda c, x: envs.scan(_body, c, x, active))(
            {"sum": jnp.zeros(()), "n": jnp.zeros((), jnp.int32)}, xs)
        out.append((float(carry["sum"]), int(carry["n"]),
                    [float(y) for y, wk in zip(ys, w) if wk > 0]))
    assert out[0] == out[1]
    assert out[0] == ((3.0, 2, [1.0, 4.0]) if active is not None else (10.0, 4, [1, 4, 9, 16]))


def test_members_of_both_batches_agree():
    """`members(fn, in_axes)`: member k's slice of the mapped arguments, the shared one
    whole, outputs stacked as vmap's."""
    fn = lambda a, b, c: (a * b + c["x"], {"y": c["x"] - a})
    args = (jnp.arange(3.0), jnp.float32(2.0), {"x": jnp.ones((3, 2))})
    mjx, host = (envs.members(fn, in_axes=(0, None, 0))(*args) for envs in LOOPS)
    assert jax.tree_util.tree_structure(mjx) == jax.tree_util.tree_structure(host)
    for a, b in zip(jax.tree_util.tree_leaves(mjx), jax.tree_util.tree_leaves(host)):
        np.testing.assert_array_equal(a, b)
    assert mjx[0].shape == (3, 2)


def test_host_members_refuse_a_mesh_of_several_devices():
    class TwoDevices:
        size = 2
    with pytest.raises(ValueError, match="one device"):
        HostBatch.__new__(HostBatch).members(lambda x: x, mesh=TwoDevices())
