"""Every run's metrics.csv also lands in TensorBoard event files (`tb/` beside it): read
back, the events are the CSV -- every row, every column, at float32 -- also after a resume
that drops rows past the restored checkpoint, and a writer that fails never stops the run.

The events are read with the TFRecord framing (length, masked CRC-32C of it, data, masked
CRC-32C of the data) and tensorboardX's Event proto: tensorboardX writes but does not read,
and the tensorboard package is not a dependency."""
import csv
import shutil
import struct
import warnings

import numpy as np
import pytest

from dcsl_jax.runner import SEP, TB_DIR, Stage, run, tb_column, tb_place


def _stage(total=6, chunk=1, checkpoint_every=2):
    """A counting stage whose rows have every kind of column: a sweep's mean, `_std` and
    `/s<k>` columns, a population's `<name>:<key>` ones, and one only some rows report."""
    import jax.numpy as jnp

    def advance(state, n):
        done = int(state["done"]) + n
        metrics = {"x": done / 3, "x_std": 0.1 * done, "x/s0": done - 0.5, "x/s1": done + 0.5,
                   f"dcsl{SEP}loss": 1 / done, f"dcsl{SEP}loss/s0": 2 / done,
                   f"spirl{SEP}loss": np.pi / done}
        if done % 3 == 0:
            metrics["relabel_mean"] = 7.25 * done
        return {"done": state["done"] + n}, metrics
    return Stage(name="count", config_json='{"a": 1}', total=total, chunk=chunk,
                 init=lambda: {"done": jnp.int32(0)}, advance=advance,
                 count=lambda s: int(s["done"]), finish=lambda *a: {},
                 checkpoint_every=checkpoint_every)


def _records(path):
    """The records of one TFRecord file, each CRC checked."""
    from tensorboardX.record_writer import masked_crc32c
    data, out, i = path.read_bytes(), [], 0
    while i < len(data):
        header = data[i:i + 8]
        (length,), (crc,) = struct.unpack("<Q", header), struct.unpack("<I", data[i + 8:i + 12])
        assert crc == masked_crc32c(header)
        body = data[i + 12:i + 12 + length]
        assert struct.unpack("<I", data[i + 12 + length:i + 16 + length])[0] == masked_crc32c(body)
        out.append(body)
        i += 16 + length
    return out


def _events(folder):
    """{step: {column: value}} of every scalar in the event files under `folder`, mapped back
    to metrics.csv columns; fails on a (column, step) written twice."""
    from tensorboardX.proto.event_pb2 import Event
    read = {}
    for path in sorted(folder.rglob("events.out.tfevents.*")):
        run_name = path.parent.relative_to(folder).as_posix().strip(".")
        for record in _records(path):
            event = Event.FromString(record)
            for value in event.summary.value:
                column = tb_column(run_name, value.tag)
                cells = read.setdefault(event.step, {})
                assert column not in cells, f"{column} at step {event.step} written twice"
                cells[column] = value.simple_value
    return read


def _assert_events_are_the_csv(run_dir, key="step"):
    with (run_dir / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    want = {int(r[key]): {k: float(v) for k, v in r.items() if v != "" and k != key}
            for r in rows}
    got = _events(run_dir / TB_DIR)
    assert sorted(got) == sorted(want) == [int(r[key]) for r in rows]
    for step, cells in want.items():
        assert sorted(got[step]) == sorted(cells), step
        for column, value in cells.items():
            np.testing.assert_allclose(got[step][column], value, rtol=1e-6, err_msg=column)
    return rows


def test_columns_map_to_runs_and_tags_and_back():
    """Seeds and methods become TensorBoard runs under the metric's own tag, so one chart
    overlays them; the mapping inverts."""
    places = {"x": ("", "x"), "x_std": ("", "x_std"), "x/s1": ("s1", "x"),
              "dcsl:loss": ("dcsl", "loss"), "dcsl:loss/s12": ("dcsl/s12", "loss"),
              "steps_per_s": ("", "steps_per_s"), "q/mean": ("", "q/mean")}
    for column, place in places.items():
        assert tb_place(column) == place
        assert tb_column(*place) == column


def test_events_equal_metrics_csv(tmp_path):
    run(_stage(), tmp_path / "run", progress=False)
    rows = _assert_events_are_the_csv(tmp_path / "run")
    assert len(rows) == 6 and {"x/s1", "dcsl:loss/s0", "relabel_mean"} <= set(rows[0])
    runs = sorted(p.parent.relative_to(tmp_path / "run" / TB_DIR).as_posix()
                  for p in (tmp_path / "run" / TB_DIR).rglob("events.out.tfevents.*"))
    assert runs == [".", "dcsl", "dcsl/s0", "s0", "s1", "spirl"]


def test_a_resumed_run_writes_each_step_once(tmp_path):
    """Killed after 3 rows with its newest checkpoint at 2 (a kill before the save): the
    resume drops row 3 from metrics.csv and the events alike, and reruns it."""
    cut = tmp_path / "cut"

    def kill(count, state):
        if count == 3:
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        run(_stage(), cut, progress=False, on_chunk=kill)
    shutil.rmtree(cut / "checkpoints" / "3")               # the save a hard kill never made
    assert sorted(_events(cut / TB_DIR)) == [1, 2, 3]
    for path in (cut / TB_DIR).rglob("events.out.tfevents.*"):
        path.rename(path.with_name(path.name + ".earlier"))   # no name clash within a second
    run(_stage(), cut, resume=True, progress=False)
    rows = _assert_events_are_the_csv(cut)
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4, 5, 6]


def test_a_failing_writer_warns_once_and_the_run_goes_on(tmp_path, monkeypatch):
    import tensorboardX.event_file_writer as tbx

    def broken(*args, **kwargs):
        raise OSError("no space left on device")
    monkeypatch.setattr(tbx, "EventsWriter", broken)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run(_stage(), tmp_path / "run", progress=False)
    ours = [w for w in caught if "TensorBoard" in str(w.message)]
    assert len(ours) == 1 and "no space left on device" in str(ours[0].message)
    with (tmp_path / "run" / "metrics.csv").open() as f:
        assert len(list(csv.DictReader(f))) == 6
