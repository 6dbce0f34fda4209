"""Meta-World env (dcsl_jax.envs.metaworld) against metaworld's own CPU env.

Tolerances (measured, docs/envs_metaworld.md):
* peg-insert-side: our model differs from metaworld's only in pruned contact masks and a
  mocap box; on the plain-MuJoCo backend, obs equal metaworld's to 1e-5 (float32 cast)
  over a full 200-step scripted episode, rewards to 1e-4.
* pick-place: the puck is a box stand-in for the cylinder, so obs agree to 1e-3 only
  until the gripper touches the puck (first ~20 steps); afterwards the gripper opening
  (obs 3/21, pads close on flat faces), the puck quaternion (obs 7:11, the box cannot spin
  about its axis in the grasp) and positions drift within the bounds asserted below.
* MJX (float32) vs plain MuJoCo (float64) on the same model and actions: 2e-3 over
  10 steps.
* reward on metaworld's own states (both tasks): 1e-15 in float64, 1.4e-6 through the
  jitted jnp path on float32 casts.
"""

import warnings

import numpy as np
import pytest

pytest.importorskip("metaworld")
jax = pytest.importorskip("jax")
import jax.numpy as jnp  # noqa: E402

from dcsl_jax import tasks  # noqa: E402
from dcsl_jax.data.generate.metaworld import scripted_policy  # noqa: E402
from dcsl_jax.envs import metaworld as mw  # noqa: E402
from dcsl_jax.envs.metaworld_model import TASKS, build_model  # noqa: E402
from dcsl_jax.envs.mjx_box_box import _box_box_slots  # noqa: E402

warnings.filterwarnings("ignore", message=".*Constant.*")
EPISODE_LENGTH = tasks.ENVS["pickplace"].episode_length   # both tasks: 200, the paper's data


def _policy(task):
    from metaworld import policies

    return {"pick-place-v3": policies.SawyerPickPlaceV3Policy,
            "peg-insert-side-v3": policies.SawyerPegInsertionSideV3Policy}[task]()


def _reference(task, seed=0):
    import metaworld

    mt = metaworld.MT1(task, seed=seed)
    return mt, mt.train_classes[task]()


@pytest.fixture(scope="module", params=list(TASKS))
def cpu(request):
    return mw.MetaWorld(request.param, backend="mujoco")


def test_model_changes():
    import mujoco
    from mujoco import mjx

    pp = build_model("pick-place-v3")
    assert pp.geom("objGeom").type == mujoco.mjtGeom.mjGEOM_BOX
    peg = build_model("peg-insert-side-v3")
    assert peg.body("box").mocapid[0] >= 0
    for m in (pp, peg):
        mjx.put_model(m)  # loads (the original pick-place raises NotImplementedError)
        assert not m.geom("floor").contype and not m.geom("floor").conaffinity


def test_open_loop_matches_metaworld(cpu):
    """Same task, metaworld's scripted actions (computed on metaworld's obs) in both."""
    task = cpu.task
    mt, ref = _reference(task)
    pol = _policy(task)
    ref.set_task(mt.train_tasks[0])
    o_ref, _ = ref.reset()
    s = cpu.reset_to_task(cpu.rand_vecs[0])
    np.testing.assert_allclose(s.obs, o_ref, atol=1e-3)
    diffs, rdiff = [], []
    for t in range(200):
        a = pol.get_action(o_ref)
        o_ref, r, _, _, info = ref.step(a)
        s = cpu.step(s, a)
        diffs.append(np.abs(s.obs - o_ref))
        rdiff.append(abs(float(s.reward) - r))
        assert s.obs.shape == (39,)
    d = np.stack(diffs)
    if task == "peg-insert-side-v3":
        assert d.max() < 1e-5 and max(rdiff) < 1e-4
    else:
        assert d[:15].max() < 1e-3
        pos = np.r_[0:3, 4:7, 18:21, 22:25]
        assert d[:, pos].max() < 0.03, d[:, pos].max()
        assert d[:, [3, 21]].max() < 0.1
        assert d[:, np.r_[7:11, 25:29]].max() < 0.3
        assert d[:, -3:].max() < 1e-6  # goal (float32 cast)
    assert float(s.info["success"]) == info["success"] == 1.0


def _metaworld_states(task, n_tasks=2, steps=120, noise=0.5, seed=0):
    """(state fields, obs, action, reward, goal, obj_init_pos) after each step of metaworld's
    own env: scripted actions, noisy on every second task (grasps, lifts, places, misses)."""
    mt, ref = _reference(task)
    pol, rng, rows = _policy(task), np.random.default_rng(seed), []
    for k in range(n_tasks):
        ref.set_task(mt.train_tasks[k])
        o, _ = ref.reset()
        for _ in range(steps):
            a = np.clip(pol.get_action(o) + (noise if k % 2 else 0.0) * rng.normal(size=4), -1, 1)
            o, r, *_ = ref.step(a)
            d = ref.data
            fields = {k_: getattr(d, k_).copy() for k_ in ("qpos", "qvel", "ctrl", "mocap_pos", "mocap_quat")}
            rows.append((fields, o, a, r, np.array(ref._target_pos), np.array(ref.obj_init_pos)))
    return rows


def test_reward_equals_metaworld_on_its_states(cpu):
    """Per-step reward on metaworld's own states and actions: float64 (plain MuJoCo) to
    rounding, the jitted jnp path (what MJX runs) on float32 casts to float32 rounding.
    The state is put into our model (same kinematic tree), so this checks the reward and
    the reset constants it reads (init_tcp, peg_head_pos_init, pick-place's live pads),
    not the physics of the stand-in puck."""
    f32 = lambda tree: jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), tree)
    reward32 = jax.jit(lambda data, obs, a, info: cpu._reward(jnp, data, obs, a, info)[0])
    theirs, ours64, ours32 = [], [], []
    for fields, obs, a, r, goal, obj_init in _metaworld_states(cpu.task):
        data = cpu.pipeline_init(**fields)
        info = {"goal": goal, "obj_init_pos": obj_init}
        theirs.append(r)
        ours64.append(float(cpu._reward(np, data, obs, a, info)[0]))
        ours32.append(float(reward32(f32(data), f32(obs), f32(a), f32(info))))
    theirs = np.array(theirs)
    assert theirs.min() < 1.0 and theirs.max() > 1.0    # reach, grasp and lift all covered
    assert np.abs(np.array(ours64) - theirs).max() < 1e-9
    assert np.abs(np.array(ours32) - theirs).max() < 1e-5


def _success_rate_ours(env, policy, rand_vecs):
    wins = []
    for rv in rand_vecs:
        s, won = env.reset_to_task(rv), 0.0
        for _ in range(EPISODE_LENGTH):
            s = env.step(s, policy.get_action(np.asarray(s.obs, np.float64)))
            won = max(won, float(s.info["success"]))
        wins.append(won)
    return float(np.mean(wins))


def _success_rate_metaworld(task, n):
    mt, ref = _reference(task)
    pol, wins = _policy(task), []
    for t in mt.train_tasks[:n]:
        ref.set_task(t)
        o, _ = ref.reset()
        won = 0.0
        for _ in range(EPISODE_LENGTH):
            o, _, _, _, info = ref.step(pol.get_action(o))
            won = max(won, info["success"])
        wins.append(won)
    return float(np.mean(wins))


def test_scripted_policy_success_close_to_metaworld(cpu):
    """Closed loop (the policy reads *our* obs), 10 seeded MT1 tasks: within 10 points."""
    n = 10
    ours = _success_rate_ours(cpu, _policy(cpu.task), cpu.rand_vecs[:n])
    theirs = _success_rate_metaworld(cpu.task, n)
    assert abs(ours - theirs) <= 0.1 + 1e-9, (ours, theirs)
    assert ours >= 0.7


def _noisy_scripted_obs(env, rand_vec, noise, seed, steps=200):
    policy, rng = scripted_policy(env.task, xp=np), np.random.default_rng(seed)
    s, obs = env.reset_to_task(rand_vec), []
    for _ in range(steps):
        a = np.clip(policy(np.asarray(s.obs, np.float64)) + noise * rng.normal(size=4), -1, 1)
        s = env.step(s, a.astype(np.float32))
        obs.append(np.asarray(s.obs))
    return np.array(obs)


def test_mjx_solver_cap_is_exact_in_plain_mujoco(cpu):
    """MJX's default iteration cap (MJX_SOLVER) does not change metaworld's physics: plain
    MuJoCo capped gives the same observations as metaworld's 50 / 50 on noisy scripted
    episodes (contact-rich: grasps, pushes, drops), while a lower cap does not."""
    capped = mw.MetaWorld(cpu.task, backend="mujoco", solver_iterations=mw.MJX_SOLVER[0],
                          ls_iterations=mw.MJX_SOLVER[1])
    low = mw.MetaWorld(cpu.task, backend="mujoco", solver_iterations=3, ls_iterations=10)
    worst_capped, worst_low = 0.0, 0.0
    for i, noise in enumerate((0.0, 1.0)):
        ref = _noisy_scripted_obs(cpu, cpu.rand_vecs[i], noise, i)
        worst_capped = max(worst_capped, np.abs(_noisy_scripted_obs(capped, cpu.rand_vecs[i], noise, i) - ref).max())
        worst_low = max(worst_low, np.abs(_noisy_scripted_obs(low, cpu.rand_vecs[i], noise, i) - ref).max())
    assert worst_capped <= 1e-6, worst_capped
    assert worst_low > 1e-5, worst_low  # the check tells a too-low (stable) cap apart


def test_mjx_backend_gets_the_solver_cap():
    m = mw.MetaWorld("pick-place-v3", backend="mjx").mj_model
    assert (m.opt.iterations, m.opt.ls_iterations) == mw.MJX_SOLVER
    m = mw.MetaWorld("pick-place-v3", backend="mujoco").mj_model
    assert (m.opt.iterations, m.opt.ls_iterations) == (50, 50)   # metaworld's own


def test_reset_picks_mt1_tasks(cpu):
    s = cpu.reset(jax.random.PRNGKey(3))
    i = int(s.info["task_index"])
    np.testing.assert_allclose(s.info["obj_init_pos"], cpu.rand_vecs[i][:3], atol=1e-6)
    assert set(s.info) == set(cpu.step(s, np.zeros(4)).info)


@pytest.mark.slow
def test_mjx_short_check():
    """Tiny MJX check (CPU compile ~1-2 min): pick-place (the changed model) against the
    plain-MuJoCo backend for 10 steps, then the scripted policy closed loop in MJX on one
    task must succeed within 200 steps."""
    task = "pick-place-v3"
    mj = mw.MetaWorld(task, backend="mjx")
    cpu = mw.MetaWorld(task, backend="mujoco")
    step = jax.jit(mj.step)
    pol = _policy(task)
    s_m = jax.jit(mj.reset_to_task)(jnp.asarray(mj.rand_vecs[1]))
    s_c = cpu.reset_to_task(cpu.rand_vecs[1])
    won = 0.0
    for t in range(EPISODE_LENGTH):
        a = pol.get_action(np.asarray(s_m.obs, np.float64))
        s_m = step(s_m, jnp.asarray(a, jnp.float32))
        if t < 10:
            s_c = cpu.step(s_c, a)
            np.testing.assert_allclose(np.asarray(s_m.obs), s_c.obs, atol=2e-3)
            assert abs(float(s_m.reward) - float(s_c.reward)) < 1e-2
        won = max(won, float(s_m.info["success"]))
        if won:
            break
    assert won == 1.0


@pytest.mark.parametrize("task", list(TASKS))
def test_scripted_policy_port_matches_metaworld(task):
    """The jnp port used by the GPU benchmark = metaworld's numpy policy (random obs
    around the task's workspace and real episode obs)."""
    pol = _policy(task)
    port = jax.jit(scripted_policy(task))
    port_np = scripted_policy(task, xp=np)
    mt, ref = _reference(task)
    ref.set_task(mt.train_tasks[2])
    o, _ = ref.reset()
    obs = []
    for _ in range(200):
        obs.append(o)
        o, *_ = ref.step(pol.get_action(o))
    rng = np.random.default_rng(0)
    rand = np.array(obs) + rng.normal(0, 0.03, (200, 39))
    for o in np.concatenate([np.array(obs), rand]):
        want = pol.get_action(o)
        np.testing.assert_allclose(port_np(o), want, atol=1e-5)
        np.testing.assert_allclose(np.asarray(port(jnp.asarray(o, jnp.float32))), want, atol=2e-3)


def test_registry_make_and_episode_wrapper():
    from dcsl_jax.envs import EpisodeWrapper, make_env

    env = make_env("peginsert", backend="mujoco")
    assert env.task == "peg-insert-side-v3" and env.observation_size == 39
    assert tasks.ENVS["peginsert"].episode_length == EPISODE_LENGTH == 200
    wrapped = EpisodeWrapper(env, EPISODE_LENGTH)
    s = wrapped.reset(jax.random.PRNGKey(0))
    for _ in range(EPISODE_LENGTH):
        s = wrapped.step(s, np.zeros(4, np.float32))
    assert float(s.done) == 1.0 and float(s.info["truncation"]) == 1.0


# ----------------------------------------------------------------- MJX box-box = MuJoCo C's
def _peg_grasp_states(n_steps=80, every=7):
    """C (plain-MuJoCo backend = metaworld) states of scripted peg-insert task 0: the peg on
    the table, grasped, carried (pad/claw-peg face and edge contacts, condim 4)."""
    import mujoco

    env = mw.MetaWorld("peg-insert-side-v3", backend="mujoco")
    pol = _policy(env.task)
    s, states = env.reset_to_task(env.rand_vecs[0]), []
    for t in range(n_steps):
        s = env.step(s, pol.get_action(np.asarray(s.obs, np.float64)))
        if t % every == 0:
            states.append(s.data)
    m = env.mj_model
    d = mujoco.MjData(m)
    return m, d, states


def test_c_box_box_equals_mujoco_on_peg_grasp():
    """The JAX port of C's box-box collider reproduces MuJoCo's contacts (count, dist, pos,
    full frame) on real grasp states to rounding (x64), where MJX 3.3.0's own box-box does
    not: C reports a face contact's dist as half the penetration, MJX the full one."""
    import mujoco
    from mujoco import mjx
    from mujoco.mjx._src import collision_convex, collision_driver
    from mujoco.mjx._src.collision_types import FunctionKey
    from mujoco.mjx._src.types import GeomType

    m, d, states = _peg_grasp_states()
    box = set(np.where(m.geom_type == mujoco.mjtGeom.mjGEOM_BOX)[0])
    pairs = np.array([(a, b) for a, b, _ in collision_driver.geom_pairs(m) if a in box and b in box])
    margin = np.maximum(m.geom_margin[pairs[:, 0]], m.geom_margin[pairs[:, 1]])
    key = FunctionKey((GeomType.BOX, GeomType.BOX), (-1, -1), 4)
    n_checked, stock_ratio = 0, []
    with jax.enable_x64(True):
        port = jax.jit(jax.vmap(_box_box_slots))
        mx = mjx.put_model(m)
        for snap in states:
            for k in ("qpos", "qvel", "mocap_pos", "mocap_quat"):
                getattr(d, k)[...] = getattr(snap, k)
            mujoco.mj_forward(m, d)
            xp, xm = jnp.asarray(d.geom_xpos), jnp.asarray(d.geom_xmat.reshape(-1, 3, 3))
            g1, g2 = pairs[:, 0], pairs[:, 1]
            dist, pos, frame = map(np.asarray, port(xp[g1], xm[g1], m.geom_size[g1], xp[g2], xm[g2],
                                                    m.geom_size[g2], margin))
            stock = collision_convex.box_box(mx, mjx.put_data(m, d), key, jnp.asarray(pairs))
            s_dist = np.asarray(stock[0]).reshape(len(pairs), 4)
            for i, (a, b) in enumerate(pairs):
                cs = [c for c in d.contact[:d.ncon] if tuple(c.geom) == (a, b)]
                mine = dist[i] < 1e5
                assert mine.sum() == len(cs), (a, b, mine.sum(), len(cs))
                for j, c in enumerate(cs):
                    assert abs(dist[i, j] - c.dist) < 1e-12
                    np.testing.assert_allclose(pos[i, j], c.pos, atol=1e-12)
                    np.testing.assert_allclose(frame[i, j], c.frame.reshape(3, 3), atol=1e-12)
                    n_checked += 1
                if cs and m.geom(a).name == "rightpad_geom":
                    stock_ratio.append(s_dist[i][s_dist[i] < 0].min() / min(c.dist for c in cs))
    assert n_checked > 50
    # the finding: where C takes its face path on the right pad (most states; else its edge
    # path, full depth), stock MJX's depth is twice C's
    assert sum(np.isclose(r, 2.0, rtol=1e-3) for r in stock_ratio) >= 3, stock_ratio


def test_mjx_moves_the_hole_block_with_the_mocap_box():
    """The hole block's geoms/sites follow the mocap box in MJX as in C (MJX 3.3.0 does not
    move a mocap body's child bodies, so they are flattened into the box body). Without
    this the scripted policy fails every MJX peg-insert task (the hole stays at the default
    pose); the closed loop itself -- one CPU compile of peg-insert's box-box collisions,
    ~5 min -- is measured on the GPU (`bash tools/gpu/gpu_bench.sh mwsuccess`: 39 / 50 tasks
    succeed in MJX, docs/benchmarks.md), not in the suite."""
    import mujoco
    from mujoco import mjx

    env = mw.MetaWorld("peg-insert-side-v3", backend="mujoco")
    m = env.mj_model
    box = m.body("box").id
    assert m.body_mocapid[box] >= 0 and m.body_geomnum[box] == 9
    assert not any(m.body_parentid[b] == box for b in range(m.nbody))
    d = mujoco.MjData(m)
    d.mocap_pos[m.body_mocapid[box]] = env.rand_vecs[3][3:]
    mujoco.mj_kinematics(m, d)
    mx = mjx.put_model(m)
    dx = jax.jit(mjx.kinematics)(mx, mjx.make_data(mx).replace(
        mocap_pos=jnp.asarray(d.mocap_pos), mocap_quat=jnp.asarray(d.mocap_quat)))
    geoms = np.where(m.geom_bodyid == box)[0]
    sites = np.where(m.site_bodyid == box)[0]
    np.testing.assert_allclose(np.asarray(dx.geom_xpos)[geoms], d.geom_xpos[geoms], atol=1e-5)
    np.testing.assert_allclose(np.asarray(dx.site_xpos)[sites], d.site_xpos[sites], atol=1e-5)
    assert np.abs(d.geom_xpos[geoms] - m.geom_pos[geoms] - m.body_pos[box]).max() > 0.01


def test_hand_hull_switch_limits_the_collision_hull():
    """The hand_hull experiment switch (off by default) shrinks only the hand's hull."""
    import mujoco

    def hull_vertices(m):
        g = [g for g in range(m.ngeom) if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH and (m.geom_contype[g] | m.geom_conaffinity[g])]
        assert len(g) == 1
        return int(m.mesh_graph[m.mesh_graphadr[m.geom_dataid[g[0]]]])
    default = build_model("peg-insert-side-v3")
    small = build_model("peg-insert-side-v3", hand_hull=64)
    assert hull_vertices(default) == 883 and hull_vertices(small) == 64
    assert default.nmeshvert == small.nmeshvert        # the mesh itself is unchanged
