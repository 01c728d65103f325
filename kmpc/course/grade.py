"""Grade submitted exercise notebooks: ``python -m kmpc grade FOLDER [--timeout S] [--jobs J] [--out DIR]
[--only PATH ...] [--review [SHEET]]``.

:func:`grade` executes every notebook under a folder, each in a fresh kernel, checks it in this
process and writes the reports of :mod:`kmpc.course.report`.
"""
from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import pathlib
import re
import secrets
import shutil
import stat
import tempfile
import time
import unittest.mock
from concurrent.futures import ProcessPoolExecutor

from ..profiles import ROOT
from . import problems, report, sandbox
from .bridge import KernelNamespace, KernelStopped
from .grader import load_checks, max_points, run_tests, zero_results
from .kernel import INTERRUPT_GRACE, REAP_TIMEOUT, START_TIMEOUT, Kernel
from .withhold import withheld_package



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


KEPT_ENV = ("PATH", "LANG", "LC_ALL", "LC_CTYPE", "VIRTUAL_ENV", "KMPC_PROFILE", "KMPC_SEED")


def _kernel_env(home, tmp, package, data):
    """The kernel's environment: the interpreter's and the profile's variables, its own HOME and TMPDIR
    (``tmp``), the package copy first on the path (``package``), the grader's stage data (``data``)."""
    env = {k: os.environ[k] for k in KEPT_ENV if k in os.environ}
    if data:
        env[problems.COURSE_DATA_VAR] = str(data)
    return dict(env, HOME=str(home), TMPDIR=str(tmp), MPLCONFIGDIR=str(home / ".matplotlib"),
                PYTHONPATH=str(package), PYTHONNOUSERSITE="1", KMPC_PROGRESS="0", MPLBACKEND="Agg")


def _remove(folder):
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


def execute_submission(path, timeout=600, context=None, content=None, slot=0):
    """Run one submitted notebook in a fresh ``python3`` kernel and grade what it left in its namespace.

    The kernel runs in the sandbox (:mod:`kmpc.course.sandbox`) unless ``context['trusted']``, and imports
    the package with the exercise's steps withheld (``context['packages'][exercise]``). The student's
    calls of its local ``check`` are left out; the checks run in this process on what the kernel answers
    (plain data: see :mod:`kmpc.course.bridge`). Every cell runs even after an error, within what is left
    of ``timeout`` seconds, so a notebook that fails part-way still scores the tests that pass. A cell that
    does not stop at the time-out is killed with its kernel, and the notebook runs again without it. The
    whole takes at most ``timeout + OVERRUN`` seconds. Returns a result dict.
    """
    import nbformat

    path = pathlib.Path(path)
    t0 = time.time()
    row = _row(path, "ok")
    context = context or {}
    try:
        content = path.read_bytes() if content is None else content
        row["sha256"] = hashlib.sha256(content).hexdigest()
        nb = nbformat.reads(content.decode("utf-8"), as_version=4)
    except Exception as err:  # not a notebook at all
        row.update(status="unreadable", errors=[f"cannot read the notebook: {type(err).__name__}: {str(err)[:200]}"])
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
            home = private / "home"
            work = home / "work"
            for d in (work, home / "tmp"):
                d.mkdir(parents=True)
            (work / path.name).write_bytes(content)
            env = _kernel_env(home, home / "tmp", package, data)
        else:
            copy = private / "notebook" / path.name
            copy.parent.mkdir()
            copy.write_bytes(content)
            os.chmod(copy.parent, 0o755)
            os.chmod(copy, 0o644)
            box = sandbox.Sandbox(sockets=sockets, package=package, data=data, uid=sandbox.uid_for(slot),
                                  notebook=copy, compiled=_compiled_models())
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
        _remove(private)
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
                cost = lambda part: sum(2 * took[j] + 5 for j, _ in part if j in took and j not in skipped)
                again_cost = started + sum(took.get(j, 0.0) for j, _ in cells[:n] if j not in skipped) + INTERRUPT_GRACE + 1
                spare = left - cost(cells[n + 1:]) - again_cost  # what is left once one more re-run is paid for
                if i in took:
                    cap = 2 * took[i] + 5
                else:  # half of the spare time; where no re-run is affordable any more, all there is
                    cap = 0.5 * spare if spare > 2 else left - cost(cells[n + 1:])
                left = min(left, max(1.0, cap))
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
    for i in sorted(notes):
        status, text = notes[i]
        row["errors"].append(text)
        if row["status"] == "ok" or status == "time-out":
            row["status"] = status
    return kernel


def submissions(folder):
    """``(notebooks, refused)``: every regular ``*.ipynb`` file under ``folder`` (recursively, no link
    followed, checkpoints left out) in a stable order, and ``[(path, why)]`` for each one that is a
    symbolic link, lies in a linked folder or is not a regular file (a FIFO, a device)."""
    folder = pathlib.Path(folder)
    found, refused = [], []
    for root, dirs, files in os.walk(folder, followlinks=False):
        dirs[:] = sorted(d for d in dirs if d != ".ipynb_checkpoints")
        for d in list(dirs):
            p = pathlib.Path(root) / d
            if p.is_symlink():
                dirs.remove(d)
                refused.append((p, "a symbolic link to a folder: hand in the notebook file itself"))
        for name in sorted(files):
            p = pathlib.Path(root) / name
            if not name.endswith(".ipynb"):
                continue
            mode = os.lstat(p).st_mode
            if stat.S_ISLNK(mode):
                refused.append((p, "a symbolic link, not a notebook: hand in the notebook file itself"))
            elif not stat.S_ISREG(mode):
                refused.append((p, "not a regular file: hand in the notebook file itself"))
            else:
                found.append(p)
    return sorted(found), sorted(refused)


def _read(path):
    """The bytes of the regular file ``path``, read without following a link (None if it is not one)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError:
        return None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            return None
        with os.fdopen(fd, "rb") as fh:
            fd = None
            return fh.read(MAX_NOTEBOOK_BYTES + 1)
    finally:
        if fd is not None:
            os.close(fd)


MAX_NOTEBOOK_BYTES = 64 * 2 ** 20


def _row(path, status, *errors):
    """A row of the reports for the file ``path``, no test graded yet."""
    return dict(file=str(path), exercise=None, points=0.0, max_points=0.0, seconds=0.0, status=status,
                tests=[], errors=list(errors))


def _safe_execute(args):
    """:func:`execute_submission`, whose own failure costs only this submission's row."""
    path, timeout, context, content, slot = args
    try:
        return execute_submission(path, timeout, context, content, slot)
    except Exception as err:  # a fault of the grader's, reported in the row instead of ending the run
        return _row(path, "grader error", f"the grader failed on this notebook: {type(err).__name__}: {str(err)[:300]}")


def grade(submissions_dir, timeout=600, jobs=1, out_dir=None, only=None, trusted=False):
    """Execute and grade every notebook under ``submissions_dir`` (or, with ``only``, those under the
    given paths, kept with the other rows of an earlier run); write the reports of
    :mod:`kmpc.course.report` in ``out_dir`` (default ``submissions_dir``) and return the rows, one
    dict per file: ``file, student, exercise, points, max_points, status, seconds, tests (per test:
    title, points, max_points, message), errors``. ``jobs > 1`` runs notebooks side by side. Each
    kernel runs in the sandbox; where it cannot run this refuses, unless ``trusted`` (then kernels run as
    this user, seeing what it sees: for work you trust only)."""
    os.environ.setdefault("KMPC_PROGRESS", "0")  # the grader's own references train quietly too
    if not trusted and not sandbox.available():
        raise SystemExit(f"cannot grade untrusted work here: the sandbox cannot run ({sandbox.problem()}). "
                         "Install bubblewrap, or grade work you trust with --trusted (its kernels then run as "
                         "you, and can read and write what you can: exercises/README.md, Isolation).")
    out_dir = pathlib.Path(out_dir or submissions_dir)
    paths, refused = submissions(submissions_dir)
    if only:
        chosen = [pathlib.Path(o).resolve() for o in only]
        full = lambda p: p.parent.resolve() / p.name  # a link itself, not its target
        pick = lambda p: any(c == full(p) or c in full(p).parents for c in chosen)
        paths, refused = [p for p in paths if pick(p)], [(p, w) for p, w in refused if pick(p)]
    if not paths and not refused:
        raise SystemExit(f"no notebooks under {' '.join(map(str, only or [submissions_dir]))}")
    contents = [_read(p) for p in paths]  # every notebook as handed in, before any of them runs
    refused += [(p, "changed into something other than a regular file while it was read")
                for p, c in zip(paths, contents) if c is None]
    refused += [(p, f"larger than {MAX_NOTEBOOK_BYTES // 2 ** 20} MB") for p, c in zip(paths, contents)
                if c is not None and len(c) > MAX_NOTEBOOK_BYTES]
    kept = [(p, c) for p, c in zip(paths, contents) if c is not None and len(c) <= MAX_NOTEBOOK_BYTES]
    run = pathlib.Path(tempfile.mkdtemp(prefix="kmpc-run-"))
    try:
        handed_in = _exercises_in(kept)
        context = dict(trusted=trusted, packages={ex: str(_package(ex, run)) for ex in handed_in})
        systems = sorted({s for ex in handed_in for s in getattr(load_checks(ex), "STAGE_DATA", ())})
        if systems:  # the stages some exercise's notebook reads, computed here, handed over as plain arrays
            data_dir = run / "data"
            data_dir.mkdir()
            prepare_data(data_dir, seed=secrets.randbelow(2 ** 31), systems=systems)
            context["data_dir"] = str(data_dir)
        _readable(run)
        tasks = [(p, timeout, context, c, k) for k, (p, c) in enumerate(kept)]
        # the checks in this process (and its workers) read the kernels' data
        with unittest.mock.patch.dict(os.environ, {problems.COURSE_DATA_VAR: context["data_dir"]}
                                      if context.get("data_dir") else {}):
            if jobs > 1 and len(tasks) > 1:
                with ProcessPoolExecutor(jobs, mp_context=mp.get_context("spawn")) as pool:
                    rows = list(pool.map(_safe_execute, tasks))
            else:
                rows = [_safe_execute(t) for t in tasks]
    finally:
        _remove(run)
    rows += [_row(p, "refused", f"not graded: {why}") for p, why in refused]
    report.assign_students(rows, submissions_dir)
    if only:
        rows = _merge(_earlier(out_dir), rows)
    report.apply_reviews(rows, out_dir)
    report.write_reports(rows, out_dir)
    return rows


def _package(exercise, run):
    """The package with ``exercise``'s steps withheld, in the run's folder ``run``, with an empty ``build/``
    where the sandbox mounts the kernel's own compiled-model cache."""
    dest = withheld_package([exercise], run / f"package-{exercise}")
    (dest / "build").mkdir()
    return dest


def _exercises_in(kept):
    """The exercises (with a check file) the notebooks ``[(path, bytes)]`` belong to, in order."""
    import nbformat

    found = set()
    for p, c in kept:
        try:
            found.add(exercise_of(nbformat.reads(c.decode("utf-8"), as_version=4), p))
        except Exception:
            continue
    known = max_points()
    return sorted(e for e in found if e in known)


def _readable(folder):
    """Everything under ``folder`` readable (not writable) by every user: a kernel under its own id reads it."""
    for root, dirs, files in os.walk(folder):
        os.chmod(root, 0o755)
        for f in files:
            os.chmod(os.path.join(root, f), 0o644)
    os.chmod(folder, 0o755)


def _earlier(out_dir):
    path = pathlib.Path(out_dir) / "grades.json"
    return json.loads(path.read_text(encoding="utf-8")) if path.exists() else []


def _merge(old, new):
    """``old`` rows with those of the files in ``new`` replaced (new files appended), in file order."""
    where = lambda r: os.path.abspath(r["file"])  # a link is its own file here, not its target's
    fresh = {where(r): r for r in new}
    kept = [r for r in old if where(r) not in fresh]
    return sorted(kept + list(fresh.values()), key=lambda r: str(r["file"]))


def review(out_dir, sheet=None):
    """Apply the filled review sheet (default ``out_dir/reviews.csv``) to the rows of the last run and
    write the reports again; no notebook runs."""
    rows = _earlier(out_dir)
    if not rows:
        raise SystemExit(f"no grades.json in {out_dir}: grade the submissions first")
    report.apply_reviews(rows, out_dir, sheet)
    report.write_reports(rows, out_dir)
    return rows


def prepare_data(folder, seed=None, systems=("pendulum",)):
    """Write the data the graded kernels read (the stages of ``systems`` that a check file's ``STAGE_DATA``
    names, plain arrays) into ``folder``, computed here; with ``seed``, each ensemble's models in an order
    drawn from it (never the committed one): the same for every submission of a run (the grader's checks
    read these very files), other in every run."""
    import numpy as np

    from ..systems import make_system
    rng = np.random.default_rng(seed)
    for name in systems:
        system = make_system(name)
        order = None
        if seed is not None:
            L = len(system.config.training.widths)
            order = list(range(L))
            while L > 1 and order == list(range(L)):
                order = [int(i) for i in rng.permutation(L)]
        problems.export_stage_data(system, folder, order)


def add_parser(subparsers):
    """The command ``grade FOLDER [--timeout S] [--jobs J] [--out DIR] [--only PATH ...] [--trusted] [--review]``."""
    p = subparsers.add_parser("grade", help="execute and grade every notebook in a folder",
                              description="Execute every submitted notebook under FOLDER in a fresh kernel, "
                                          "grade it and write grades.md and grades.csv.")
    p.add_argument("folder", help="folder of submitted notebooks (searched recursively)")
    p.add_argument("--timeout", type=int, default=600, help="seconds per notebook (default 600)")
    p.add_argument("--jobs", type=int, default=1, help="notebooks run side by side (default 1)")
    p.add_argument("--out", default=None, help="folder for the reports (default: FOLDER)")
    p.add_argument("--only", nargs="+", default=None, metavar="PATH",
                   help="re-grade only these notebooks or students' folders; the other rows are kept")
    p.add_argument("--trusted", action="store_true",
                   help="grade without the sandbox, where bubblewrap cannot run: kernels run as you and see what "
                        "you see (for work you trust only)")
    p.add_argument("--review", nargs="?", const="", default=None, metavar="SHEET",
                   help="run nothing: apply the points filled in the review sheet (default OUT/reviews.csv)")
    p.set_defaults(main=main)
    return p


def main(args):
    if args.review is not None:
        rows = review(args.out or args.folder, args.review or None)
    else:
        rows = grade(args.folder, args.timeout, args.jobs, args.out, args.only, trusted=args.trusted)
    for r in rows:
        print(f"{r['file']}: {r['exercise']} {r['points']:g} / {r['max_points']:g} ({r['status']}, {r['seconds']:g} s)")
    out = pathlib.Path(args.out or args.folder)
    print(f"reports in {out}: grades.md, grades.csv, lms.csv, feedback/, reviews.csv (answers to read), "
          "similarities.md, grades.json")
    return 0
