"""Shared benchmark helpers: timing of jitted calls, result tables, JSON output."""
from __future__ import annotations

import datetime
import json
import os
import platform
import statistics
import time
from pathlib import Path

import jax
import numpy as np

from dcsl_jax.data.dataset import from_arrays


def device_name() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', d)}"


def timed(fn, *args, repeats: int = 5):
    """(first call seconds incl. compile, median seconds of `repeats` further calls, output)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return first, statistics.median(times), out


def write_results(name: str, rows: list[dict], extra: dict | None = None,
                  out_dir: Path | None = None) -> Path:
    """Print a table and write JSON to `out_dir`, else $OUT (device tool), else
    bench/results/."""
    keys = list(dict.fromkeys(k for r in rows for k in r))
    widths = {k: max(len(k), *(len(_fmt(r.get(k))) for r in rows)) for k in keys}
    print("  ".join(k.ljust(widths[k]) for k in keys))
    for r in rows:
        print("  ".join(_fmt(r.get(k)).ljust(widths[k]) for k in keys))
    out_dir = Path(out_dir or os.environ.get("OUT") or Path(__file__).parent / "results")
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{name}.json"
    meta = {"benchmark": name, "device": device_name(), "jax": jax.__version__,
            "python": platform.python_version(), "host_cpus": os.cpu_count(),
            "date": datetime.date.today().isoformat(), **(extra or {})}
    path.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    print(f"-> {path}  ({meta['device']}, jax {meta['jax']}, {meta['date']})")
    return path


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "" if v is None else str(v)


def synthetic(cfg, n: int, episode: int = 1000, seed: int = 0):
    rng = np.random.default_rng(seed)
    timeouts = (np.arange(n) % episode) == episode - 1
    obs = np.cumsum(rng.normal(scale=0.05, size=(n, cfg.data.obs_dim)), 0).astype(np.float32)
    return from_arrays(dict(observations=obs, timeouts=timeouts,
                            actions=rng.uniform(-1, 1, (n, cfg.data.action_dim)).astype(np.float32)))


# variant tokens -> Config overrides (besides unrollN = scan_unroll N)
TOKENS = {
    "flat": {"train.flat_optimizer": True},                 # flattened Adam (the default)
    "plain": {"train.flat_optimizer": False},               # per-leaf Adam
    "mlpenc": {"model.skill_encoder": "mlp"},
    "fusedlstm": {"model.fused_lstm": True},
    "fusedheads": {"model.fused_heads": True},
    "fused": {"model.fused_lstm": True, "model.fused_heads": True},
    "flatparams": {"train.flat_params": True},
    "bf16": {"train.matmul_dtype": "bfloat16"},
}


def variant_overrides(variant: str) -> dict:
    """Config overrides of a '-'-joined variant name, e.g. 'flat-fused-unroll4'."""
    out = {"train.flat_optimizer": True}
    for token in variant.split("-"):
        if token.startswith("unroll"):
            out["train.scan_unroll"] = int(token[len("unroll"):])
        elif token in TOKENS:
            out.update(TOKENS[token])
        else:
            raise SystemExit(f"unknown variant token {token!r}; known: unrollN, "
                             + ", ".join(TOKENS))
    return out
