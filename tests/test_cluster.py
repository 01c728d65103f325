"""Closed-loop runs on a Dask cluster give the same numbers as on local processes; local workers run one BLAS thread;
a worker that dies or a task that fails stops the run with its error, the other tasks stopped, never waited for; an
interrupted run resumes from its journal.

The stages and the models are imported where a test needs them: the spawned workers of the other tests import this
module to find their task functions, and so load no torch or python-control (3-4 s of CPU each)."""
import os

import numpy as np
import pytest

from kmpc.study.cluster import SCHEDULER_VAR, run_tasks, scheduler_address


def tasks():
    from kmpc.nmpc import PredictionModel
    from kmpc.study import stages
    from kmpc.systems import make_system

    system = make_system("pendulum")
    models = {n: PredictionModel(n, n) for n in ("nominal", "true")}
    return [("pendulum", system.config, n, m, [0, stages.STAGE["closed_loop"], i], 0.3)
            for n, m in models.items() for i in range(2)]


def test_a_local_dask_cluster_and_the_local_pool_agree():
    from kmpc.study import stages

    distributed = pytest.importorskip("distributed")
    local = run_tasks(stages._worker, tasks(), processes=2)
    hash_seed = os.environ.get("PYTHONHASHSEED")  # distributed sets it for its workers, and leaves it set here
    try:
        with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                      dashboard_address=None) as cl, distributed.Client(cl) as client:
            remote = run_tasks(stages._worker, tasks(), scheduler=client)
    finally:
        if hash_seed is None:  # as before: the later processes of this worker start with their own hash seeds
            os.environ.pop("PYTHONHASHSEED", None)
        else:
            os.environ["PYTHONHASHSEED"] = hash_seed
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


def _counted(args):
    """``i * i``, a file for each time it ran; fails while a file ``fail_<i>`` exists (the task's arguments stay the
    same)."""
    i, tag, folder = args
    (folder / f"ran_{i}_{len(list(folder.glob(f'ran_{i}_*')))}").write_text("")
    if (folder / f"fail_{i}").exists():
        raise ValueError(f"task {i} failed")
    return i * i


def test_in_a_journal_an_interrupted_run_resumes_with_the_tasks_it_had_ended(tmp_path, monkeypatch):
    from kmpc.study.cluster import journal

    monkeypatch.delenv(SCHEDULER_VAR, raising=False)
    runs, book = tmp_path / "runs", tmp_path / "book"
    runs.mkdir()
    ran = lambda: sorted(p.name for p in runs.iterdir())
    (runs / "fail_2").write_text("")
    with journal(book), pytest.raises(ValueError, match="task 2 failed"):  # one worker: tasks 0 and 1 end first
        run_tasks(_counted, [(i, None, runs) for i in range(4)], processes=1)
    (runs / "fail_2").unlink()
    assert len(list(book.glob("0_*.pkl"))) >= 2
    before = set(ran())
    seen = []
    with journal(book):
        out = run_tasks(_counted, [(i, None, runs) for i in range(4)], processes=1)
        # a later call in the same journal has its own files
        assert run_tasks(_counted, [(5, None, runs)], processes=1) == [25]
    assert out == [0, 1, 4, 9]
    assert "ran_0_1" not in ran() and "ran_1_1" not in ran()  # tasks 0 and 1 were taken from the journal
    assert "ran_2_1" in ran()  # the failed task ran again
    # the journal keys the tasks' arguments: other arguments run again, and so does a damaged file
    with journal(book):
        assert run_tasks(_counted, [(0, "other", runs)], processes=1) == [0]
    assert "ran_0_1" in ran()
    for p in book.glob("0_*.pkl"):
        p.write_bytes(b"not a pickle")
    count = lambda: [len(list(runs.glob(f"ran_{i}_*"))) for i in range(4)]
    counts = count()
    with journal(book):
        assert run_tasks(_counted, [(i, None, runs) for i in range(4)], each=seen.append, processes=1) == [0, 1, 4, 9]
    assert sorted(seen) == [0, 1, 4, 9] and count() == [n + 1 for n in counts], "every damaged task ran again"
    assert before <= set(ran())
    # outside a journal nothing is kept or taken
    n = len(list(book.iterdir()))
    assert run_tasks(_counted, [(i, None, runs) for i in range(2)], processes=1) == [0, 1]
    assert len(list(book.iterdir())) == n


def _task_names(_):
    from kmpc.study import stages
    from kmpc.study.cluster import _Book, journal

    with journal("unused"):
        return _Book.open(stages._worker, tasks()).names


def test_a_journal_names_the_closed_loop_tasks_the_same_in_every_process(monkeypatch):
    """The names digest the pickled tasks: a process with another hash seed must find an earlier process's files."""
    monkeypatch.delenv(SCHEDULER_VAR, raising=False)
    here = _task_names(None)
    monkeypatch.setenv("PYTHONHASHSEED", "12345")
    assert run_tasks(_task_names, [0], processes=1) == [here]


def test_a_stage_journals_its_tasks_and_removes_the_journal_once_it_is_stored(tmp_path, monkeypatch):
    from types import SimpleNamespace

    from kmpc.study import stages

    monkeypatch.delenv(SCHEDULER_VAR, raising=False)
    runs, path = tmp_path / "runs", tmp_path / "cache" / "toy_stage.key.pkl"
    runs.mkdir()
    monkeypatch.setattr(stages, "cache_path", lambda *a: path)
    system = SimpleNamespace(name="toy")
    make = lambda: run_tasks(_counted, [(i, None, runs) for i in range(3)], processes=1)
    (runs / "fail_1").write_text("")
    with pytest.raises(ValueError, match="task 1 failed"):
        stages._cached(None, system, "stage", make)
    assert any(path.with_suffix(".partial").glob("0_0_*.pkl")) and not path.exists()
    (runs / "fail_1").unlink()
    assert stages._cached(None, system, "stage", make) == [0, 1, 4]
    assert not (runs / "ran_0_1").exists()  # taken from the journal
    assert path.exists() and not path.with_suffix(".partial").exists()


LOCKED = """import sys
from kmpc.study.cluster import alone
with alone(sys.argv[1]):
    print("inside", flush=True)
"""


def test_alone_holds_a_second_process_until_the_first_has_left(tmp_path):
    """A process that enters ``alone`` with a file another holds says so, and waits: it gets in only once the holder
    has left (no clock decides: it cannot get in while the lock is held)."""
    import subprocess
    import sys

    from kmpc.study.cluster import alone

    lock = tmp_path / "cache" / "toy_stage.key.lock"
    with alone(lock):
        child = subprocess.Popen([sys.executable, "-c", LOCKED, str(lock)], stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True)
        said = child.stderr.readline()  # blocks until the child has found the lock held
        assert f"another process (pid {os.getpid()}) is making toy_stage.key; waiting for it" in said, said
        assert child.poll() is None, "the child went on while the lock was held"
    out, err = child.communicate(timeout=60)
    assert child.returncode == 0 and out == "inside\n", err
    assert not lock.exists(), "the holder removes its lock file as it leaves"
    with alone(lock):  # a holder that ended left no lock behind
        assert lock.read_text() == str(os.getpid())
    (tmp_path / "a file").write_text("")
    with alone(tmp_path / "a file" / "x.lock"):  # a folder it cannot make or write: nothing is locked, nothing raised
        pass


def test_two_makers_of_one_stage_entry_compute_it_once(tmp_path, monkeypatch, capsys):
    """Two threads ask for one stage entry at once (an flock belongs to an open file, and each thread opens the lock
    file itself, so they exclude each other as two processes do): the one that came second waits for the first and is
    served its value; make() runs once."""
    import threading
    import time
    from types import SimpleNamespace

    from kmpc.study import stages

    path = tmp_path / "cache" / "toy_stage.key.pkl"
    monkeypatch.setattr(stages, "cache_path", lambda *a: path)
    started, release, calls, values = threading.Event(), threading.Event(), [], []

    def make():
        calls.append(threading.current_thread().name)
        started.set()
        release.wait(60)
        return 42

    ask = lambda: values.append(stages._cached(None, SimpleNamespace(name="toy"), "stage", make))
    first = threading.Thread(target=ask, name="first")
    first.start()
    started.wait(60)
    second = threading.Thread(target=ask, name="second")
    second.start()
    said = ""
    for _ in range(600):  # until the second says it waits (or, were nothing locked, has entered make itself)
        said += capsys.readouterr().err
        if "is making toy_stage.key; waiting for it" in said or len(calls) > 1:
            break
        time.sleep(0.1)
    release.set()
    first.join(60), second.join(60)
    assert values == [42, 42] and calls == ["first"], (calls, said)


def test_alone_goes_on_unlocked_where_the_file_system_has_no_locks(tmp_path, monkeypatch):
    """A file system without locks (flock fails with ENOLCK): the body runs, nothing raised, the file left alone."""
    import errno

    from kmpc.study import cluster

    def no_locks(fd, op):
        raise OSError(errno.ENOLCK, "No locks available")
    monkeypatch.setattr(cluster.fcntl, "flock", no_locks)
    lock, ran = tmp_path / "toy_stage.key.lock", []
    with cluster.alone(lock):
        ran.append(True)
    assert ran == [True] and lock.exists(), "not locked, so not its file to remove"


def test_after_a_holder_that_failed_one_maker_at_a_time_still(tmp_path, capsys):
    """A holder whose make() raises removes its lock file as it leaves; the waiter it lets in must lock the file
    under that name, so that a newcomer waits for it instead of making the same entry beside it."""
    import threading
    import time

    from kmpc.study.cluster import alone

    lock = tmp_path / "toy_stage.key.lock"
    inside, most, said = set(), [0], [""]
    held, fail, w_in, w_go = (threading.Event() for _ in range(4))

    def until(what):
        for _ in range(600):
            said[0] += capsys.readouterr().err
            if what():
                return
            time.sleep(0.05)
        raise AssertionError(f"timed out; stderr: {said[0]!r}")

    def holder():
        try:
            with alone(lock):
                held.set()
                fail.wait(60)
                raise RuntimeError("make() failed")
        except RuntimeError:
            pass

    def maker(name, entered, go):
        with alone(lock):
            inside.add(name)
            most[0] = max(most[0], len(inside))
            entered.set()
            go.wait(60)
            inside.discard(name)

    a = threading.Thread(target=holder)
    a.start()
    held.wait(60)
    w = threading.Thread(target=maker, args=("W", w_in, w_go))
    w.start()
    until(lambda: said[0].count("waiting for it") == 1)  # W waits on the holder's file
    fail.set()
    a.join(60)
    w_in.wait(60)  # W is in, on a file its holder removed
    n_in, n_go = threading.Event(), threading.Event()
    n = threading.Thread(target=maker, args=("N", n_in, n_go))
    n.start()
    until(lambda: said[0].count("waiting for it") == 2 or n_in.is_set())
    assert not n_in.is_set() and most[0] == 1, "a newcomer got in beside the waiter the failed holder let in"
    w_go.set(), n_go.set()
    w.join(60), n.join(60)
    assert most[0] == 1 and n_in.is_set() and not lock.exists()


def test_a_thread_that_asks_for_the_entry_it_is_making_is_told_so(tmp_path):
    from kmpc.study.cluster import alone

    lock = tmp_path / "toy_stage.key.lock"
    with alone(lock):
        with pytest.raises(RuntimeError, match="asks for the entry it is making"):
            with alone(lock):
                pass
    with alone(lock):  # and the lock is free again
        pass


def test_a_killed_holders_lock_file_is_taken_over_without_waiting(tmp_path, capsys):
    """A run killed while it made an entry leaves its lock file but no lock (the system released it): the next maker
    gets in at once, with no word of waiting, and removes the file as it leaves."""
    from kmpc.study.cluster import alone

    lock = tmp_path / "toy_stage.key.lock"
    lock.write_text("999999")  # what a killed holder leaves
    with alone(lock):
        assert lock.read_text() == str(os.getpid())
    assert "waiting" not in capsys.readouterr().err and not lock.exists()


# a script without `if __name__ == "__main__":` that makes a stage entry whose make() runs tasks in local workers:
# each spawned worker imports the script again before it takes a task, and asks for the entry its parent is making
UNGUARDED = """
import math, pathlib, sys
from kmpc.study.cluster import alone, run_tasks
with alone(pathlib.Path(sys.argv[1])):
    print(run_tasks(math.sqrt, [4.0, 9.0], processes=1))
"""
# the same with the work under the main guard, and at the top level only what a worker may do while it starts: enter
# (and leave) another entry's lock, as reading a stored stage does
GUARDED = """
import math, pathlib, sys
from kmpc.study.cluster import alone, run_tasks
with alone(pathlib.Path(sys.argv[1]).with_name("other_stage.key.lock")):
    pass
if __name__ == "__main__":
    with alone(pathlib.Path(sys.argv[1])):
        print(run_tasks(math.sqrt, [4.0, 9.0], processes=1))
"""


def _script(tmp_path, text):
    import subprocess
    import sys

    script = tmp_path / "script.py"
    script.write_text(text)
    env = {k: v for k, v in os.environ.items() if k != SCHEDULER_VAR} | dict(KMPC_PROGRESS="0")
    try:
        return subprocess.run([sys.executable, str(script), str(tmp_path / "toy_stage.key.lock")], cwd=tmp_path,
                              env=env, capture_output=True, text=True, timeout=120)
    except subprocess.TimeoutExpired:
        pytest.fail("the script's worker waited for the lock its parent holds")


def test_a_script_that_makes_a_stage_at_its_top_level_is_told_so_and_never_waits_for_ever(tmp_path):
    out = _script(tmp_path, UNGUARDED)
    assert out.returncode != 0, out.stdout
    assert 'if __name__ == "__main__":' in out.stderr and "while it starts, would wait" in out.stderr, out.stderr
    assert "died before its task ended" in out.stderr and "No worker was killed: one ended with an error" \
        in out.stderr, "the parent says that its worker failed, and that it was not killed"
    out = _script(tmp_path, GUARDED)
    assert out.returncode == 0 and out.stdout.strip() == "[2.0, 3.0]", out.stderr


def _pid(what):
    """The worker's process id (fails for ``"fail"``)."""
    if what == "fail":
        raise ValueError("this task failed")
    return os.getpid()


def test_a_journals_calls_share_their_workers_which_end_with_it_and_a_failed_call_leaves_none(tmp_path, monkeypatch):
    """A stage's calls of run_tasks (the closed loop's compile, then its runs) share their workers: each worker imports
    the stages once, not once a call; the workers end with the journal. Outside a journal each call has its own; a
    call whose task fails stops its workers, and the journal's next call starts new ones."""
    from kmpc.course.kernel import _running
    from kmpc.study.cluster import journal

    monkeypatch.delenv(SCHEDULER_VAR, raising=False)
    apart = [run_tasks(_pid, [0], processes=1)[0] for _ in range(2)]
    assert apart[0] != apart[1] and not any(map(_running, apart)), "outside a journal: a worker per call, gone after"
    with journal(tmp_path / "j"):
        first = run_tasks(_pid, [0, 1, 2], processes=2)
        second = run_tasks(_pid, [3, 4, 5], processes=2)
        assert len(set(first + second)) <= 2, "the second call ran in the first call's workers"
        assert all(map(_running, set(first))), "the journal keeps its workers while it is open"
        with pytest.raises(ValueError, match="this task failed"):
            run_tasks(_pid, ["fail"], processes=2)
        assert not any(map(_running, set(first))), "a failed call stops its workers"
        third = run_tasks(_pid, [6], processes=2)
        assert not set(third) & set(first), "the journal's next call starts new workers"
    assert not any(map(_running, set(first + third))), "the workers end with the journal"


def _nested(folder):
    """Pids of a journal's calls around a nested journal's call (a stage made inside another's make())."""
    from kmpc.study.cluster import journal

    with journal(folder / "outer"):
        before = run_tasks(_pid, [0], processes=1)
        with journal(folder / "inner"):
            inner = run_tasks(_pid, [1], processes=1)
        after = run_tasks(_pid, [2], processes=1)
    return before + inner + after


def test_a_nested_journal_uses_the_outer_ones_workers_and_threads_have_their_own(tmp_path, monkeypatch):
    """A stage made inside another's make() runs in the outer stage's workers and leaves them running; two threads
    that make stages at once have their own journals and workers: one's failure stops none of the other's."""
    import threading

    from kmpc.course.kernel import _running
    from kmpc.study.cluster import journal

    monkeypatch.delenv(SCHEDULER_VAR, raising=False)
    pids = _nested(tmp_path)
    assert len(set(pids)) == 1, "the inner journal ran in the outer one's worker and did not stop it"
    assert not _running(pids[0])

    failing_started, other = threading.Event(), {}

    def fails():
        with journal(tmp_path / "a"):
            run_tasks(_pid, [0], processes=1)
            failing_started.set()
            with pytest.raises(ValueError):
                run_tasks(_pid, ["fail"], processes=1)

    def works():
        with journal(tmp_path / "b"):
            failing_started.wait(60)
            other["pids"] = run_tasks(_pid, [0, 1], processes=1) + run_tasks(_pid, [2], processes=1)
    threads = [threading.Thread(target=fails), threading.Thread(target=works)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert len(set(other["pids"])) == 1, "the other thread's stage kept its own worker"
    calls = lambda folder: sorted(f.name.split("_")[:2] for f in (tmp_path / folder).glob("*.pkl"))
    assert calls("a") == [["0", "0"]] and calls("b") == [["0", "0"], ["0", "1"], ["1", "0"]], \
        "each thread's tasks are kept in its own journal"


def test_a_shared_worker_that_dies_while_idle_is_replaced(tmp_path, monkeypatch):
    """A journal's worker killed between two calls (a signal, the out-of-memory killer): the next call starts new
    workers instead of failing at once."""
    import signal
    import time

    from kmpc.course.kernel import _running
    from kmpc.study.cluster import journal

    monkeypatch.delenv(SCHEDULER_VAR, raising=False)
    with journal(tmp_path / "j"):
        (first,) = run_tasks(_pid, [0], processes=1)
        os.kill(first, signal.SIGKILL)
        for _ in range(200):  # the executor's own thread notices the dead worker
            if not _running(first):
                break
            time.sleep(0.05)
        (second,) = run_tasks(_pid, [1], processes=1)
    assert second != first
