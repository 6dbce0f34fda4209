"""Training loop: one compile, learning happens, run directory, checkpoints and resume."""
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcsl_jax.runner import RunDirError
from dcsl_jax.extraction.stage import extract
from dcsl_jax.extraction.dcsl.train import init_train_state, relabel_state, train_chunk, train_step
from dcsl_jax.checkpoint import load_stage
from tests.helpers import leaves_equal, tiny_config


def test_train_chunk_compiles_once_and_masks_surplus_steps(dataset, cfg):
    state = init_train_state(jax.random.PRNGKey(0), cfg, dataset)
    before = train_chunk._cache_size()
    s1, _ = train_chunk(state, dataset, cfg, jnp.int32(cfg.chunk_steps))
    s2, _ = train_chunk(s1, dataset, cfg, jnp.int32(2))          # a partial last chunk
    s3, _ = train_chunk(s2, dataset, cfg, jnp.int32(cfg.chunk_steps))
    assert train_chunk._cache_size() - before == 1
    assert int(s1.step) == cfg.chunk_steps and int(s2.step) == cfg.chunk_steps + 2
    # the masked chunk equals two single steps
    ref = s1
    for _ in range(2):
        ref, _ = train_step(ref, dataset, cfg)
    assert leaves_equal(ref.params, s2.params) and leaves_equal(ref.rng, s2.rng)


def test_training_reduces_the_loss(dataset):
    cfg = tiny_config(relabel=dict(relabel_every=150), train=dict(scan_steps=50, steps=150, checkpoint_every=150))
    state = init_train_state(jax.random.PRNGKey(0), cfg, dataset)
    state, first = train_chunk(state, dataset, cfg, jnp.int32(50))
    for _ in range(2):
        state, last = train_chunk(state, dataset, cfg, jnp.int32(50))
    assert float(last["loss_total"]) < float(first["loss_total"])
    assert float(last["bc_nll"]) < float(first["bc_nll"])


def test_relabel_state_changes_only_lengths(dataset, cfg):
    state = init_train_state(jax.random.PRNGKey(0), cfg, dataset)
    new = relabel_state(state, dataset, cfg)
    assert leaves_equal(new.params, state.params) and int(new.step) == int(state.step)
    assert not np.array_equal(np.asarray(new.lengths), np.asarray(state.lengths))


RUN_CFG = {"train.steps": 20, "train.scan_steps": 5, "relabel.relabel_every": 10, "train.checkpoint_every": 10}


def test_extract_writes_the_run_directory(tmp_path, dataset):
    cfg = tiny_config(**RUN_CFG)
    state, summary = extract(cfg, tmp_path / "run", dataset=dataset, progress=False)
    run = tmp_path / "run"
    for name in ("config.json", "metrics.csv", "skill_lengths.png", "training_curves.png",
                 "summary.txt", "skill_lengths.npy", "skill_lengths_history.png",
                 "lengths_along_trajectories.png"):
        assert (run / name).stat().st_size > 0, name
    # one relabels.jsonl line per relabel (steps 10 and 20), its histogram = the lengths
    from dcsl_jax.extraction.dcsl.relabel_log import read_relabel_log
    records = read_relabel_log(run / "relabels.jsonl")
    assert [r["step"] for r in records] == [10, 20]
    final = np.load(run / "skill_lengths.npy")
    ok = final <= np.asarray(dataset.episode_end) - np.arange(dataset.size)
    assert records[-1]["hist"]["count"] == np.bincount(final[ok], minlength=cfg.relabel.delta_max + 1)[
        cfg.relabel.delta_min:].tolist()
    assert len(records[0]["f"]["pos_b"]) == 5 and len(records[0]["f_profile"]["q50"]) == 120
    assert sorted(os.listdir(run / "checkpoints")) == ["10", "20"]
    header = (run / "metrics.csv").read_text().splitlines()[0].split(",")
    for col in ("step", "loss_total", "loss_embedding", "loss_contrastive", "loss_target",
                "grad_norm", "H_mean", "H_p5", "H_p50", "H_p95", "steps_per_s", "frac_at_max",
                "frac_at_min", "f_pos_b_p50", "f_neg_random_p50", "first_fail_p50"):
        assert col in header, col
    assert len((run / "metrics.csv").read_text().splitlines()) == 1 + 4
    assert json.loads((run / "config.json").read_text())["train"]["steps"] == 20
    restored, saved_cfg = load_stage(run / "checkpoints",
                                     lambda: init_train_state(jax.random.PRNGKey(0), cfg, dataset))
    assert leaves_equal(restored.params, state.params) and saved_cfg["train"]["steps"] == 20
    assert summary["steps"] == 20 and summary["lengths"]["valid_starts"] > 0


class Killed(Exception):
    pass


@pytest.mark.parametrize("readings", [{}, {"model.target_encoder": "ema", "data.obs_norm": True}],
                         ids=["default", "ema+obs_norm"])
def test_resume_after_a_kill_is_bit_identical(tmp_path, dataset, readings):
    cfg = tiny_config(**RUN_CFG, **readings)
    full, _ = extract(cfg, tmp_path / "full", dataset=dataset, progress=False)

    def kill_at_15(step, state):
        if step == 15:
            raise Killed()
    with pytest.raises(Killed):
        extract(cfg, tmp_path / "cut", dataset=dataset, progress=False, on_chunk=kill_at_15)
    steps_saved = sorted(int(s) for s in os.listdir(tmp_path / "cut" / "checkpoints"))
    assert steps_saved[-1] == 15                      # the interrupted state was kept
    resumed, _ = extract(cfg, tmp_path / "cut", dataset=dataset, progress=False, resume=True)
    assert int(resumed.step) == 20
    assert leaves_equal(full.params, resumed.params)
    assert leaves_equal(full.opt_state, resumed.opt_state)
    np.testing.assert_array_equal(full.lengths, resumed.lengths)
    assert leaves_equal(full.target_params, resumed.target_params)
    assert leaves_equal(full.obs_norm, resumed.obs_norm)
    assert (full.target_params is None) == (not readings)
    rows = (tmp_path / "cut" / "metrics.csv").read_text().splitlines()[1:]
    assert [int(float(r.split(",")[0])) for r in rows] == [5, 10, 15, 20]
    # the relabel log of the resumed run is the uninterrupted run's
    from dcsl_jax.extraction.dcsl.relabel_log import read_relabel_log
    assert read_relabel_log(tmp_path / "cut" / "relabels.jsonl") == \
        read_relabel_log(tmp_path / "full" / "relabels.jsonl")


def test_occupied_run_dir_is_not_overwritten(tmp_path, dataset):
    cfg = tiny_config(**{**RUN_CFG, "train.steps": 5})
    extract(cfg, tmp_path / "run", dataset=dataset, progress=False)
    before = {p: p.stat().st_mtime_ns for p in (tmp_path / "run").rglob("*") if p.is_file()}
    with pytest.raises(RunDirError, match="already holds a run"):
        extract(cfg, tmp_path / "run", dataset=dataset, progress=False)
    with pytest.raises(RunDirError, match="differs in"):
        extract(tiny_config(**{**RUN_CFG, "train.steps": 5, "train.lr": 1e-3}), tmp_path / "run", dataset=dataset,
                progress=False, resume=True)
    after = {p: p.stat().st_mtime_ns for p in (tmp_path / "run").rglob("*") if p.is_file()}
    assert before == after


def test_speed_switches_do_not_change_the_math(dataset):
    """Flattened Adam and an unrolled scan give the same parameters as the plain loop."""
    results = []
    for flat, unroll in ((False, 1), (True, 1), (True, 2)):   # 2 of 5: with a remainder
        cfg = tiny_config(train=dict(flat_optimizer=flat, scan_unroll=unroll))
        state = init_train_state(jax.random.PRNGKey(0), cfg, dataset)
        state, _ = train_chunk(state, dataset, cfg, jnp.int32(cfg.chunk_steps))
        results.append(state.params)
    for other in results[1:]:
        for a, b in zip(jax.tree_util.tree_leaves(results[0]), jax.tree_util.tree_leaves(other)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


def test_ablations_fixed_length_and_ten_key_states(dataset):
    """use_relabel=False keeps H fixed across a relabel boundary; K=10 key states train."""
    cfg = tiny_config(**{**RUN_CFG, "train.steps": 10}, model=dict(num_key_states=10), relabel=dict(use_relabel=False, delta_min=10, init_length=10))
    state, summary = extract(cfg, None, dataset=dataset, progress=False)
    start = init_train_state(jax.random.PRNGKey(cfg.train.seed), cfg, dataset)
    np.testing.assert_array_equal(state.lengths, start.lengths)
    assert int(state.step) == 10 and np.isfinite(summary["final"]["loss_total"])


def test_only_the_last_k_checkpoints_are_kept(tmp_path, dataset):
    cfg = tiny_config(**{**RUN_CFG, "train.steps": 30, "train.keep_checkpoints": 2})
    extract(cfg, tmp_path / "run", dataset=dataset, progress=False)
    assert sorted(int(s) for s in os.listdir(tmp_path / "run" / "checkpoints")) == [20, 30]


def test_make_extract_is_the_run_as_one_pure_function_and_vmaps_over_seeds(dataset):
    from dcsl_jax.extraction.dcsl.train import make_extract
    cfg = tiny_config(**{**RUN_CFG, "train.steps": 20})   # relabels at 10 and 20
    train = make_extract(cfg, dataset)
    single, metrics = jax.jit(train)(jax.random.PRNGKey(cfg.train.seed))
    looped, _ = extract(cfg, None, dataset=dataset, progress=False)
    for a, b in zip(jax.tree_util.tree_leaves(single), jax.tree_util.tree_leaves(looped)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    assert metrics["loss_total"].shape == (20 // cfg.chunk_steps,)
    start = init_train_state(jax.random.PRNGKey(cfg.train.seed), cfg, dataset)
    assert not np.array_equal(np.asarray(single.lengths), np.asarray(start.lengths))  # relabeled
    swept, _ = jax.jit(jax.vmap(train))(jnp.stack([jax.random.PRNGKey(k) for k in (5, cfg.train.seed)]))
    for a, b in zip(jax.tree_util.tree_leaves(swept), jax.tree_util.tree_leaves(single)):
        np.testing.assert_allclose(np.asarray(a)[1], np.asarray(b), rtol=1e-5, atol=1e-6)
    leaf = np.asarray(jax.tree_util.tree_leaves(swept.params)[0])
    assert not np.allclose(leaf[0], leaf[1])                  # the seeds differ


# ---------------------------------------------------------------- readings (issue #14)
def test_default_state_has_no_ema_encoder_and_no_normalisation(dataset, cfg):
    state = init_train_state(jax.random.PRNGKey(0), cfg, dataset)
    assert state.target_params is None and state.obs_norm is None


def test_ema_target_follows_its_schedule_and_arithmetic(dataset):
    """Four updates with tau 0.5 every 2: the target moves after updates 2 and 4 only,
    to tau * target + (1 - tau) * E of that update's params (NumPy reference)."""
    from dcsl_jax.extraction.dcsl.losses import state_encoder_params
    cfg = tiny_config(model=dict(target_encoder="ema", target_ema_tau=0.5, target_ema_every=2))
    state = init_train_state(jax.random.PRNGKey(0), cfg, dataset)
    leaves = lambda tree: [np.asarray(x, np.float64) for x in jax.tree_util.tree_leaves(tree)]
    expected = leaves(state_encoder_params(state.params))
    assert all(np.array_equal(a, b) for a, b in zip(expected, leaves(state.target_params)))
    for step in range(1, 5):
        before = leaves(state.target_params)
        state, _ = train_step(state, dataset, cfg)
        online = leaves(state_encoder_params(state.params))
        if step % 2 == 0:
            expected = [0.5 * t + 0.5 * p for t, p in zip(expected, online)]
        else:
            assert all(np.array_equal(a, b) for a, b in zip(before, leaves(state.target_params)))
        for a, b in zip(expected, leaves(state.target_params)):
            np.testing.assert_allclose(b, a, rtol=1e-6, atol=1e-7)
    assert not all(np.allclose(a, b) for a, b in zip(expected, online))   # it lags E


def test_ema_masked_chunk_equals_single_steps(dataset):
    cfg = tiny_config(model=dict(target_encoder="ema", target_ema_every=3))
    state = init_train_state(jax.random.PRNGKey(0), cfg, dataset)
    chunked, _ = train_chunk(state, dataset, cfg, jnp.int32(4))     # 4 of 5 steps active
    for _ in range(4):
        state, _ = train_step(state, dataset, cfg)
    for a, b in zip(jax.tree_util.tree_leaves(state), jax.tree_util.tree_leaves(chunked)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    assert int(chunked.step) == 4


def test_make_extract_equals_the_runner_with_the_readings_switches_on(dataset):
    from dcsl_jax.extraction.dcsl.train import make_extract
    cfg = tiny_config(**{**RUN_CFG, "train.steps": 20}, data=dict(obs_norm=True), model=dict(target_encoder="ema"), loss=dict(bc_loss="mse", target_reduction="mean"))
    single, _ = jax.jit(make_extract(cfg, dataset))(jax.random.PRNGKey(cfg.train.seed))
    looped, _ = extract(cfg, None, dataset=dataset, progress=False)
    assert single.obs_norm is not None and single.target_params is not None
    for a, b in zip(jax.tree_util.tree_leaves(single), jax.tree_util.tree_leaves(looped)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


def test_a_run_dir_from_before_a_new_switch_resumes(tmp_path, dataset):
    """config.json written before target_encoder / episode_negatives existed (the old bool
    target_stop_grad, the new fields absent) resumes: the missing fields' defaults are
    that run's behaviour. A real difference is still refused."""
    cfg = tiny_config(**{**RUN_CFG, "train.steps": 5})
    extract(cfg, tmp_path / "run", dataset=dataset, progress=False)
    written = json.loads((tmp_path / "run" / "config.json").read_text())
    saved = {**json.loads(cfg.flat_json()), "dataset": written["dataset"]}   # flat: the old form
    for new in ("target_encoder", "episode_negatives", "episode_negative_gap", "similarity"):
        del saved[new]
    (tmp_path / "run" / "config.json").write_text(json.dumps({**saved, "target_stop_grad": False}))
    state, _ = extract(tiny_config(**{**RUN_CFG, "train.steps": 10}), tmp_path / "run",
                       dataset=dataset, progress=False, resume=True)
    assert int(state.step) == 10
    assert "target_stop_grad" not in json.loads((tmp_path / "run" / "config.json").read_text())
    with pytest.raises(RunDirError, match="differs in target_encoder"):
        extract(tiny_config(**{**RUN_CFG, "train.steps": 15, "model.target_encoder": "ema"}),
                tmp_path / "run", dataset=dataset, progress=False, resume=True)


def test_runs_differing_only_in_host_fields_share_one_compiled_chunk(dataset):
    """step_config drops what only the host loop reads (seed, step count, cadence), so a
    second seed or a longer run does not compile the train chunk again."""
    from dcsl_jax.config import step_config
    a = tiny_config(**RUN_CFG)
    b = tiny_config(**{**RUN_CFG, "train.seed": 3, "train.steps": 40, "train.checkpoint_every": 20})
    assert a.chunk_steps == b.chunk_steps and step_config(a) == step_config(b)
    assert step_config(a).chunk_steps == a.chunk_steps
    assert step_config(tiny_config(**{**RUN_CFG, "train.lr": 1e-3})) != step_config(a)
    extract(a, None, dataset=dataset, progress=False)
    compiled = train_chunk._cache_size()
    state, _ = extract(b, None, dataset=dataset, progress=False)
    assert train_chunk._cache_size() == compiled and int(state.step) == 40
