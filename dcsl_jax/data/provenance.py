"""Where a run's data came from, and a fingerprint of what it holds.

An extraction records `dataset_record(...)` in its config.json: the source (a file the
user named, the preset's generator with its settings and seed, or arrays handed over in
memory), the file's path and size, and a content fingerprint of the arrays training
reads. A resume compares only `dataset_identity` (the fingerprint and the size): the
same data under another path or format resumes, other data of the same size does not.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Optional

import jax
import numpy as np

from dcsl_jax.data.dataset import Dataset


def fingerprint(tree) -> str:
    """A hash of every leaf of `tree` (its path, dtype, shape and bytes): equal exactly
    when the arrays are. Leaves on a device are fetched once."""
    digest = hashlib.blake2b(digest_size=16)
    leaves, _ = jax.tree_util.tree_flatten_with_path(jax.device_get(tree))
    for path, leaf in leaves:
        a = np.ascontiguousarray(np.asarray(leaf))
        digest.update(f"{jax.tree_util.keystr(path)}:{a.dtype.str}:{a.shape};".encode())
        digest.update(a.data)
    return f"blake2b-128:{digest.hexdigest()}"


def json_fingerprint(obj) -> str:
    """A hash of a JSON-able object, key order aside (e.g. a run's config)."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"))
    return f"blake2b-128:{hashlib.blake2b(text.encode(), digest_size=16).hexdigest()}"


def dataset_fingerprint(dataset: Dataset) -> str:
    """The fingerprint of what extraction reads: observations (after the preset's
    obs_slice), actions and the episode boundaries."""
    return fingerprint({"observations": dataset.observations, "actions": dataset.actions,
                        "episode_end": dataset.episode_end})


def _file_bytes(path: Path) -> int:
    if path.is_dir():     # a Minari dataset folder
        return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
    return path.stat().st_size


def dataset_record(dataset: Dataset, path=None, generator: Optional[dict] = None) -> dict:
    """config.json's "dataset": `path` the file or Minari folder it was read from (None:
    arrays in memory); `generator` {name, episodes, seed, backend} when the preset's
    generator made that file."""
    source = "generated" if generator else "file" if path is not None else "memory"
    record = {"source": source, "transitions": int(dataset.size),
              "fingerprint": dataset_fingerprint(dataset)}
    if path is not None:
        path = Path(path)
        record.update(path=str(path.resolve()), file_bytes=_file_bytes(path))
    if generator:
        record["generator"] = dict(generator)
    return record


def dataset_identity(record: Optional[dict]) -> Optional[dict]:
    """What a resume compares of a dataset record: its size and fingerprint, not where
    it lies."""
    if record is None:
        return None
    return {k: record[k] for k in ("transitions", "fingerprint") if k in record}


__all__ = ["fingerprint", "json_fingerprint", "dataset_fingerprint", "dataset_record", "dataset_identity"]
