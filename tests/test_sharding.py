"""Sharded seed sweeps (sharding.py, issue #15) on forced CPU devices.

The device count of XLA:CPU is fixed when jax starts (XLA_FLAGS
--xla_force_host_platform_device_count), and this test process already started jax, so
every check runs in a fresh subprocess whose script is written to a tmp file; it prints
one JSON line that the test asserts on."""
import json
import os
import re
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

PRELUDE = """
import json, os, sys
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_disable_most_optimizations", True)   # compile time: tiny programs
"""


def _run(tmp_path, name, body, devices, env=None, timeout=900, wait=True, xla_flags=""):
    script = tmp_path / f"{name}.py"
    script.write_text(PRELUDE + textwrap.dedent(body))
    environ = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT),
               "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices} {xla_flags}",
               **(env or {})}
    proc = subprocess.Popen([sys.executable, str(script)], cwd=ROOT, env=environ,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if not wait:
        return proc
    return _result(proc, timeout)


def _result(proc, timeout=900):
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err[-3000:]
    return json.loads(out.strip().splitlines()[-1])


# ------------------------------------------------------------------ downstream sweep
DOWNSTREAM = """
import time
from dcsl_jax import sharding
from dcsl_jax.agents.config import DownstreamConfig
from dcsl_jax.agents.stage import make_stage
from dcsl_jax.extraction.dcsl.model import init_params
from dcsl_jax.runner import run
from dcsl_jax.extraction.skillset import SkillSet
from tests.helpers import tiny_config

cfg = tiny_config(relabel=dict(delta_max=12))
skills = SkillSet(params=init_params(jax.random.PRNGKey(0), cfg), cfg=cfg)
KW = dict(episodes=4, num_envs=2, eval_every=2, eval_episodes=2, episode_length=20,
          updates_per_episode=1, buffer_capacity=64, sac=dict(batch_size=4, critic_hidden=16))
dcfg = lambda **kw: DownstreamConfig.for_task("pointmaze-medium", **{**KW, **kw})
flat = lambda tree: [np.asarray(x).tolist() for x in jax.tree_util.tree_leaves(tree)]
import dataclasses
no_finish = lambda stage: dataclasses.replace(stage, finish=lambda *a: {})   # no references
"""

SHARDED_SWEEP = DOWNSTREAM + """
out, t0 = {"devices": jax.device_count()}, time.perf_counter()
# uneven: refused before anything compiles
try:
    make_stage(dcfg(seeds=3, devices=4), skills)
except ValueError as err:
    out["uneven"] = str(err)

# the reference: the unsharded sweep (devices None), two chunks
ref = make_stage(dcfg(seeds=4), skills)
s = ref.init()
ref_rows, ref_states = [], []
for _ in range(2):
    s, row = ref.advance(s, 2)
    ref_rows.append(row); ref_states.append(flat(s))
out["ref_devices"] = sorted({d.id for x in jax.tree_util.tree_leaves(s) for d in x.devices()})

# the same sweep on 4 devices through the runner, checkpointing every chunk, killed
# after chunk 1 (the runner checkpoints before leaving); chunk 2 run on from that state
stage = no_finish(make_stage(dcfg(seeds=4, devices=4), skills))
seen = {}
def kill(count, state):
    seen["state"] = state
    raise KeyboardInterrupt
try:
    run(stage, sys.argv[1], progress=False, on_chunk=kill)
except KeyboardInterrupt:
    pass
s1 = seen["state"]
leaves = jax.tree_util.tree_leaves(s1)
out["num_devices"] = sorted({x.sharding.num_devices for x in leaves})
out["shard_seeds"] = sorted({sh.data.shape[0] for x in leaves for sh in x.addressable_shards})
out["shard_devices"] = sorted({len({sh.device for sh in x.addressable_shards}) for x in leaves})
s2, row2 = stage.advance(s1, 2)
def maxdiff(a, b):
    return max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
               if np.size(x) else 0.0 for x, y in zip(a, b))
out["state_diff"] = [maxdiff(ref_states[0], flat(s1)), maxdiff(ref_states[1], flat(s2))]
keys = [k for k in ref_rows[1] if "/s" in k]
out["metric_diff"] = max(abs(ref_rows[1][k] - row2[k]) for k in keys)
out["metric_keys"] = len(keys)
out["seeds_differ"] = sorted({k.split("/")[0] for k in keys
                              if len({round(ref_rows[1][k.split("/")[0] + f"/s{i}"], 6)
                                      for i in range(4)}) > 1})
# the checkpoint written on 4 devices, resumed on one device by the reference stage
# (same compiled programs); a copy is left for the 2-device resume
import shutil
shutil.copytree(sys.argv[1], sys.argv[1] + "-copy")
state, _ = run(no_finish(ref), sys.argv[1], resume=True, progress=False)
out["resumed_1_diff"] = maxdiff(ref_states[1], flat(state))
out["resumed_1_devices"] = sorted({x.sharding.num_devices for x in jax.tree_util.tree_leaves(state)})
out["ref_final"] = ref_states[1]

# extraction: a 4-seed sweep on 4 devices (dataset replicated) vs the unsharded vmap
from dcsl_jax.extraction.dcsl.train import make_extract, sweep_extract
from dcsl_jax.data.dataset import from_arrays
from tests.helpers import random_arrays
ecfg = tiny_config(train=dict(steps=10))
dataset = from_arrays(random_arrays())
ekeys = jnp.stack([jax.random.PRNGKey(k) for k in range(4)])
est, emet = sweep_extract(ecfg, dataset, ekeys, sharding.seed_mesh(4))
eref, eref_met = jax.jit(jax.vmap(make_extract(ecfg, dataset)))(ekeys)
out["extract"] = {
    "num_devices": sorted({x.sharding.num_devices for x in jax.tree_util.tree_leaves(est)}),
    "dataset_devices": [len(sharding.replicate(dataset, sharding.seed_mesh(4))
                            .observations.addressable_shards)],
    "diff": maxdiff(flat(eref), flat(est)), "steps": np.asarray(est.step).tolist(),
    "loss_diff": float(np.max(np.abs(np.asarray(emet["loss_total"])
                                     - np.asarray(eref_met["loss_total"]))))}
out["ref_row"] = ref_rows[1]
out["s"] = time.perf_counter() - t0
print(json.dumps(out))
"""

RESUME = DOWNSTREAM + """
# resume the sweep checkpointed on 4 devices on this process's 2 (or on one: "none")
devices = None if sys.argv[2] == "none" else int(sys.argv[2])
stage = no_finish(make_stage(dcfg(seeds=4, devices=devices), skills))
state, _ = run(stage, sys.argv[1], resume=True, progress=False)
leaves = jax.tree_util.tree_leaves(state)
import csv
rows = list(csv.DictReader(open(os.path.join(sys.argv[1], "metrics.csv"))))
print(json.dumps({"final": flat(state), "devices": jax.device_count(),
                  "num_devices": sorted({x.sharding.num_devices for x in leaves}),
                  "episodes": [r["episode"] for r in rows],
                  "last_row": {k: float(v) for k, v in rows[-1].items()}}))
"""


@pytest.fixture(scope="module")
def sharded(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sharded")
    out = _run(tmp, "sweep", SHARDED_SWEEP.replace("sys.argv[1]", repr(str(tmp / "run"))),
               devices=4, xla_flags=f"--xla_dump_to={tmp / 'hlo'} --xla_dump_hlo_as_text")
    return tmp, out


def _collectives(hlo_dir):
    """{module file: collective ops} of the optimized programs compiled for 4 devices."""
    found = {}
    for f in Path(hlo_dir).glob("*after_optimizations.txt"):
        text = f.read_text()
        if "num_partitions=4" in text.splitlines()[0]:
            found[f.name] = len(re.findall(r"all-reduce|all-gather|all-to-all|"
                                           r"collective-permute|reduce-scatter", text))
    return found


def test_sharded_sweep_equals_the_unsharded_one_per_seed(sharded):
    tmp, out = sharded
    assert out["devices"] == 4 and out["ref_devices"] == [0]      # devices None: one device
    assert out["num_devices"] == [4]                # every leaf is spread over 4 devices...
    assert out["shard_seeds"] == [1] and out["shard_devices"] == [4]   # ...one seed each
    programs = _collectives(tmp / "hlo")        # seeds never talk across devices
    assert any("chunk" in name for name in programs), sorted(programs)
    assert not any(programs.values()), programs
    assert "critic_loss" in out["seeds_differ"] and out["metric_keys"] > 10   # seeds differ
    assert max(out["state_diff"]) < 1e-4, out["state_diff"]    # chunk 1 and chunk 2
    assert out["metric_diff"] < 1e-4, out["metric_diff"]


def test_uneven_seed_count_is_refused_with_the_fix(sharded):
    msg = sharded[1]["uneven"]
    assert "3 seeds" in msg and "4 devices" in msg and "multiple of 4" in msg, msg


def test_sweep_checkpointed_on_4_devices_resumes_on_one(sharded):
    out = sharded[1]
    assert out["resumed_1_devices"] == [1]
    assert out["resumed_1_diff"] < 1e-4, out["resumed_1_diff"]


@pytest.mark.skipif(not os.environ.get("DCSL_TEST_RESHARD"),
                    reason="~40 s more (a 2-device process compiles the sweep again); "
                           "set DCSL_TEST_RESHARD=1")
def test_sweep_checkpointed_on_4_devices_resumes_on_2(sharded):
    tmp, out = sharded
    run_dir = tmp / "run-copy"
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir() if p.name.isdigit()) == ["2"]
    resumed = _run(tmp, "resume", RESUME.replace("sys.argv[1]", repr(str(run_dir)))
                   .replace("sys.argv[2]", "'2'"), devices=2)
    assert resumed["devices"] == 2 and resumed["num_devices"] == [2]
    assert resumed["episodes"] == ["2", "4"]
    import numpy as np
    for a, b in zip(out["ref_final"], resumed["final"]):
        np.testing.assert_allclose(np.asarray(b, np.float64), np.asarray(a, np.float64),
                                   rtol=1e-4, atol=1e-4)
    for k, v in out["ref_row"].items():
        if "/s" in k:
            assert abs(resumed["last_row"][k] - v) < 1e-4, k


def test_extraction_sweep_sharded_with_the_dataset_replicated(sharded):
    out = sharded[1]["extract"]
    assert out["num_devices"] == [4] and out["steps"] == [10] * 4
    assert out["dataset_devices"] == [4]          # the dataset went whole to every device
    assert out["diff"] < 1e-4 and out["loss_diff"] < 1e-4, out


def test_cli_devices_reach_the_sweep_and_fail_before_the_extraction(tmp_path):
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT),
           "XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
    cli = lambda *a: subprocess.run([sys.executable, "-m", "dcsl_jax", "downstream", *a,
                                     "--run", str(tmp_path / "run"), "--no-progress"],
                                    cwd=ROOT, env=env, text=True, capture_output=True,
                                    timeout=600)
    out = cli("--seeds", "3", "--devices", "all")
    assert out.returncode == 2 and "3 seeds cannot be split evenly over 4 devices" in out.stderr
    assert not (tmp_path / "run").exists()            # nothing ran, nothing was written
    out = cli("--seeds", "4", "--devices", "0")
    assert out.returncode == 2 and "--devices" in out.stderr


# ------------------------------------------------------------------ several processes
DISTRIBUTED = """
os.environ["JAX_COORDINATOR_ADDRESS"] = "127.0.0.1:" + sys.argv[1]
from dcsl_jax.sharding import AXIS, distributed_env, initialize_distributed, seed_vmap
assert distributed_env() == "coordinator"
mesh = initialize_distributed(num_processes=2, process_id=int(sys.argv[2]))
from jax.sharding import NamedSharding, PartitionSpec as P
from jax.experimental import multihost_utils
# a trivially sharded sweep: 4 "seeds" over the 4 global devices, 2 per process
local = np.arange(2, dtype=np.float32) + 2 * jax.process_index()
x = multihost_utils.host_local_array_to_global_array(local, mesh, P(AXIS))
y = seed_vmap(lambda v: v * 10.0 + 1.0, mesh)(x)
total = jax.jit(jnp.sum, out_shardings=NamedSharding(mesh, P()))(y)   # a real all-reduce
print(json.dumps({"process": jax.process_index(), "processes": jax.process_count(),
                  "global": jax.device_count(), "local": jax.local_device_count(),
                  "mesh": mesh.size, "x_shape": list(x.shape),
                  "mine": [float(s.data[0]) for s in y.addressable_shards],
                  "sum": float(total)}))
"""


def test_two_processes_build_one_global_mesh(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    body = DISTRIBUTED.replace("sys.argv[1]", repr(str(port)))
    procs = [_run(tmp_path, f"proc{i}", body.replace("sys.argv[2]", repr(str(i))), devices=2,
                  wait=False) for i in range(2)]
    outs = sorted((_result(p, timeout=600) for p in procs), key=lambda o: o["process"])
    for i, o in enumerate(outs):
        assert (o["process"], o["processes"], o["global"], o["local"], o["mesh"]) == (i, 2, 4, 2, 4)
        assert o["x_shape"] == [4]
        assert o["mine"] == [10.0 * (2 * i + k) + 1.0 for k in range(2)]
        assert o["sum"] == sum(10.0 * v + 1.0 for v in range(4))
