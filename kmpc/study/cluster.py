"""Where independent tasks run: local worker processes, or a Dask distributed cluster.

A scheduler address in ``KMPC_SCHEDULER`` (``python -m kmpc reproduce --scheduler tcp://HOST:8786``
sets it) sends the tasks to that cluster; without it they go to ``processes`` local processes.
Every task is deterministic in its arguments (its own seed, one thread), so the numbers are the
same either way; only the wall time differs.
"""
from __future__ import annotations

import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager

from ..progress import progress

SCHEDULER_VAR = "KMPC_SCHEDULER"
# one BLAS/OpenMP thread per worker: two workers with the default two threads each oversubscribe two
# cores (measured: closed-loop runs 10 % faster in wall time, bitwise the same)
ONE_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def scheduler_address():
    """The Dask scheduler to use (``None``: local processes)."""
    address = os.environ.get(SCHEDULER_VAR, "").strip()
    if address and "://" not in address:
        raise ValueError(f"{SCHEDULER_VAR}={address!r} is not a scheduler address: use e.g. tcp://HOST:8786")
    return address or None


def run_tasks(fn, tasks, processes=2, desc="", scheduler=None, each=None):
    """``[fn(t) for t in tasks]`` in any order of completion, returned in the order of ``tasks``.

    ``each``: called with each value as soon as its task ends (e.g. to store it), so that what is done
    survives a later task's failure or an interrupt.

    ``scheduler``: a Dask scheduler address or a ``distributed.Client`` (default: ``$KMPC_SCHEDULER``,
    else ``processes`` local spawned processes; fork can deadlock on BLAS/torch threads).
    """
    tasks = list(tasks)
    scheduler = scheduler_address() if scheduler is None else scheduler
    if scheduler is None:
        out, ended = [None] * len(tasks), 0
        with environment(ONE_THREAD):  # the workers start as the tasks are submitted
            pool = ProcessPoolExecutor(processes, mp_context=mp.get_context("spawn"))
            try:
                futures = {pool.submit(fn, t): i for i, t in enumerate(tasks)}
                for fut in progress(as_completed(futures), total=len(tasks), desc=desc):
                    out[futures[fut]] = value = fut.result()
                    ended += 1
                    if each is not None:
                        each(value)
                pool.shutdown()
            except BrokenProcessPool as err:  # a worker killed (a signal, the out-of-memory killer): never wait
                codes = _stop(pool)
                raise RuntimeError(
                    f"a worker process of {desc or 'the tasks'} died before its task ended, after {ended} of "
                    f"{len(tasks)} tasks had ended (the workers' exit codes {', '.join(codes)}: a negative code is the "
                    "signal that ended a worker, -9 the SIGKILL that the out-of-memory killer sends, -15 the SIGTERM "
                    "that stops the others). Free memory or run fewer processes, then run the command again (what "
                    "it stored is kept)") from err
            except BaseException:  # a task's error or an interrupt: stop the other tasks instead of waiting for them
                _stop(pool)
                raise
        return out
    from distributed import Client
    from distributed import as_completed as dask_completed

    client = scheduler if isinstance(scheduler, Client) else Client(scheduler)
    try:
        futures = client.map(fn, tasks, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        out = [None] * len(tasks)
        for fut in progress(dask_completed(futures), total=len(tasks), desc=desc + " (dask)"):
            out[index[fut.key]] = value = fut.result()
            if each is not None:
                each(value)
        return out
    finally:
        if client is not scheduler:
            client.close()


@contextmanager
def environment(values):
    """``os.environ`` with ``values`` set meanwhile (workers and kernels read it at start), then as it was."""
    before = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in before.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _stop(pool):
    """Stop the executor ``pool`` now: its pending tasks cancelled, its worker processes terminated (killed if they
    outlive the request); returns the workers' exit codes as text ("?" where the pool's own thread reaped it first)."""
    workers = list(pool._processes.values())  # a private attribute: on a Python that renames it this fails loudly
    pool.shutdown(wait=False, cancel_futures=True)
    for w in workers:
        if w.is_alive():
            w.terminate()
    for w in workers:
        w.join(5)
        if w.is_alive():  # a task that ignores SIGTERM
            w.kill()
            w.join()
    return ["?" if w.exitcode is None else str(w.exitcode) for w in workers]
