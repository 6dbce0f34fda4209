"""One process pool for the offline generators: independent, seeded episodes run over N
spawned worker processes, each with its own env, results in job order."""
from __future__ import annotations

import multiprocessing as mp
import os
from typing import Any, Callable, Sequence

_WORKER: dict = {}   # this worker process's object (its env ...), built once by _init


def _init(make_worker):
    _WORKER["worker"] = make_worker()


def _run(item):
    run, index, job = item
    return index, run(_WORKER["worker"], job)


def worker_count(processes: int | None, jobs: int) -> int:
    """``processes``, or one per CPU core but no more than there are jobs."""
    return processes or min(os.cpu_count() or 1, max(jobs, 1))


def run_episodes(run: Callable[[Any, Any], Any], jobs: Sequence, *, processes: int,
                 make_worker: Callable[[], Any],
                 on_result: Callable[[Any], None] | None = None) -> list:
    """``[run(worker, job) for job in jobs]``, in job order.

    ``processes`` > 1: that many spawned processes (fork after jax has started is unsafe),
    each building its ``worker`` (e.g. its env) once with ``make_worker()``; otherwise in
    this process, with one ``make_worker()``. ``run`` and ``make_worker`` must pickle
    (module-level functions, or ``functools.partial`` of them). ``on_result(result)`` is
    called as each job finishes, in completion order (progress bars). Jobs are seeded
    episodes, so the results do not depend on ``processes``.
    """
    jobs = list(jobs)
    results: list = [None] * len(jobs)
    if processes <= 1:
        worker = make_worker()
        for i, job in enumerate(jobs):
            results[i] = run(worker, job)
            if on_result is not None:
                on_result(results[i])
        return results
    with mp.get_context("spawn").Pool(processes, initializer=_init,
                                      initargs=(make_worker,)) as pool:
        for i, result in pool.imap_unordered(_run, [(run, i, job) for i, job in enumerate(jobs)]):
            results[i] = result
            if on_result is not None:
                on_result(result)
    return results


__all__ = ["run_episodes", "worker_count"]
