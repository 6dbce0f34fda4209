"""The spread of a result over seeds, as every summary and table reports it: the sample
standard deviation (ddof 1: the seeds are a sample of the seeds one could run) and a
percentile-bootstrap 95 % confidence interval of the mean over seeds."""
from __future__ import annotations

import numpy as np

BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0         # fixed, so a table rebuilt from the same seeds reads the same


def sample_std(values) -> float:
    """The sample standard deviation (ddof 1) of the per-seed values; 0 for a single
    seed, which has no spread to estimate."""
    values = np.asarray(values, np.float64).ravel()
    return float(values.std(ddof=1)) if values.size > 1 else 0.0


def bootstrap_ci(values, level: float = 0.95, resamples: int = BOOTSTRAP_RESAMPLES,
                 seed: int = BOOTSTRAP_SEED) -> list[float]:
    """[low, high]: the percentile bootstrap interval of the mean over seeds, from
    `resamples` draws of the seeds with replacement by a generator of fixed `seed`
    (deterministic). Seeds that all agree give a zero-width interval; with few seeds the
    interval is narrower than the true one (it cannot reach past the seeds' extremes)."""
    values = np.asarray(values, np.float64).ravel()
    draws = np.random.default_rng(seed).integers(0, values.size, (resamples, values.size))
    means = values[draws].mean(axis=1)
    tail = (1.0 - level) / 2.0
    return [float(v) for v in np.quantile(means, [tail, 1.0 - tail])]


def spread(values, ci: bool = False) -> dict:
    """{mean, std (sample), per_seed} of the per-seed values, with `ci95` (bootstrap_ci)
    where `ci`."""
    values = [float(v) for v in np.asarray(values, np.float64).ravel()]
    out = {"mean": float(np.mean(values)), "std": sample_std(values), "per_seed": values}
    if ci:
        out["ci95"] = bootstrap_ci(values)
    return out


def seed_spread(final: dict) -> dict:
    """A summary's {mean, std, per_seed[, ci95]} with std and ci95 taken afresh from its
    per-seed values (results written before the sample std and the interval carry the
    population std and no ci95); without per_seed, as it is."""
    if not final.get("per_seed"):
        return final
    return {**final, **spread(final["per_seed"], ci=True)}
