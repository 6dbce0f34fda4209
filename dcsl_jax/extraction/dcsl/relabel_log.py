"""relabels.jsonl: one JSON object per relabel of an extraction run.

The extraction stage (extraction/stage.py `make_stage`) calls `RelabelLog.record` after
every relabel with the device dict of `relabel.relabel_stats`; the log appends one line
(`to_record`'s docstring shows its layout) and returns a few scalars for the
metrics.csv row of that chunk (`ROW_KEYS`). On a resumed run the lines past the restored
step are dropped first, as metrics.csv's rows are, so the file always describes the run
that ends in its directory.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Optional

import jax
import numpy as np

from dcsl_jax.extraction.dcsl.relabel import QUANTILES

F_KEYS = ("pos_b", "pos_window", "neg_episode", "neg_random")
ROW_KEYS = ("f_pos_b_p50", "f_pos_window_p50", "f_neg_episode_p50", "f_neg_random_p50",
            "first_fail_p50", "frac_fail")


def _floats(x) -> list:
    return [None if not math.isfinite(v) else round(float(v), 5) for v in np.ravel(x)]


def to_record(step: int, stats: dict, cfg) -> dict:
    """The JSON object of one relabel from relabel_stats' (device or host) dict:

        {"step": 20000, "lengths": {"H_mean": .., "H_p5": .., ..., "frac_at_max": ..},
         "hist": {"H": [4, .., 30], "count": [..]},
         "f": {"quantiles": [0.05, ..], "pos_b": [..], "pos_window": [..],
               "neg_episode": [..], "neg_random": [..]},
         "first_fail": {"quantiles": [..], "alpha": [..], "frac": ..},
         "f_profile": {"alpha": [1, ..], "q25": [..], "q50": [..], "q75": [..]},
         "eps": 0.0}
    """
    s = jax.device_get(stats)
    lengths = {k: float(s[k]) for k in ("H_mean", "H_p5", "H_p50", "H_p95", "H_min", "H_max",
                                        "valid_starts", "frac_at_max", "frac_at_min")}
    profile = np.asarray(s["f_profile"])
    return {"step": int(step), "eps": float(cfg.relabel.eps), "lengths": lengths,
            "hist": {"H": list(range(cfg.relabel.delta_min, cfg.relabel.delta_max + 1)),
                     "count": [int(c) for c in np.asarray(s["hist"])]},
            "f": {"quantiles": list(QUANTILES), **{k: _floats(s[f"f_{k}"]) for k in F_KEYS}},
            "first_fail": {"quantiles": list(QUANTILES), "alpha": _floats(s["first_fail"]),
                           "frac": float(s["frac_fail"])},
            "f_profile": {"alpha": list(range(1, profile.shape[1] + 1)),
                          "q25": _floats(profile[0]), "q50": _floats(profile[1]),
                          "q75": _floats(profile[2])}}


def row_scalars(record: dict) -> dict:
    """The metrics.csv columns of a relabel chunk (medians; NaN where empty)."""
    mid = QUANTILES.index(0.5)
    nan = lambda v: float("nan") if v is None else float(v)
    out = {f"f_{k}_p50": nan(record["f"][k][mid]) for k in F_KEYS}
    out["first_fail_p50"] = nan(record["first_fail"]["alpha"][mid])
    out["frac_fail"] = record["first_fail"]["frac"]
    return out


def read_relabel_log(path) -> list[dict]:
    path = Path(path)
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


class RelabelLog:
    """The records of a run, kept in memory and (with a path) in relabels.jsonl."""

    def __init__(self, path: Optional[Path]):
        self.path = Path(path) if path is not None else None
        self.records: list[dict] = []
        self._started = False

    def start(self, step: int) -> None:
        """Called before the first chunk with the step the run starts from: keeps the
        lines of a resumed run up to that step (none for a fresh run)."""
        if self._started:
            return
        self._started = True
        if self.path is None:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)    # a sweep's seed_<s>/
        self.records = [r for r in read_relabel_log(self.path) if r["step"] <= step]
        self._write()

    def record(self, step: int, stats: dict, cfg) -> dict:
        """Append the record of a relabel at `step`; returns its metrics.csv scalars."""
        rec = to_record(step, stats, cfg)
        self.records.append(rec)
        if self.path is not None:
            with self.path.open("a") as f:
                f.write(json.dumps(rec) + "\n")
        return row_scalars(rec)

    def _write(self) -> None:
        tmp = self.path.with_suffix(".jsonl.tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in self.records))
        os.replace(tmp, self.path)


__all__ = ["RelabelLog", "read_relabel_log", "to_record", "row_scalars", "ROW_KEYS", "F_KEYS"]
