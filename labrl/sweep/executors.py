"""Where the trials run: one at a time in this process, or on a Dask cluster.

A task is one trial (:func:`labrl.sweep.trial.run_trial`) or one lockstep
group (:func:`labrl.sweep.trial.run_trials_lockstep`); both return rows,
which :func:`run_sequential` and :func:`run_dask` hand to ``record`` as they
come back. Dask is imported only here, when a sweep starts on it.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable, Iterator
from typing import Any

from labrl.errors import InputError
from labrl.sweep.ledger import failed_row
from labrl.sweep.plan import TrialSpec
from labrl.sweep.progress import SweepProgress
from labrl.sweep.trial import run_trials_lockstep

#: (function, its argument, the trials it runs)
Task = tuple[Callable[..., Any], Any, list[TrialSpec]]
#: Records one row; True if the trial completed.
Record = Callable[[dict[str, Any]], bool]

#: Worker settings for trials: a trial is a Python loop that releases the GIL
#: in every compiled call, and each of these periodic callbacks of the worker's
#: event loop takes it back. At their defaults (10 ms profiler, 20 ms tick, 100 ms
#: memory and 500 ms system monitors, which read /proc) a trial's thread waited
#: for the GIL in about a fifth of its samples (py-spy; docs/sweeps.md).
WORKER_QUIET = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "10s",
    "distributed.admin.system-monitor.disk": False,
    "distributed.worker.memory.monitor-interval": "1s",
}


def make_tasks(
    todo: list[TrialSpec], lockstep: int, trial_fn: Callable[[TrialSpec], dict[str, Any]]
) -> list[Task]:
    """One task per trial, or per group of up to ``lockstep`` seeds of one grid point."""
    if lockstep <= 1:
        return [(trial_fn, spec, [spec]) for spec in todo]
    by_point: dict[str, list[TrialSpec]] = {}
    for spec in todo:
        by_point.setdefault(spec.point_id, []).append(spec)
    tasks: list[Task] = []
    for group in by_point.values():
        for i in range(0, len(group), lockstep):
            chunk = group[i : i + lockstep]
            tasks.append((run_trials_lockstep, chunk, chunk))
    return tasks


def _rows_of(result: Any) -> list[dict[str, Any]]:
    return list(result) if isinstance(result, list) else [result]


def run_sequential(tasks: list[Task], record: Record, progress: SweepProgress) -> bool:
    """One task at a time in this process. Returns True if interrupted."""
    for fn, arg, specs in tasks:
        progress.set_running(len(specs))
        rows = _rows_of(fn(arg))
        progress.set_running(0)
        if any(r.get("status") == "interrupted" for r in rows):
            return True  # not recorded: the trial resumes on the next run
        for row in rows:
            progress.finished(record(row))
    return False


def worker_threads_env(workers: int) -> dict[str, str]:
    """Environment of a local worker: its share of the cores for numba's threads.

    Lockstep trials spread their updates over numba's threads; without a share,
    every worker would start one thread per core and they would contend.
    """
    return {"NUMBA_NUM_THREADS": str(max(1, (os.cpu_count() or 1) // max(1, workers)))}


@contextlib.contextmanager
def dask_client(scheduler: str | None, workers: int, retries: int) -> Iterator[Any]:
    """A Dask client, on a LocalCluster of ``workers`` processes on loopback or on
    ``scheduler``; closed (and the local cluster with it) on every path.

    Raises:
        InputError: ``scheduler`` cannot be reached.
    """
    import dask
    from distributed import Client, LocalCluster

    cluster = None
    with dask.config.set({"distributed.scheduler.allowed-failures": retries, **WORKER_QUIET}):
        if scheduler is not None:
            try:
                client = Client(scheduler, timeout="10s")
            except (OSError, TimeoutError, ValueError, TypeError) as exc:
                raise InputError(f"--scheduler {scheduler}: cannot connect: {exc}") from None
        else:
            cluster = LocalCluster(
                n_workers=workers,
                threads_per_worker=1,
                processes=True,
                host="127.0.0.1",
                dashboard_address="127.0.0.1:0",  # loopback only, any free port
                env=worker_threads_env(workers),
            )
            client = Client(cluster)
    try:
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _running(client: Any, by_key: dict[str, list[TrialSpec]]) -> int:
    """Trials running now: processing() lists the tasks handed to a worker, queued ones
    included, and a worker runs as many at a time as it has threads."""
    busy, threads = client.processing(), client.nthreads()
    return sum(
        min(sum(len(by_key[k]) for k in ks if k in by_key), threads.get(w, 1))
        for w, ks in busy.items()
    )


def run_dask(
    client: Any, tasks: list[Task], record: Record, progress: SweepProgress, retries: int
) -> None:
    """Tasks on the cluster of ``client`` (:func:`dask_client`), recorded as they finish.

    A worker that dies loses only its task, which the scheduler runs again up to
    ``retries`` times; after that its trials are recorded as failed. The tasks
    not yet finished are cancelled on every path (Ctrl-C included).
    """
    from distributed import as_completed

    futures = []
    try:
        by_key: dict[str, list[TrialSpec]] = {}
        for fn, arg, specs in tasks:
            key = f"labrl-trial-{specs[0].name}-{len(specs)}-{time.time_ns()}"
            fut = client.submit(fn, arg, key=key, retries=retries)
            by_key[fut.key] = specs
            futures.append(fut)
        ac = as_completed(futures, with_results=False)
        last_poll = 0.0
        while not ac.is_empty():
            batch = ac.next_batch(block=False)
            for fut in batch:
                specs = by_key[fut.key]
                try:
                    rows = _rows_of(fut.result())
                except Exception as exc:  # KilledWorker after the retries, or unpicklable
                    rows = [failed_row(s, f"{type(exc).__name__}: {exc}") for s in specs]
                for row in rows:
                    progress.finished(record(row))
                fut.release()
            now = time.monotonic()
            if now - last_poll > 2.0:  # an RPC to the scheduler: not in a tight loop
                with contextlib.suppress(Exception):  # the display must not stop a sweep
                    progress.set_running(_running(client, by_key))
                last_poll = now
            if not batch:
                time.sleep(0.5)
        progress.set_running(0)
    finally:
        with contextlib.suppress(Exception):
            client.cancel(futures)


__all__ = [
    "WORKER_QUIET",
    "dask_client",
    "make_tasks",
    "run_dask",
    "run_sequential",
    "worker_threads_env",
]
