"""Where independent tasks run: local worker processes, or a Dask distributed cluster.

A scheduler address in ``KMPC_SCHEDULER`` (``python -m kmpc reproduce --scheduler tcp://HOST:8786``
sets it) sends the tasks to that cluster; without it they go to ``processes`` local processes.
Every task is deterministic in its arguments (its own seed, one thread), so the numbers are the
same either way; only the wall time differs.
"""
from __future__ import annotations

import fcntl
import hashlib
import multiprocessing as mp
import os
import pathlib
import pickle
import sys
import threading
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager

from ..progress import progress
from ..results import write_atomic

SCHEDULER_VAR = "KMPC_SCHEDULER"
# one BLAS/OpenMP thread per worker: two workers with the default two threads each oversubscribe two
# cores (measured: closed-loop runs 10 % faster in wall time, bitwise the same)
ONE_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
_HELD = set()  # the locks (:func:`alone`) this process holds: (path, thread)
_OPEN = threading.local()  # per thread: .journals, the open journals (:func:`journal`), innermost last: [folder,
# run_tasks calls so far]; .pools, the outermost journal's worker pools (:func:`_workers`), {processes: executor}


def _journals():
    """This thread's open journals (another thread's stage has its own)."""
    if not hasattr(_OPEN, "journals"):
        _OPEN.journals, _OPEN.pools = [], None
    return _OPEN.journals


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

    Inside :func:`journal`, each task's value is also kept on disk as it ends, and a call that finds the values of
    an earlier, interrupted call with the same tasks takes them instead of running those tasks again.

    ``scheduler``: a Dask scheduler address or a ``distributed.Client`` (default: ``$KMPC_SCHEDULER``,
    else ``processes`` local spawned processes; fork can deadlock on BLAS/torch threads).
    """
    tasks = list(tasks)
    out = [None] * len(tasks)
    book = _Book.open(fn, tasks)
    kept = book.kept if book is not None else {}
    for i, value in sorted(kept.items()):
        out[i] = value
        if each is not None:
            each(value)
    todo = [i for i in range(len(tasks)) if i not in kept]

    def ended(i, value):
        out[i] = value
        if book is not None:
            book.keep(i, value)
        if each is not None:
            each(value)
    scheduler = scheduler_address() if scheduler is None else scheduler
    if todo:
        (_local if scheduler is None else _dask)(fn, tasks, todo, processes, desc, scheduler, ended)
    return out


def _local(fn, tasks, todo, processes, desc, scheduler, ended):
    """Run ``tasks[i]`` for ``i`` in ``todo`` in ``processes`` local spawned processes, ``ended(i, value)`` as each
    ends. Inside a :func:`journal` the processes are the journal's (:func:`_workers`)."""
    count = 0
    with environment(ONE_THREAD):  # the workers start as the tasks are submitted
        shared = _OPEN.pools if _journals() else None
        pool = _workers(shared, processes)
        try:
            futures = {pool.submit(fn, tasks[i]): i for i in todo}
            for fut in progress(as_completed(futures), total=len(todo), desc=desc):
                ended(futures[fut], fut.result())
                count += 1
            if shared is None:
                pool.shutdown()
        except BrokenProcessPool as err:  # a worker killed (a signal, the out-of-memory killer): never wait
            codes = _stop(pool, shared)
            killed = any(c.startswith("-") and c != "-15" for c in codes)  # -15: the SIGTERM of _stop
            failed = any(c not in ("?", "0") and not c.startswith("-") for c in codes)
            what = "No worker was killed: one ended with an error, its traceback is above" if failed and not killed \
                else "Free memory or run fewer processes"
            raise RuntimeError(
                f"a worker process of {desc or 'the tasks'} died before its task ended, after {count} of "
                f"{len(todo)} tasks had ended (the workers' exit codes {', '.join(codes)}: a negative code is the "
                "signal that ended a worker, -9 the SIGKILL that the out-of-memory killer sends, -15 the SIGTERM "
                f"that stops the others). {what}; then run the command again (what it stored is kept)") from err
        except BaseException:  # a task's error or an interrupt: stop the other tasks instead of waiting for them
            _stop(pool, shared)
            raise


def _workers(shared, processes):
    """``processes`` spawned worker processes: new ones, or (``shared``, the outermost open journal's) the ones an
    earlier call of the same journal started. A stage's calls (e.g. the closed loop's compile, then its runs) so
    share their workers, each of which imports the stages once (torch and python-control: 3.5-4 s of CPU) instead of
    once a call. The tasks are deterministic in their arguments, so a task's value does not depend on the worker."""
    pool = (shared or {}).get(processes)
    if pool is not None and not (pool._broken or pool._shutdown_thread):  # private: a worker died while idle
        return pool
    if pool is not None:
        _stop(pool, shared)
    pool = ProcessPoolExecutor(processes, mp_context=mp.get_context("spawn"))
    if shared is not None:
        shared[processes] = pool
    return pool


def _dask(fn, tasks, todo, processes, desc, scheduler, ended):
    """Run ``tasks[i]`` for ``i`` in ``todo`` on the Dask cluster ``scheduler``, ``ended(i, value)`` as each ends."""
    from distributed import Client
    from distributed import as_completed as dask_completed

    client = scheduler if isinstance(scheduler, Client) else Client(scheduler)
    try:
        futures = client.map(fn, [tasks[i] for i in todo], pure=False)
        index = {f.key: i for i, f in zip(todo, futures)}
        for fut in progress(dask_completed(futures), total=len(todo), desc=desc + " (dask)"):
            ended(index[fut.key], fut.result())
    finally:
        if client is not scheduler:
            client.close()


@contextmanager
def alone(lock):
    """Held while this process makes what the file ``lock`` names: another process (or thread) entering ``alone``
    with the same file waits until this one has left, saying so on stderr, so that two notebooks or tests that ask
    for one stage at once compute it once. An advisory ``flock``, its file removed as its holder leaves; the system
    releases it when its holder ends, however it ends, so a killed run leaves no lock held (only its file, which the
    next holder removes, or ``python -m kmpc clean`` with its stale entry). Where the folder cannot be written (a
    read-only cache) or its file system has no locks, nothing is locked: the worst that can happen then is what
    happened before there was a lock, two processes computing the same entry and storing the same value."""
    lock = pathlib.Path(lock)
    me = (str(lock.absolute()), threading.get_ident())
    if me in _HELD:  # it would wait for itself for ever
        raise RuntimeError(f"{lock.name}: this thread asks for the entry it is making (a stage that needs itself)")
    fd = _locked(lock)
    _HELD.add(me)
    try:
        yield
    finally:
        _HELD.discard(me)
        if fd is not None:
            try:
                if os.stat(lock).st_ino == os.fstat(fd).st_ino:  # still the file this process locked
                    lock.unlink()  # whoever waits on it is let in next; a newcomer makes and locks a new file
            except OSError:
                pass
            os.close(fd)  # releases the lock


def held(lock):
    """Whether a process holds the lock file ``lock`` (:func:`alone`) now."""
    try:
        fd = os.open(lock, os.O_RDONLY)
    except OSError:  # gone meanwhile
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        return False
    except OSError:
        return True
    finally:
        os.close(fd)


def _locked(lock):
    """An open descriptor of ``lock`` that holds its ``flock`` and is the file under that name now (``None``: nothing
    could be locked). A waiter let in on a file its holder had removed meanwhile locks the one that name holds now."""
    while True:
        try:
            lock.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError:  # a read-only folder
            return None
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
                if getattr(mp.current_process(), "_inheriting", False):
                    # a spawned worker re-runs its parent's main module before it takes a task (multiprocessing's
                    # own check of this case reads the same flag); its parent, which waits for it, may be the holder
                    os.close(fd)
                    raise RuntimeError(
                        f"{lock.stem}: a worker process, while it starts, would wait for the process making this stage "
                        f"(pid {holder}), which may be its parent waiting for it: the main module, which the workers "
                        "import, computes stages at its top level. Put the script's code under "
                        "`if __name__ == \"__main__\":`")
                print(f"kmpc: another process (pid {holder}) is making {lock.stem}; waiting for it", file=sys.stderr)
                fcntl.flock(fd, fcntl.LOCK_EX)
        except OSError:  # no locks on this file system (ENOLCK)
            os.close(fd)
            return None
        try:
            current = os.stat(lock).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            current = False
        if current:
            try:
                os.ftruncate(fd, 0)
                os.pwrite(fd, str(os.getpid()).encode(), 0)
            except OSError:
                pass
            return fd
        os.close(fd)  # its holder removed it as it left (its make() failed): take the lock under that name now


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


def _stop(pool, shared=None):
    """Stop the executor ``pool`` now (and drop it from ``shared``, the journal's workers): its pending tasks
    cancelled, its worker processes terminated (killed if they outlive the request); returns the workers' exit codes
    as text ("?" where the pool's own thread reaped it first)."""
    for key in [k for k, v in (shared or {}).items() if v is pool]:
        del shared[key]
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


@contextmanager
def journal(folder):
    """Meanwhile, :func:`run_tasks` keeps each ended task's value in a file under ``folder`` and takes the values it
    finds there instead of running those tasks again, so that a long computation that is interrupted resumes where it
    stopped. A file is named by the call's place among the journal's calls, the task's place in the call and a
    digest of the function's name and the task's arguments. The caller names ``folder`` by everything else that
    decides the values (a stage's cache key: its code, parameters, profile and seed) and removes it once the whole
    result is stored.

    The outermost journal also keeps the worker processes its calls start (:func:`_workers`) until it ends."""
    journals = _journals()
    journals.append([pathlib.Path(folder), 0])
    outermost = len(journals) == 1
    if outermost:
        _OPEN.pools = {}
    try:
        yield
    finally:
        journals.pop()
        if outermost:
            pools, _OPEN.pools = list(_OPEN.pools.values()), None
            _close(pools)


def _close(pools):
    """Shut the executors ``pools`` down (their workers are idle: they end at once); an interrupt meanwhile stops the
    rest without waiting."""
    for i, pool in enumerate(pools):
        try:
            pool.shutdown()
        except BaseException:
            for rest in pools[i:]:
                _stop(rest)
            raise


class _Book:
    """One :func:`run_tasks` call's part of the innermost open :func:`journal`: the values kept, by task."""

    def __init__(self, folder, names):
        self.folder, self.names, self.kept = folder, names, {}
        for i, name in enumerate(names):
            path = folder / name
            if path.exists():
                try:
                    self.kept[i] = pickle.loads(path.read_bytes())
                except Exception as err:  # a damaged file: run that task again
                    print(f"kmpc: journal file {path} is unreadable ({type(err).__name__}: {err}); running its task "
                          "again", file=sys.stderr)

    @classmethod
    def open(cls, fn, tasks):
        """The book of this call (``None`` outside a journal)."""
        if not _journals():
            return None
        top = _journals()[-1]
        call, top[1] = top[1], top[1] + 1
        what = f"{getattr(fn, '__module__', '')}.{getattr(fn, '__qualname__', repr(fn))}"
        names = [f"{call}_{i}_{hashlib.sha256(pickle.dumps((what, t))).hexdigest()[:16]}.pkl"
                 for i, t in enumerate(tasks)]
        book = cls(top[0], names)
        if book.kept:
            print(f"kmpc: {len(book.kept)} of {len(tasks)} tasks had ended in an earlier, interrupted run; their "
                  f"values are taken from its journal {top[0].name}", file=sys.stderr)
        return book

    def keep(self, i, value):
        """Keep task ``i``'s ``value`` (written whole or not at all)."""
        self.folder.mkdir(parents=True, exist_ok=True)
        write_atomic(self.folder / self.names[i], pickle.dumps(value))
