"""One submitted notebook, executed in a fresh kernel under its time-out and graded in this process.

:func:`execute_submission` runs the notebook's code cells (the student's own ``check(...)`` calls left
out) in a kernel in the sandbox (:mod:`kmpc.course.sandbox`), re-runs it without a cell that had to be
killed, and grades what the notebook left in the kernel's namespace through :mod:`kmpc.course.rpc`;
the whole takes at most ``timeout + OVERRUN`` seconds. :func:`kmpc.course.grade.grade` calls it for
every notebook of a folder.
"""
from __future__ import annotations

import hashlib
import os
import pathlib
import re
import secrets
import shutil
import tempfile
import time

from ..profiles import ROOT
from ..study.cluster import ONE_THREAD
from . import problems, sandbox
from .grader import max_points, run_tests, zero_results
from .kernel import INTERRUPT_GRACE, REAP_TIMEOUT, START_TIMEOUT, Kernel
from .rpc import KernelNamespace, KernelStopped


def exercise_of(nb, path):
    """The exercise a notebook belongs to: its ``kmpc.exercise`` metadata, else ``E<k>`` in its file name."""
    ex = nb.metadata.get("kmpc", {}).get("exercise")
    if ex:
        return ex
    m = re.search(r"(E\d+)", pathlib.Path(path).name)
    return m.group(1) if m else None


CHECK_CALL = re.compile(r"^\s*check\(.*$", re.M)


def _graded_source(cell):
    """A code cell's text without its calls of the student's local ``check(...)`` (the grade comes
    from the grader's own run of the checks); every other line the student wrote stays."""
    return CHECK_CALL.sub("", cell["source"]).strip()


OVERRUN = 60          # seconds a submission may run past its time-out: the re-runs and the grading
RERUN_SHARE = 0.5     # of those, the share the notebook's re-runs may use (after a cell had to be killed)
# seconds an execution may take past its own limit: the interrupt's grace, the kill and the reaping
SLACK = INTERRUPT_GRACE + REAP_TIMEOUT


# the thread counts too: a grader that runs many kernels side by side (and the test suite) sets one thread each
KEPT_ENV = ("PATH", "LANG", "LC_ALL", "LC_CTYPE", "VIRTUAL_ENV", "KMPC_PROFILE", "KMPC_SEED", *ONE_THREAD)


def _kernel_env(home, tmp, package, data):
    """The kernel's environment: the interpreter's and the profile's variables, its own HOME and TMPDIR
    (``tmp``), the package copy first on the path (``package``), the grader's stage data (``data``)."""
    env = {k: os.environ[k] for k in KEPT_ENV if k in os.environ}
    if data:
        env[problems.COURSE_DATA_VAR] = str(data)
    return dict(env, HOME=str(home), TMPDIR=str(tmp), MPLCONFIGDIR=str(home / ".matplotlib"),
                PYTHONPATH=str(package), PYTHONNOUSERSITE="1", KMPC_PROGRESS="0", MPLBACKEND="Agg")


def remove_folder(folder):
    """Remove ``folder`` and everything in it, whatever a kernel left there (never raises)."""
    for _ in range(3):
        shutil.rmtree(folder, ignore_errors=True)
        if not os.path.lexists(folder):
            return
        time.sleep(0.2)


def _compiled_models():
    """The compiled models this process holds (``build/casadi/*.so``): a kernel may load them (read-only),
    so that it need not compile them again."""
    folder = ROOT / "build" / "casadi"
    return sorted(folder.glob("*.so")) if folder.is_dir() else []


def blank_row(path, status, *errors):
    """A row of the reports for the file ``path``, no test graded yet."""
    return dict(file=str(path), exercise=None, points=0.0, max_points=0.0, seconds=0.0, status=status,
                tests=[], errors=list(errors))


def _read_notebook(path, content, row):
    """``(notebook, bytes)`` of the submission (``content``, else the file ``path``), its SHA-256 noted in
    ``row``; ``(None, None)`` where it is not a notebook at all (the row then says so)."""
    import nbformat

    try:
        content = path.read_bytes() if content is None else content
        row["sha256"] = hashlib.sha256(content).hexdigest()
        return nbformat.reads(content.decode("utf-8"), as_version=4), content
    except Exception as err:  # not a notebook at all
        row.update(status="unreadable", errors=[f"cannot read the notebook: {type(err).__name__}: {str(err)[:200]}"])
        return None, None


def _trusted_folder(private, name, content, package, data):
    """``(work, env)`` of a kernel without the sandbox: it works in a folder of this process's, under
    ``private``, that holds the notebook (``name``, ``content``)."""
    home = private / "home"
    work = home / "work"
    for d in (work, home / "tmp"):
        d.mkdir(parents=True)
    (work / name).write_bytes(content)
    return work, _kernel_env(home, home / "tmp", package, data)


def _sandbox_for(private, name, content, sockets, package, data, slot):
    """The sandbox (not prepared yet) of a kernel that reads the notebook (``name``, ``content``) from a
    copy under ``private`` and runs under the user id of ``slot``."""
    copy = private / "notebook" / name
    copy.parent.mkdir()
    copy.write_bytes(content)
    os.chmod(copy.parent, 0o755)
    os.chmod(copy, 0o644)
    return sandbox.Sandbox(sockets=sockets, package=package, data=data, uid=sandbox.uid_for(slot),
                           notebook=copy, compiled=_compiled_models())


def execute_submission(path, timeout=600, context=None, content=None, slot=0):
    """Run one submitted notebook in a fresh ``python3`` kernel and grade what it left in its namespace.

    The kernel runs in the sandbox (:mod:`kmpc.course.sandbox`) unless ``context['trusted']``, and imports
    the package with the exercise's steps withheld (``context['packages'][exercise]``). The student's
    calls of its local ``check`` are left out; the checks run in this process on what the kernel answers
    (plain data: see :mod:`kmpc.course.rpc`). Every cell runs even after an error, within what is left
    of ``timeout`` seconds, so a notebook that fails part-way still scores the tests that pass. A cell that
    does not stop at the time-out is killed with its kernel, and the notebook runs again without it. The
    whole takes at most ``timeout + OVERRUN`` seconds. Returns a result dict.
    """
    path = pathlib.Path(path)
    t0 = time.time()
    row = blank_row(path, "ok")
    context = context or {}
    nb, content = _read_notebook(path, content, row)
    if nb is None:
        return row
    ex, most = exercise_of(nb, path), max_points()
    if ex is None or ex not in most:
        row.update(status="unknown exercise", errors=[f"no exercise ({', '.join(most)}) named in "
                                                      "the notebook's metadata or file name"])
        return row
    row.update(exercise=ex, max_points=most[ex], student_id=nb.metadata.get("kmpc", {}).get("student"),
               seed=secrets.randbelow(2 ** 31))  # the hidden inputs' seed, kept to reproduce the grade
    private = pathlib.Path(tempfile.mkdtemp(prefix="kmpc-grade-"))  # 0700: the grader's alone
    box = None
    try:
        package = pathlib.Path(context["packages"][ex]) if context.get("packages") else ROOT
        data = context.get("data_dir")
        sockets = private / "sockets"
        sockets.mkdir()
        if context.get("trusted"):  # no sandbox: the kernel works in a folder of this process's
            work, env = _trusted_folder(private, path.name, content, package, data)
        else:
            box = _sandbox_for(private, path.name, content, sockets, package, data, slot)
            box.prepare()
            work = private  # the host folder the kernel's command starts in; inside, its own work folder
            env = _kernel_env(pathlib.PurePosixPath(sandbox.KERNEL_HOME), "/tmp", sandbox.PACKAGE_MOUNT,
                              data and sandbox.DATA_MOUNT)
        start = dict(env=env, sandbox=box, sockets_dir=sockets, log=private / "kernel.log")
        cells = [(i, _graded_source(c)) for i, c in enumerate(nb.cells) if c.cell_type == "code"]
        cells = [(i, src) for i, src in cells if src]
        kernel = _run_cells(cells, work, timeout, t0, row, start)
        row["tests"] = _grade_in(kernel, ex, t0 + timeout + OVERRUN - SLACK, row)
    finally:
        if box is not None:
            box.release()
        remove_folder(private)
    row["points"] = float(sum(t["points"] for t in row["tests"]))
    row["seconds"] = round(time.time() - t0, 1)
    return row


def _grade_in(kernel, ex, deadline, row):
    """The test rows of ``ex`` on the namespace the notebook left in ``kernel`` (checked in this process);
    no call into the kernel runs past ``deadline``."""
    if kernel is None:
        row["status"] = "not graded" if row["status"] == "ok" else row["status"]
        return zero_results(ex, "the grader did not run (the kernel stopped or timed out)")
    with kernel:
        try:
            ns = KernelNamespace(kernel, deadline, seed=row["seed"])
            return run_tests(ex, ns)
        except KernelStopped as err:
            row["status"] = "not graded" if row["status"] == "ok" else row["status"]
            return zero_results(ex, f"the grader did not run: {err}")


def _rerun_limit(n, cells, left, took, skipped, started):
    """The seconds cell ``n`` of ``cells`` may take in a re-run, ``left`` being what is left of the time:
    twice its time and five seconds more if it ran before, else half of what is left once the timed cells
    after it and one more re-run are paid for (all that is left where no re-run is affordable any more)."""
    i = cells[n][0]
    cost = lambda part: sum(2 * took[j] + 5 for j, _ in part if j in took and j not in skipped)
    again_cost = started + sum(took.get(j, 0.0) for j, _ in cells[:n] if j not in skipped) + INTERRUPT_GRACE + 1
    spare = left - cost(cells[n + 1:]) - again_cost  # what is left once one more re-run is paid for
    if i in took:
        cap = 2 * took[i] + 5
    else:  # half of the spare time; where no re-run is affordable any more, all there is
        cap = 0.5 * spare if spare > 2 else left - cost(cells[n + 1:])
    return min(left, max(1.0, cap))


def _run_cells(cells, work, timeout, t0, row, start):
    """Execute ``cells`` (``(index, source)`` pairs) in a fresh kernel in folder ``work`` within the
    time-out (a cell still running at ``t0 + timeout - INTERRUPT_GRACE`` is interrupted, and killed if it
    does not stop). A cell that had to be killed (or killed its kernel) is left out and the notebook runs
    again in a new kernel, until ``t0 + timeout + RERUN_SHARE * OVERRUN``. In a re-run a cell that ran
    before may take twice its time and five seconds more; a cell not yet timed at most half of what is
    left once the cells after it that were timed, and one more re-run (a kernel's start, the timed cells
    before it, an interrupt's grace), are paid for (all that is left where no re-run is affordable any more):
    so a second or third hanging cell still leaves time for the others. Notes in ``row`` each cell's error, time-out or skip; returns the live kernel (or None)."""
    skipped, notes, took = [], {}, {}
    end, rerun, started = t0 + timeout - INTERRUPT_GRACE, False, 0.0
    while True:
        t_start = time.time()
        try:
            kernel = Kernel(work, **start, start_timeout=min(START_TIMEOUT, max(1.0, end - time.time())))
        except Exception as err:  # the kernel could not start
            if rerun:  # a re-run after a time-out, with too little time left to start a kernel: still a time-out
                notes = {i: note for i, note in notes.items() if i in skipped}
                _note(row, notes)
                row["errors"].append(f"the notebook's time-out of {timeout} s ran out before it could run again "
                                     f"without the skipped cells ({type(err).__name__})")
                row["status"] = "time-out"
                return None
            row["errors"].append(f"the kernel stopped: {type(err).__name__}: {str(err)[:300]}")
            row["status"] = "kernel died"
            return None
        started = max(started, time.time() - t_start)
        notes = {i: note for i, note in notes.items() if i in skipped}
        again = False
        for n, (i, source) in enumerate(cells):
            if i in skipped:
                continue
            left = end - time.time()
            if rerun:
                left = _rerun_limit(n, cells, left, took, skipped, started)
            if left <= 0.5:
                notes[i] = ("time-out", f"cell {i} not run: the time-out of {timeout} s ran out")
                continue
            t_cell = time.time()
            r = kernel.execute(source, left)
            if r["status"] in ("ok", "error"):
                took[i] = time.time() - t_cell
            if r["status"] in ("killed", "died"):
                why = ("did not stop when interrupted and was killed" if r["status"] == "killed"
                       else "stopped the kernel")
                notes[i] = ("time-out" if r["status"] == "killed" else "error",
                            f"cell {i} {why}; it was skipped and the notebook ran again without it")
                skipped.append(i)
                again = True
                break
            if r["status"] == "interrupted":
                notes[i] = ("time-out", f"cell {i} was stopped: the notebook's time-out of {timeout} s ran out")
            elif r["status"] == "error":
                notes[i] = ("error", f"cell {i} raised {r['ename']}: {r['evalue'][:300]}")
        if not again:
            break
        kernel.close()
        end, rerun = t0 + timeout + RERUN_SHARE * OVERRUN, True
    _note(row, notes)
    return kernel


def _note(row, notes):
    """Add the cells' ``notes`` (``{cell: (status, text)}``) to ``row``, in cell order: their texts to its
    errors, a time-out (else the first error) to its status."""
    for i in sorted(notes):
        status, text = notes[i]
        row["errors"].append(text)
        if row["status"] == "ok" or status == "time-out":
            row["status"] = status
