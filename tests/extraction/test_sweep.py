"""Seed sweeps of the extraction under the runner: `extract(..., seeds=n)`,
`python -m dcsl_jax extract --seeds n`, per-seed artifacts, SkillSet.load of one seed,
and the cached length summary of the single-seed stage."""
import csv
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from dcsl_jax.data.d4rl import write_d4rl
from dcsl_jax.extraction.stage import extract
from dcsl_jax.extraction.dcsl.relabel import length_stats
from dcsl_jax.data.dataset import valid_starts
from dcsl_jax.runner import RunDirError
from dcsl_jax.extraction.skillset import SkillSet
from tests.helpers import TINY, random_arrays, tiny_config
from tests.xla_cache import SUBPROCESS_ENV

ROOT = Path(__file__).resolve().parents[2]
RUN_CFG = {"train.steps": 20, "train.scan_steps": 5, "relabel.relabel_every": 10, "train.checkpoint_every": 10}   # relabels at 10, 20
LOSSES = ("loss_total", "bc_nll", "nce", "loss_target", "grad_norm")
H_COLUMNS = ("H_mean", "H_p5", "H_p50", "H_p95", "H_min", "H_max", "valid_starts")


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


class Killed(Exception):
    pass


@pytest.fixture(scope="module")
def runs(tmp_path_factory, dataset):
    """A 2-seed sweep (seeds 0, 1), the two single-seed runs, and the sweep killed after
    step 15 then resumed. Single run 0 records its lengths after every chunk."""
    tmp = tmp_path_factory.mktemp("sweep")
    cfg = tiny_config(**RUN_CFG)
    sweep, summary = extract(cfg, tmp / "sweep", seeds=2, dataset=dataset, progress=False)
    seen = []
    single = [extract(cfg, tmp / "single0", dataset=dataset, progress=False,
                      on_chunk=lambda step, s: seen.append(np.asarray(s.lengths)))[0],
              extract(cfg.replace(train=dict(seed=1)), None, dataset=dataset,
                      progress=False)[0]]

    def kill_at_15(step, state):
        if step == 15:
            raise Killed()
    with pytest.raises(Killed):
        extract(cfg, tmp / "cut", seeds=2, dataset=dataset, progress=False, on_chunk=kill_at_15)
    saved = sorted(int(s) for s in os.listdir(tmp / "cut" / "checkpoints"))
    resumed, _ = extract(cfg, tmp / "cut", seeds=2, dataset=dataset, progress=False,
                         resume=True)
    return dict(tmp=tmp, cfg=cfg, sweep=sweep, summary=summary, single=single,
                single_lengths=seen, cut_saved=saved, resumed=resumed)


@pytest.fixture(scope="module")
def obs_norm_runs(dataset):
    """A 2-seed sweep and its two single runs with obs_norm on (no run directories)."""
    cfg = tiny_config(**RUN_CFG, data=dict(obs_norm=True))
    sweep, _ = extract(cfg, None, seeds=2, dataset=dataset, progress=False)
    single = [extract(cfg.replace(train=dict(seed=k)), None, dataset=dataset,
                      progress=False)[0] for k in (0, 1)]
    return dict(sweep=sweep, single=single)


@pytest.mark.parametrize("which", ["runs", "obs_norm_runs"])
def test_seed_k_of_a_sweep_equals_the_single_seed_run(which, request):
    """With the default config and with obs_norm (the relabel must see the normalised
    states in both). Params to float tolerance: the sweep runs the vmapped program
    (batched matmuls, another reduction order on XLA:CPU: ~1e-6 apart after 20 steps),
    the single run the unbatched one. Lengths exactly: they are integers from
    thresholding similarities, so those ~1e-7 differences would have to straddle eps to
    change one (they do not here)."""
    runs = request.getfixturevalue(which)
    sweep, single = runs["sweep"], runs["single"]
    assert np.asarray(sweep.step).tolist() == [20, 20]
    for k in (0, 1):
        for a, b in zip(_leaves(sweep), _leaves(single[k])):
            np.testing.assert_allclose(a[k], b, rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(np.asarray(sweep.lengths)[k], single[k].lengths)
    first = _leaves(sweep.params)[0]
    assert not np.allclose(first[0], first[1])                 # the seeds differ
    assert not np.array_equal(*np.asarray(sweep.lengths))       # ... and so do their lengths


def test_sweep_run_directory_and_per_seed_artifacts(runs):
    run, cfg = runs["tmp"] / "sweep", runs["cfg"]
    saved = json.loads((run / "config.json").read_text())
    assert saved["seeds"] == 2 and saved["devices"] is None and saved["train"]["seed"] == 0
    assert sorted(os.listdir(run / "checkpoints")) == ["10", "20"]
    rows = _rows(run / "metrics.csv")
    assert [r["step"] for r in rows] == ["5", "10", "15", "20"]
    for col in ("loss_total", "loss_total_std", "loss_total/s0", "loss_total/s1", "H_mean/s1"):
        assert col in rows[0], col
    single_rows = _rows(runs["tmp"] / "single0" / "metrics.csv")
    for k in (0, 1):
        seed_dir = run / f"seed_{k}"
        for name in ("config.json", "metrics.csv", "skill_lengths.png", "skill_lengths.npy",
                     "training_curves.png", "summary.txt", "summary.json"):
            assert (seed_dir / name).stat().st_size > 0, (k, name)
        assert json.loads((seed_dir / "config.json").read_text()) == json.loads(
            cfg.replace(train=dict(seed=k)).to_json())
        np.testing.assert_array_equal(np.load(seed_dir / "skill_lengths.npy"),
                                      np.asarray(runs["sweep"].lengths)[k])
        own = _rows(seed_dir / "metrics.csv")
        assert list(own[0]) == list(single_rows[0])            # a single run's columns
        assert [float(r["loss_total"]) for r in own] == [float(r[f"loss_total/s{k}"])
                                                          for r in rows]
        assert json.loads((seed_dir / "summary.json").read_text())["steps"] == 20
    for a, b in zip(_rows(run / "seed_0" / "metrics.csv"), single_rows):   # seed 0 = single 0
        for col in LOSSES + H_COLUMNS:
            assert abs(float(a[col]) - float(b[col])) <= 1e-4 * (1 + abs(float(b[col]))), col
    summary = runs["summary"]
    assert summary["seeds"] == 2 and summary["seed_list"] == [0, 1]
    assert len(summary["final"]["loss_total"]["per_seed"]) == 2
    assert json.loads((run / "summary.json").read_text())["seeds"] == 2
    assert "2 seeds" in (run / "summary.txt").read_text()


def test_sweep_kill_and_resume_ends_equal_to_the_uninterrupted_one(runs):
    assert runs["cut_saved"][-1] == 15                  # the interrupted state was kept
    resumed, full = runs["resumed"], runs["sweep"]
    for a, b in zip(_leaves(resumed), _leaves(full)):   # same compiled programs: bit-equal
        np.testing.assert_array_equal(a, b)
    rows = _rows(runs["tmp"] / "cut" / "metrics.csv")
    assert [r["step"] for r in rows] == ["5", "10", "15", "20"]
    assert rows[-1] == {**_rows(runs["tmp"] / "sweep" / "metrics.csv")[-1],
                        "steps_per_s": rows[-1]["steps_per_s"], "wall_s": rows[-1]["wall_s"]}


def test_skillset_loads_one_seed_of_a_sweep(runs):
    run, sweep = runs["tmp"] / "sweep", runs["sweep"]
    by_arg, by_dir = SkillSet.load(run, seed=1), SkillSet.load(run / "seed_1")
    for skills in (by_arg, by_dir):
        assert skills.cfg.train.seed == 1
        for a, b in zip(_leaves(skills.params), _leaves(sweep.params)):
            np.testing.assert_array_equal(a, b[1])
    with pytest.raises(ValueError, match="sweep of 2 seeds"):
        SkillSet.load(run)
    with pytest.raises(ValueError, match="not 5"):
        SkillSet.load(run, seed=5)
    single = SkillSet.load(runs["tmp"] / "single0")          # a single run: as before
    for a, b in zip(_leaves(single.params), _leaves(runs["single"][0].params)):
        np.testing.assert_array_equal(a, b)


def test_downstream_takes_one_seed_of_a_finished_sweep(runs):
    """extraction.provenance reads `<sweep>/seed_<s>` as seed s of the sweep's run: the
    sweep's checkpoints, its finished state and its config; the sweep root alone is
    refused (which seed?)."""
    from dcsl_jax.extraction.provenance import load_skills, skills_fingerprint
    run = runs["tmp"] / "sweep"
    skills, record = load_skills(run / "seed_1")
    assert (record["seed"], record["step"], skills.cfg.train.seed) == (1, 20, 1)
    assert record["params_fingerprint"] == skills_fingerprint(SkillSet.load(run, seed=1))
    assert record["method"] == "dcsl" and load_skills(run / "seed_0")[1]["seed"] == 0
    with pytest.raises(ValueError, match="sweep of 2 seeds: name one seed's folder"):
        load_skills(run)


def test_length_summary_is_cached_between_relabels_and_still_exact(runs, dataset):
    """The single-seed stage sorts the lengths only after a relabel (and at the start);
    every row's H columns still equal the summary of that chunk's lengths."""
    rows = _rows(runs["tmp"] / "single0" / "metrics.csv")
    chunk_lengths = runs["single_lengths"]
    assert len(rows) == len(chunk_lengths) == 4
    assert not np.array_equal(chunk_lengths[0], chunk_lengths[1])    # relabeled at 10
    np.testing.assert_array_equal(chunk_lengths[1], chunk_lengths[2])
    for row, lengths in zip(rows, chunk_lengths):
        stats = length_stats(lengths, valid_starts(dataset, lengths))
        for col in H_COLUMNS:
            assert float(row[col]) == float(stats[col]), col


def test_changing_the_seed_count_on_resume_is_refused(runs, dataset):
    with pytest.raises(RunDirError, match="differs in seeds"):
        extract(runs["cfg"], runs["tmp"] / "sweep", seeds=3, dataset=dataset,
                progress=False, resume=True)


# ------------------------------------------------------------------ CLI, Makefile, devices
def _env(**extra):
    """The subprocess environment: CPU, and this session's XLA cache and LLVM level (the CLI
    sweep below compiles the fixture's programs again: loads instead of compiles)."""
    return {"JAX_PLATFORMS": "cpu", "MPLBACKEND": "Agg", "PATH": "/usr/bin:/bin",
            "HOME": "/tmp", "PYTHONPATH": str(ROOT),
            **SUBPROCESS_ENV, **extra}


def _cli(*args, timeout=900, **env):
    return subprocess.run([sys.executable, "-m", "dcsl_jax", "extract", *args], cwd=ROOT,
                          text=True, capture_output=True, env=_env(**env), timeout=timeout)


def _sets(**extra):
    return [a for k, v in {**TINY, **extra}.items() for a in ("--set", f"{k}={v!r}")]


def test_cli_sweep_end_to_end(runs, tmp_path):
    data = write_d4rl(tmp_path / "mine.hdf5", random_arrays(), {})   # the fixture's data
    run = tmp_path / "run"
    out = _cli("--dataset", str(data), "--run", str(run), "--seeds", "2", "--no-progress",
               *_sets(**RUN_CFG))
    assert out.returncode == 0, out.stderr[-3000:]
    assert "2 seeds 0..1" in out.stdout and "seed_0, seed_1" in out.stdout
    for k in (0, 1):
        assert (run / f"seed_{k}" / "skill_lengths.png").exists()
        np.testing.assert_array_equal(np.load(run / f"seed_{k}" / "skill_lengths.npy"),
                                      np.asarray(runs["sweep"].lengths)[k])


def test_makefile_passes_seeds_and_devices():
    out = subprocess.run(["make", "-n", "extract", "SEEDS=5", "DEVICES=all", "SEED=3"],
                         cwd=ROOT, text=True, capture_output=True, timeout=60)
    line = out.stdout.replace("\\\n", " ")
    assert out.returncode == 0, out.stderr
    assert "dcsl_jax extract" in line and "--seed 3" in line
    assert "--seeds 5" in line and "--devices all" in line


def test_uneven_seeds_over_devices_is_refused_before_anything_runs(tmp_path):
    run = tmp_path / "run"
    out = _cli("--seeds", "3", "--devices", "all", "--run", str(run), "--no-progress",
               "--dataset", str(tmp_path / "never-read.hdf5"),
               XLA_FLAGS="--xla_force_host_platform_device_count=4")
    assert out.returncode == 2, out.stderr
    assert "3 seeds cannot be split evenly over 4 devices" in out.stderr
    assert "Traceback" not in out.stderr and not run.exists()


SHARDED = """
import json, sys
import jax, numpy as np
jax.config.update("jax_disable_most_optimizations", True)   # compile time: tiny programs
from dcsl_jax.data.dataset import from_arrays
from dcsl_jax.extraction.stage import extract
from tests.helpers import random_arrays, tiny_config
cfg = tiny_config(relabel=dict(relabel_every=10), train=dict(steps=20, scan_steps=5, checkpoint_every=10))
dataset = from_arrays(random_arrays())
seen = {}
def kill(step, state):
    if step == 15:
        seen["devices"] = sorted({x.sharding.num_devices for x in jax.tree_util.tree_leaves(state)})
        raise KeyboardInterrupt
try:
    extract(cfg, RUN, seeds=2, devices=2, dataset=dataset, progress=False, on_chunk=kill)
except KeyboardInterrupt:
    pass
state, _ = extract(cfg, RUN, seeds=2, dataset=dataset, progress=False, resume=True)
print(json.dumps({"devices": seen["devices"],
                  "final": [np.asarray(x).tolist() for x in jax.tree_util.tree_leaves(state)]}))
"""


def test_sweep_split_over_two_devices_resumes_on_one(runs, tmp_path):
    """devices=2 (forced CPU devices): every leaf of the state lives on both devices (one
    seed each); killed at step 15 and resumed on one device it ends where the one-device
    sweep does (to float tolerance: the subprocess compiles with optimizations off)."""
    script = tmp_path / "sharded.py"
    script.write_text(SHARDED.replace("RUN", repr(str(tmp_path / "run"))))
    out = subprocess.run([sys.executable, str(script)], cwd=ROOT, text=True,
                         capture_output=True, timeout=900,
                         env=_env(XLA_FLAGS="--xla_force_host_platform_device_count=2"))
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["devices"] == [2]
    for a, b in zip(got["final"], _leaves(runs["sweep"])):
        np.testing.assert_allclose(np.asarray(a, np.float64), b, rtol=1e-4, atol=1e-4)


# ------------------------------------------------------------------ preset sizes
def test_vmapped_init_runs_every_qr_unbatched():
    """The LSTMs' orthogonal inits under vmap (a sweep's init) lower to unbatched LAPACK
    QRs in a loop: a batched one can deadlock XLA:CPU's intra-op pool (nets.py)."""
    import jax.numpy as jnp
    from dcsl_jax.presets import get_config
    from dcsl_jax.extraction.dcsl.model import init_params
    cfg = get_config("pointmaze-medium")            # the preset's network sizes
    keys = jnp.stack([jax.random.PRNGKey(k) for k in range(2)])
    text = jax.jit(jax.vmap(lambda k: init_params(k, cfg))).lower(keys).as_text()
    calls = [line for line in text.splitlines() if "lapack_sgeqrf" in line]
    assert calls and all('num_batch_dims = "0"' in line for line in calls)


def test_cli_sweep_at_the_preset_sizes_finishes(tmp_path):
    """`extract --seeds 2` with the preset's networks (256 / 128 wide) for 2 steps, on
    pointmaze-shaped random data; a hang fails at the timeout instead of hanging."""
    data = write_d4rl(tmp_path / "mine.hdf5", random_arrays(n=2000, episode_lengths=[500] * 4),
                      {})
    out = _cli("--dataset", str(data), "--run", str(tmp_path / "run"), "--seeds", "2",
               "--steps", "2", "--no-progress", timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "2 seeds 0..1" in out.stdout
