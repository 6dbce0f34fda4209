"""A run's metrics as TensorBoard event files (`<run>/tb/`), a view of metrics.csv: a
sweep's seeds and a population's methods are TensorBoard runs under the metric's tag, so
one chart overlays them. Written with tensorboardX (no TensorFlow); a failing writer
warns once and the run goes on. The runner (runner.py) drives it."""
from __future__ import annotations

import re
import shutil
import time
import warnings
from pathlib import Path

SEP = ":"   # between a group's name and its metrics column (a row's methods, variants)
TB_DIR = "tb"   # a run's TensorBoard event files, beside its metrics.csv
_SEED_COLUMN = re.compile(r"(.+)/(s\d+)")


def tb_place(column: str) -> tuple[str, str]:
    """(TensorBoard run, tag) of a metrics.csv column: a population's `<name>:<key>` goes to
    run `<name>`, a sweep's `<key>/s<k>` to run `s<k>` (both: `<name>/s<k>`), under tag
    `<key>`; every other column to the run's own folder (run "") under its own name.
    TensorBoard draws one chart per tag and overlays its runs on it, so `tensorboard
    --logdir runs/` puts every seed and method of a metric on one chart (tags of one name
    would each get a chart of their own). The inverse is :func:`tb_column`."""
    group, sep, key = column.partition(SEP)
    if not sep or not group or not key:
        group, key = "", column
    seed = _SEED_COLUMN.fullmatch(key)
    if seed:
        key = seed.group(1)
    group = group.replace("/", "_").replace("\\", "_")
    if group in (".", ".."):
        group = "_" + group
    return "/".join(p for p in (group, seed and seed.group(2)) if p), key


def tb_column(run: str, tag: str) -> str:
    """The metrics.csv column of TensorBoard (run, tag): the inverse of :func:`tb_place`."""
    *group, last = run.split("/") if run else [""]
    if not re.fullmatch(r"s\d+", last):
        group, last = [*group, last], ""
    group = "/".join(g for g in group if g)
    return (f"{group}{SEP}" if group else "") + tag + (f"/{last}" if last else "")


class Events:
    """The metrics rows as TensorBoard event files under `folder`: one event per row and
    run (:func:`tb_place`) at step = the row's `key` column (the unit count), each
    numeric cell a float32 scalar. Written with tensorboardX's synchronous EventsWriter
    (no TensorFlow, no background thread; tensorboardX's SummaryWriter queues events on a
    thread, so a flush would not mean they are on disk) and flushed at every row.

    A rewrite (:meth:`rewrite`, on resume) stamps the rows it writes again with its own
    wall time. The event files are a view of metrics.csv and never stop a run: when anything fails
    (tensorboardX missing, a full disk) one warning says so and the events stop there,
    while the CSV goes on."""

    def __init__(self, folder: Path, key: str):
        self.folder, self.key = Path(folder), key
        self.writers: dict = {}
        self.failed = False

    def rewrite(self, rows: list) -> None:
        """Start the event files anew from `rows` (what the CSV holds on resume)."""
        self.close()
        self._guard(lambda: shutil.rmtree(self.folder) if self.folder.exists() else None)
        self.write(rows)

    def write(self, rows: list) -> None:
        self._guard(lambda: self._write(rows))

    def _write(self, rows: list) -> None:
        from tensorboardX.proto.event_pb2 import Event     # here: importing it costs ~0.5 s
        from tensorboardX.proto.summary_pb2 import Summary
        for row in rows:
            step, by_run = int(float(row[self.key])), {}
            for column, value in row.items():
                try:
                    value = float(value)
                except (TypeError, ValueError):
                    continue
                if column != self.key:
                    run, tag = tb_place(column)
                    by_run.setdefault(run, []).append(Summary.Value(tag=tag,
                                                                    simple_value=value))
            now = time.time()
            for run, values in by_run.items():
                writer = self._writer(run)
                writer.write_event(Event(wall_time=now, step=step,
                                         summary=Summary(value=values)))
                writer.flush()

    def _writer(self, run: str):
        if run not in self.writers:
            from tensorboardX.event_file_writer import EventsWriter
            folder = self.folder / run
            folder.mkdir(parents=True, exist_ok=True)
            self.writers[run] = EventsWriter(str(folder / "events"))
        return self.writers[run]

    def close(self) -> None:
        writers, self.writers = self.writers, {}
        for writer in writers.values():
            if self.failed:       # already warned: only let go of the files
                try:
                    writer.close()
                except Exception:
                    pass
            else:
                self._guard(writer.close)

    def _guard(self, fn) -> None:
        if self.failed:
            return
        try:
            fn()
        except Exception as err:
            self.failed = True
            warnings.warn(f"{self.folder}: TensorBoard event files stopped "
                          f"({type(err).__name__}: {err}); metrics.csv goes on", stacklevel=4)
