"""The generators' process pool (dcsl_jax.data.generate.pool): job order, one worker object
per process, progress callbacks, the same results in process and over spawned workers."""
import functools
import os

from dcsl_jax.data.generate.pool import run_episodes, worker_count


def _make_worker(tag):
    return {"tag": tag, "pid": os.getpid(), "jobs": 0}


def _run(worker, job):
    worker["jobs"] += 1          # the same object for every job of this process
    return job * job, worker["tag"], worker["pid"], worker["jobs"]


def _check(processes):
    seen = []
    out = run_episodes(_run, range(7), processes=processes,
                       make_worker=functools.partial(_make_worker, "w"), on_result=seen.append)
    assert [r[0] for r in out] == [j * j for j in range(7)]          # job order
    assert sorted(seen) == sorted(out) and all(r[1] == "w" for r in out)
    pids = {r[2] for r in out}
    # each process built its worker once: its job counter ran 1..k over its own jobs
    for pid in pids:
        assert sorted(r[3] for r in out if r[2] == pid) == list(
            range(1, sum(r[2] == pid for r in out) + 1))
    return pids


def test_in_process_and_spawned_workers():
    assert _check(1) == {os.getpid()}
    pids = _check(2)
    assert os.getpid() not in pids and 1 <= len(pids) <= 2


def test_worker_count():
    assert worker_count(3, 100) == 3
    assert worker_count(None, 1) == 1 and worker_count(None, 0) == 1
    assert worker_count(None, 10_000) == (os.cpu_count() or 1)
