"""MJX's plane-capsule contact frame equals MuJoCo C's inside ``fixed_mjx``, and MJX is
stock again outside it (dcsl_jax/envs/mjx_fixes.py)."""
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from dcsl_jax.envs.mjx_fixes import fixed_mjx

TILTED_CAPSULE = """
<mujoco>
  <worldbody>
    <geom name="floor" type="plane" size="5 5 .1"/>
    <body pos="0 0 0.09" euler="20 10 0">
      <freejoint/>
      <geom name="cap" type="capsule" size="0.05 0.05"/>
    </body>
  </worldbody>
</mujoco>
"""


def _c_frames(m, d):
    mujoco.mj_forward(m, d)
    return np.array([d.contact.frame[i].reshape(3, 3) for i in range(d.ncon)])


def test_fixed_collider_gives_c_frames_where_stock_mjx_does_not():
    from mujoco.mjx._src import collision_primitive as cp
    from mujoco.mjx._src.types import GeomType
    from mujoco.mjx._src import collision_driver
    m = mujoco.MjModel.from_xml_string(TILTED_CAPSULE)
    d = mujoco.MjData(m)
    c = _c_frames(m, d)
    assert d.ncon >= 1
    mujoco.mj_kinematics(m, d)
    geoms = jnp.array([[0, 1]])

    class M:  # the collider wrappers read only geom_size from the model and poses from data
        geom_size = jnp.asarray(m.geom_size)

    class D:
        geom_xpos = jnp.asarray(d.geom_xpos)
        geom_xmat = jnp.asarray(d.geom_xmat.reshape(-1, 3, 3))

    stock = np.asarray(cp.plane_capsule(M, D, None, geoms)[2])
    table = collision_driver._COLLISION_FUNC
    before, box = dict(table), (GeomType.BOX, GeomType.BOX)
    marker = lambda *a: None
    with fixed_mjx(colliders={box: marker}):
        fixed_fn = table[(GeomType.PLANE, GeomType.CAPSULE)]
        assert table[box] is marker
    assert table == before                         # nothing outside the block sees it
    fixed = np.asarray(fixed_fn(M, D, None, geoms)[2])
    np.testing.assert_allclose(fixed[0], c[0], atol=1e-5)
    assert np.abs(stock[0] - c[0]).max() > 0.1      # the bug this fixes is real here


def test_mjx_forward_uses_the_fixed_frames():
    from mujoco import mjx
    m = mujoco.MjModel.from_xml_string(TILTED_CAPSULE)
    d = mujoco.MjData(m)
    c = _c_frames(m, d)
    with fixed_mjx():                              # traced here: the fixed frames
        md = jax.jit(lambda mm, dd: mjx.forward(mm, dd))(mjx.put_model(m), mjx.put_data(m, d))
    dist = np.asarray(md.contact.dist)
    frames = np.asarray(md.contact.frame)[dist < 0]
    assert len(frames) == d.ncon
    for f in frames:
        assert min(np.abs(f - cf).max() for cf in c) < 1e-5


ANT_PARITY = textwrap.dedent("""
    import jax, jax.numpy as jnp, mujoco, numpy as np
    from mujoco import mjx
    from dcsl_jax.envs.antmaze import MJX_MAX_CONTACTS, MJX_SOLVER, ant_maze_xml
    from dcsl_jax.envs.mjx_fixes import fixed_mjx
    # C with D4RL's solver settings; MJX with the backend's iteration cap (6 / 10) and
    # contact slots (16 deepest)
    m = mujoco.MjModel.from_xml_string(ant_maze_xml("medium", "quadrant", "all", None, None))
    mx = mujoco.MjModel.from_xml_string(ant_maze_xml("medium", "quadrant", "all", *MJX_SOLVER,
                                                     MJX_MAX_CONTACTS))
    assert (m.opt.iterations, mx.opt.iterations, mx.opt.ls_iterations) == (100, 6, 10)
    d = mujoco.MjData(m); mujoco.mj_forward(m, d)
    mm, md = mjx.put_model(mx), mjx.put_data(mx, d)
    assert md.ncon == MJX_MAX_CONTACTS  # the numeric is read (100 slots without it)
    step = jax.jit(lambda mm, md: mjx.step(mm, md))
    acts = np.random.default_rng(0).uniform(-1, 1, (20, 8)) * 30
    worst = 0.0
    with fixed_mjx():                              # traced on the first call, in the block
        for a in acts:
            d.ctrl[:] = a; md = md.replace(ctrl=jnp.asarray(a))
            for _ in range(5):
                mujoco.mj_step(m, d); md = step(mm, md)
            worst = max(worst, float(np.max(np.abs(np.asarray(md.qpos) - d.qpos))))
    print(worst)
""")


def test_ant_mjx_matches_c_in_x64_through_ground_contacts():
    """20 env steps (100 substeps) of the D4RL ant falling and kicking: C with D4RL's
    solver settings vs MJX in x64 with the MJX backend's iteration cap and contact-slot
    limit (antmaze.MJX_SOLVER, MJX_MAX_CONTACTS): with the patched contact frame, only
    rounding differences remain."""
    root = Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, "-c", ANT_PARITY], cwd=root, capture_output=True,
                         text=True, timeout=900,
                         env={"JAX_ENABLE_X64": "1", "JAX_PLATFORMS": "cpu", "PATH": "/usr/bin:/bin",
                              "HOME": "/tmp"})
    assert out.returncode == 0, out.stderr[-2000:]
    assert float(out.stdout.strip().splitlines()[-1]) < 1e-9


def test_rolled_rk4_same_steps_half_the_graph():
    """The rolled RK4 stages leave mjx.step's results alone and shrink its graph; MJX's
    own RK4 is back after the block."""
    from mujoco import mjx
    from mujoco.mjx._src import forward

    from dcsl_jax.envs.antmaze import MJX_SOLVER, ant_maze_xml
    from dcsl_jax.envs.mjx_fixes import _JaxWithRolledScan
    with fixed_mjx():
        assert isinstance(forward.jax, _JaxWithRolledScan)
    assert forward.jax is jax
    m = mujoco.MjModel.from_xml_string(ant_maze_xml("medium", "quadrant", "all", *MJX_SOLVER))
    d = mujoco.MjData(m)
    d.ctrl[:] = np.linspace(-30, 30, 8)
    mm, md = mjx.put_model(m), mjx.put_data(m, d)

    def run(rolled):
        jax.clear_caches()  # jit caches traces by function: retrace under each setting
        with fixed_mjx(rolled_rk4=rolled):
            step = jax.jit(mjx.step).lower(mm, md).compile()
        text = step.as_text()  # the optimised HLO: what XLA compiled
        out = md
        for _ in range(3):
            out = step(mm, out)
        return len(text), np.asarray(out.qpos), np.asarray(out.qvel)

    rolled, stock = run(True), run(False)          # stock MJX: unroll=3
    np.testing.assert_allclose(rolled[1], stock[1], atol=1e-6)
    np.testing.assert_allclose(rolled[2], stock[2], atol=1e-5)
    assert stock[0] > 1.4 * rolled[0]  # measured 7.0M vs 4.0M characters
