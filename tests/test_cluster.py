"""Closed-loop runs on a Dask cluster give the same numbers as on local processes; local workers run one BLAS thread;
a worker that dies or a task that fails stops the run with its error, the other tasks stopped, never waited for."""
import os

import numpy as np
import pytest

from kmpc.nmpc import PredictionModel
from kmpc.study import stages
from kmpc.study.cluster import SCHEDULER_VAR, run_tasks, scheduler_address
from kmpc.systems import make_system


def tasks():
    system = make_system("pendulum")
    models = {n: PredictionModel(n, n) for n in ("nominal", "true")}
    return [("pendulum", system.config, n, m, [0, stages.STAGE["closed_loop"], i], 0.3)
            for n, m in models.items() for i in range(2)]


def test_a_local_dask_cluster_and_the_local_pool_agree():
    distributed = pytest.importorskip("distributed")
    local = run_tasks(stages._worker, tasks(), processes=2)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cl, \
            distributed.Client(cl) as client:
        remote = run_tasks(stages._worker, tasks(), scheduler=client)
    assert [(n, i) for n, i, _ in local] == [(n, i) for n, i, _ in remote]
    for (_, _, a), (_, _, b) in zip(local, remote):
        assert np.array_equal(a["x"], b["x"]) and np.array_equal(a["u"], b["u"])


def test_a_bad_scheduler_address_is_a_clear_error(monkeypatch):
    monkeypatch.setenv("KMPC_SCHEDULER", "localhost")
    with pytest.raises(ValueError, match="not a scheduler address"):
        scheduler_address()


def _blas_threads(_):
    import os

    return os.environ.get("OPENBLAS_NUM_THREADS")


def test_local_workers_run_one_blas_thread_and_the_parent_keeps_its_environment(monkeypatch):
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    monkeypatch.delenv(SCHEDULER_VAR, raising=False)
    assert run_tasks(_blas_threads, [0, 1], processes=2) == ["1", "1"]
    assert "OPENBLAS_NUM_THREADS" not in os.environ


def _dies_fails_or_hangs(args):
    import os
    import signal
    import time

    what, folder = args
    while what != "hangs" and not any(folder.glob("*.pid")):  # the hanging task first, so that it has a worker
        time.sleep(0.05)
    if what == "dies":
        os.kill(os.getpid(), signal.SIGKILL)  # as the out-of-memory killer would
    if what == "fails":
        raise ValueError("this task failed")
    (folder / f"{os.getpid()}.pid").write_text("")  # a task that never ends
    while True:
        time.sleep(1)


@pytest.fixture
def hang_guard():
    """Not a bound on the outcome (a run_tasks that waits never ends: the hanging task never does), a guard for CI: a
    test that would wait forever fails after ten minutes instead (the old pool waited for a dead worker)."""
    import signal

    def stuck(*_):
        raise AssertionError("run_tasks still waits after 600 s: it waits for a task that never ends")

    old = signal.signal(signal.SIGALRM, stuck)
    signal.alarm(600)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)


@pytest.mark.parametrize("what, error", [
    ("dies", r"worker process of the tasks died before its task ended, after 0 of 3 tasks had ended \(the workers' "
             r"exit codes .*run the command again"),
    ("fails", "this task failed")])
def test_a_worker_that_dies_or_a_task_that_fails_stops_the_run_and_says_so(what, error, tmp_path, monkeypatch,
                                                                           hang_guard):
    import os

    monkeypatch.delenv(SCHEDULER_VAR, raising=False)
    exc = RuntimeError if what == "dies" else ValueError

    tasks = [("hangs", tmp_path), (what, tmp_path), ("hangs", tmp_path)]
    with pytest.raises(exc, match=error):
        run_tasks(_dies_fails_or_hangs, tasks, processes=2)
    pids = [int(p.stem) for p in tmp_path.glob("*.pid")]
    assert pids, "the hanging task ran"
    for pid in pids:  # its worker was stopped and reaped, not waited for
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
