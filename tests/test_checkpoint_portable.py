"""Checkpoints read on another topology than the one that wrote them (checkpoint.py,
`on_this_host`): a 2-device seed sweep read by one device, and a GPU machine's skills
archive read on the CPU. Orbax alone restores onto the saving host's devices and fails
there with "Topology mismatch".

The device count of XLA:CPU is fixed when jax starts, and this process has one device,
so the 2-device checkpoints are written by a subprocess (once, for the module) that also
dumps every saved leaf to an .npz keyed by its path; the tests load them here."""
import json
import os
import subprocess
import sys
import tarfile
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest

from dcsl_jax import checkpoint as ckpt
from dcsl_jax.config import Config
from dcsl_jax.extraction.skillset import DOWNSTREAM_NETS, SkillSet

ROOT = Path(__file__).resolve().parents[1]
ARCHIVE = ROOT / "artifacts/skills/pickplace-rp-dcsl-skills.tgz"
STEP = 3

# shared by the subprocess and this module: a pytree as {"a/b/c": numpy array}
FLAT = '''
def path_name(path):
    """A key path (dict keys, attributes, sequence indices) as "a/b/0/c"."""
    def one(k):
        for attr in ("key", "name", "idx"):
            if hasattr(k, attr):
                return str(getattr(k, attr))
        return str(k)
    return "/".join(one(k) for k in path)


def flat(tree):
    return {path_name(path): np.asarray(leaf)
            for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]}
'''
exec(FLAT)  # defines path_name() and flat()

SAVE = FLAT + '''
import json, sys
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P, SingleDeviceSharding
from dcsl_jax import checkpoint as ckpt, sharding
from dcsl_jax.data.dataset import from_arrays
from dcsl_jax.extraction.dcsl.train import init_train_state
from dcsl_jax.extraction.stage import run_json
from tests.helpers import random_arrays, tiny_config

out = sys.argv[1]
assert jax.device_count() == 2, jax.devices()
mesh = sharding.seed_mesh(2)

def write(folder, step, tree, config_json):
    m = ckpt.manager(f"{out}/{folder}/checkpoints", async_save=False)
    ckpt.save(m, step, tree, config_json)
    m.wait_until_finished()
    m.close()
    np.savez(f"{out}/{folder}.npz", **flat(jax.device_get(tree)))

# a pytree whose leaves lie on every kind of placement 2 devices allow
split = jax.device_put(jnp.arange(16.0).reshape(4, 4), NamedSharding(mesh, P("seeds")))
tree = {"split": split,
        "copied": jax.device_put(jnp.arange(3, dtype=jnp.int32), NamedSharding(mesh, P())),
        "second": jax.device_put(jnp.full((2, 2), 7.0), SingleDeviceSharding(jax.devices()[1])),
        "nested": {"half": jax.device_put(jnp.linspace(0, 1, 6, dtype=jnp.float32),
                                          NamedSharding(mesh, P("seeds")))},
        "empty": jnp.zeros((0, 3)), "step": jnp.int32(5)}
assert len(tree["split"].sharding.device_set) == 2
assert tree["second"].sharding.device_set == {jax.devices()[1]}
write("tree", %(step)d, tree, json.dumps({"kind": "tree"}))

# a 2-seed extraction sweep's train state, its seed axis split over the 2 devices, in a
# run directory as `extract --seeds 2 --devices 2` writes it (config.json, checkpoints/).
# Its structure, shapes and dtypes are init_train_state's; its values are random, so no
# two leaves are alike (a real init has zero biases and Adam moments), and no flax init
# runs (~6 s of compiling here)
cfg = tiny_config(data=dict(obs_norm=True))
data = from_arrays(random_arrays())
keys = jax.random.split(jax.random.PRNGKey(0), 2)
abstract = jax.eval_shape(jax.vmap(lambda k: init_train_state(k, cfg, data)), keys)
rng = np.random.default_rng(0)
fill = lambda a: (rng.normal(size=a.shape).astype(a.dtype) if jnp.issubdtype(a.dtype, jnp.floating)
                  else rng.integers(0, 1000, size=a.shape).astype(a.dtype))
state = sharding.shard_seeds(jax.tree_util.tree_map(fill, abstract), mesh)
assert len(state.params["params"]["skill_prior_head"]["mlp"]["dense_0"]["kernel"]
           .sharding.device_set) == 2
config = run_json(cfg, {}, seeds=2, devices=2)
write("sweep", %(step)d, state, config)
open(f"{out}/sweep/config.json", "w").write(config)
print(json.dumps({"devices": jax.device_count()}))
''' % {"step": STEP}


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """The folder holding tree/ and sweep/ (each checkpoints/ + .npz of what was saved),
    written on 2 forced CPU devices."""
    out = tmp_path_factory.mktemp("two_devices")
    script = out / "save.py"
    script.write_text(textwrap.dedent(SAVE))
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT),
           # the suite's LLVM level and compile cache (tests/xla_cache.py) kept
           "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} "
                        "--xla_force_host_platform_device_count=2".strip()}
    proc = subprocess.run([sys.executable, str(script), str(out)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == {"devices": 2}
    return out


def _expected(saved, name):
    with np.load(saved / f"{name}.npz") as npz:
        return {k: npz[k] for k in npz.files}


def _saved_shardings(directory, step):
    """The sharding each leaf was saved with, as Orbax's metadata states it."""
    meta = ocp.StandardCheckpointer().metadata(Path(directory) / str(step) / "state")
    tree = getattr(meta.item_metadata, "tree", meta.item_metadata)
    return {path_name(path): str(getattr(leaf, "sharding", None))
            for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]}


def _on_this_host(tree):
    here = jax.devices()[0]
    return all(leaf.sharding.device_set == {here} for leaf in jax.tree_util.tree_leaves(tree))


def _assert_equal(got: dict, expected: dict):
    assert sorted(got) == sorted(expected)
    for k in expected:
        assert got[k].dtype == expected[k].dtype and got[k].shape == expected[k].shape, k
        np.testing.assert_array_equal(got[k], expected[k], err_msg=k)


def test_the_checkpoints_name_devices_this_process_lacks(saved):
    """The premise: what was saved names a 2-device mesh and device 1; here is one device."""
    assert jax.device_count() == 1
    tree = _saved_shardings(saved / "tree" / "checkpoints", STEP)
    assert "cpu:1" in tree["second"] and "id=1" in tree["split"], tree
    sweep = _saved_shardings(saved / "sweep" / "checkpoints", STEP)
    assert any("id=1" in s for s in sweep.values()), sweep


def test_load_tree_reads_a_two_device_checkpoint_onto_this_device(saved):
    for name in ("tree", "sweep"):
        loaded = ckpt.load_tree(saved / name / "checkpoints")
        assert _on_this_host(loaded), name
        expected = _expected(saved, name)
        if name == "tree":      # zero-size leaves are not saved: load_tree has None there
            assert loaded["empty"] is None
            expected.pop("empty")
        _assert_equal(flat(loaded), expected)


def test_restore_reads_a_two_device_checkpoint_into_the_callers_target(saved):
    """restore / load_stage with a target of no sharding (jax.eval_shape of the caller's
    init, as a resume or a later stage builds it) -- the TrainState itself comes back."""
    from dcsl_jax.data.dataset import from_arrays
    from dcsl_jax.extraction.dcsl.train import TrainState, init_train_state
    from tests.helpers import random_arrays, tiny_config

    cfg = tiny_config(data=dict(obs_norm=True))
    data = from_arrays(random_arrays())
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    init = lambda: jax.vmap(lambda k: init_train_state(k, cfg, data))(keys)  # noqa: E731
    state, config = ckpt.load_stage(saved / "sweep" / "checkpoints", init)
    assert isinstance(state, TrainState) and _on_this_host(state)
    assert config["seeds"] == 2 and Config.from_json(json.dumps(config)) == cfg
    _assert_equal(flat(state), _expected(saved, "sweep"))

    # a plain tree, its zero-size leaf put back from the target; a leaf whose target
    # names a sharding keeps it
    target = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype),
                                    {"split": jnp.zeros((4, 4)), "second": jnp.zeros((2, 2)),
                                     "copied": jnp.zeros(3, jnp.int32), "step": jnp.int32(0),
                                     "nested": {"half": jnp.zeros(6)}, "empty": jnp.zeros((0, 3))})
    here = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target["split"] = jax.ShapeDtypeStruct((4, 4), jnp.float32, sharding=here)
    mngr = ckpt.manager(saved / "tree" / "checkpoints", async_save=False)
    try:
        tree, config = ckpt.restore(mngr, target)
    finally:
        mngr.close()
    assert config == {"kind": "tree"} and _on_this_host(tree)
    assert tree["empty"].shape == (0, 3)
    _assert_equal(flat(tree), _expected(saved, "tree"))


def test_a_seed_of_a_two_device_sweep_loads_as_skills(saved):
    expected = _expected(saved, "sweep")
    for seed in (0, 1):
        skills = SkillSet.load(saved / "sweep", seed=seed)
        assert skills.cfg.train.seed == seed
        got = flat(skills.params)
        for k, v in got.items():
            np.testing.assert_array_equal(v, expected[f"params/{k}"][seed], err_msg=k)
        np.testing.assert_array_equal(skills.obs_shift, expected["obs_norm/mean"][seed])
    obs = jnp.zeros((2, skills.obs_dim))
    assert np.isfinite(np.asarray(skills.act(obs, jnp.zeros((2, skills.skill_dim))))).all()


@pytest.fixture(scope="module")
def gpu_skills(tmp_path_factory):
    """The committed pick-place DCSL skills (extracted on a GPU), unpacked."""
    out = tmp_path_factory.mktemp("gpu_archive")
    with tarfile.open(ARCHIVE) as tar:
        tar.extractall(out, filter="data")
    return out / "pickplace-rp-dcsl-skills"


def test_the_gpu_archive_was_saved_on_a_gpu(gpu_skills):
    steps = ckpt.saved_steps(gpu_skills / "checkpoints")
    assert steps == [100000]
    shardings = set(_saved_shardings(gpu_skills / "checkpoints", steps[0]).values())
    assert shardings and all("cuda:0" in s for s in shardings), shardings
    assert json.loads((gpu_skills / "summary.json").read_text())["device"] == "cuda:0"


def test_the_gpu_archive_loads_and_runs_on_the_cpu(gpu_skills):
    from dcsl_jax.extraction.dcsl.model import init_params

    skills = SkillSet.load(gpu_skills)
    cfg = skills.cfg
    assert (cfg.data.env, cfg.method, cfg.data.obs_dim, cfg.data.action_dim, cfg.model.skill_dim) == \
        ("pickplace-rp", "dcsl", 18, 4, 2)
    assert skills.obs_shift is None      # extracted without obs_norm
    assert _on_this_host(skills.params)
    nets = skills.params["params"]
    assert set(nets) == set(DOWNSTREAM_NETS) & set(nets) and "skill_prior_head" in nets
    # every saved network has the shapes this code's init builds for the archive's Config
    fresh = jax.eval_shape(lambda: init_params(jax.random.PRNGKey(0), cfg))["params"]
    shapes = lambda t: {path_name(p): (x.shape, np.dtype(x.dtype))  # noqa: E731
                        for p, x in jax.tree_util.tree_flatten_with_path(t)[0]}
    assert shapes(nets) == shapes({k: fresh[k] for k in nets})
    leaves = jax.tree_util.tree_leaves(nets)
    assert all(np.isfinite(np.asarray(x)).all() for x in leaves)
    assert any(np.abs(np.asarray(x)).max() > 0 for x in leaves)   # trained, not zeros

    # the forward passes skill execution makes, on a dummy batch of observations
    obs = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (5, cfg.data.obs_dim)), jnp.float32)
    mean, log_std = skills.prior(obs)
    z = jnp.tanh(mean)
    action = skills.act(obs, z)
    target = skills.target(obs, z)
    reached = skills.reached(target, obs)
    assert mean.shape == log_std.shape == (5, cfg.model.skill_dim)
    assert action.shape == (5, cfg.data.action_dim) and target.shape == (5, cfg.data.obs_dim)
    assert reached.shape == (5,) and reached.dtype == jnp.bool_
    for x in (mean, log_std, action, target):
        assert np.isfinite(np.asarray(x)).all()
    assert np.abs(np.asarray(action)).max() <= 1.0
    assert cfg.model.log_std_min <= float(log_std.min()) and float(log_std.max()) <= cfg.model.log_std_max


# ------------------------------------------------------------------ several processes
LOAD_IN_TWO_PROCESSES = '''
import json, os, sys
os.environ["JAX_COORDINATOR_ADDRESS"] = "127.0.0.1:" + sys.argv[1]
import jax, numpy as np
from dcsl_jax.sharding import initialize_distributed
initialize_distributed(num_processes=2, process_id=int(sys.argv[2]))
from dcsl_jax import checkpoint as ckpt
tree = ckpt.load_tree(sys.argv[3])
leaf = tree["split"]
out = {"process": jax.process_index(),
       "addressable": all(d.process_index == jax.process_index()
                          for d in leaf.sharding.device_set)}
if out["addressable"]:
    out["sum"] = float(np.asarray(leaf).sum())
print(json.dumps(out))
'''


def test_each_process_of_a_multi_process_run_loads_onto_its_own_device(saved, tmp_path):
    """load_tree in each of 2 jax.distributed processes (one CPU device each): every
    process gets the arrays on a device of its own, readable there."""
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    script = tmp_path / "load.py"
    script.write_text(LOAD_IN_TWO_PROCESSES)
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT),
           "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} "
                        "--xla_force_host_platform_device_count=1".strip()}
    procs = [subprocess.Popen([sys.executable, str(script), str(port), str(i),
                               str(saved / "tree" / "checkpoints")], cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    outs = []
    for p in procs:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err[-3000:]
        outs.append(json.loads(out.strip().splitlines()[-1]))
    expected = float(_expected(saved, "tree")["split"].sum())
    assert sorted(o["process"] for o in outs) == [0, 1]
    for o in outs:
        assert o["addressable"] and o["sum"] == expected, o
