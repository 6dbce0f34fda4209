"""The one error type of the data layer.

Every problem with a user's dataset (missing file, not HDF5, missing keys, bad lengths,
NaN/inf, wrong dims, empty) is raised as a `DatasetError` whose message always reads
"<path>: <problem>", so the CLI can print it as one line and exit non-zero without a
traceback. It subclasses ValueError so callers that catch ValueError still catch it.
"""
from __future__ import annotations

import os


class DatasetError(ValueError):
    """A dataset that cannot be used; the message is "<path>: <problem>".

    Built either as `DatasetError(path, problem)` (the data layer's own form; `.path` and
    `.problem` are then set) or, for callers that already formatted the line, as
    `DatasetError("<path>: <problem>")`.
    """

    def __init__(self, path: str | os.PathLike, problem: str | None = None):
        if problem is None:
            message = str(path)
            head, sep, tail = message.partition(": ")
            self.path, self.problem = (head, tail) if sep else ("", message)
        else:
            self.path, self.problem = str(path), problem
            message = f"{self.path}: {problem}"
        super().__init__(message)
