"""The runner's host pieces that every stage shares: metrics.csv round trips and the seed
columns of a sweep's rows."""
import numpy as np

from dcsl_jax.runner import MetricsLog, seed_row, seed_slice


def test_metrics_rows_read_back_hold_only_the_cells_that_were_written(tmp_path):
    """A column that only some chunks report (the relabel statistics) is absent from the
    other rows after a resume, as it was in memory -- not an empty string."""
    path = tmp_path / "metrics.csv"
    log = MetricsLog(path, keep_until=None, key="step")
    log.append({"step": 5, "loss": 1.5})
    log.append({"step": 10, "loss": 1.0, "relabel_mean": 7.0})
    log.append({"step": 15, "loss": 0.5})
    back = MetricsLog(path, keep_until=10, key="step").rows
    assert [set(r) for r in back] == [{"step", "loss"}, {"step", "loss", "relabel_mean"}]
    assert [float(r["loss"]) for r in back] == [1.5, 1.0]


def test_seed_slice_of_a_resumed_sweep_row_is_the_seed_own_row(tmp_path):
    """seed_row then a csv round trip then seed_slice gives seed k's values, also for rows
    without the columns that other rows have."""
    rows = [seed_row({"loss": np.array([1.0, 2.0])}),
            seed_row({"loss": np.array([3.0, 4.0]), "relabel_mean": np.array([5.0, 6.0])})]
    for i, r in enumerate(rows):
        r["step"] = 5 * (i + 1)
    path = tmp_path / "metrics.csv"
    log = MetricsLog(path, keep_until=None, key="step")
    for r in rows:
        log.append(r)
    back = MetricsLog(path, keep_until=10, key="step").rows
    sliced = [seed_slice(r, 1, ("step",)) for r in back]
    assert sliced == [{"step": "5", "loss": 2.0}, {"step": "10", "loss": 4.0, "relabel_mean": 6.0}]


def _stage(fail_at=None, total=4):
    """A counting stage: state = units done; `advance` raises at unit `fail_at`."""
    import jax.numpy as jnp

    from dcsl_jax.runner import Stage

    def advance(state, n):
        if fail_at is not None and int(state["done"]) + n > fail_at:
            raise TypeError("a bad setting found inside jit")
        return {"done": state["done"] + n}, {"x": float(state["done"])}
    return Stage(name="count", config_json='{"a": 1}', total=total, chunk=2,
                 init=lambda: {"done": jnp.int32(0)}, advance=advance,
                 count=lambda s: int(s["done"]),
                 finish=lambda *a: {}, checkpoint_every=2)


def test_a_run_that_fails_before_its_first_checkpoint_leaves_nothing_to_block_a_retry(tmp_path):
    import pytest

    from dcsl_jax.runner import run
    run_dir = tmp_path / "run"
    with pytest.raises(TypeError):
        run(_stage(fail_at=1), run_dir, progress=False)
    assert not run_dir.exists()
    (tmp_path / "kept").mkdir()                       # an empty folder the user made stays
    with pytest.raises(TypeError):
        run(_stage(fail_at=1), tmp_path / "kept", progress=False)
    assert (tmp_path / "kept").is_dir() and not any((tmp_path / "kept").iterdir())
    state, _ = run(_stage(), run_dir, progress=False)  # the retry is not refused
    assert int(state["done"]) == 4
    # a failure after a checkpoint keeps the run for --resume
    with pytest.raises(TypeError):
        run(_stage(fail_at=3), tmp_path / "later", progress=False)
    assert (tmp_path / "later" / "config.json").exists()
    assert sorted(p.name for p in (tmp_path / "later" / "checkpoints").iterdir()) == ["2"]
