"""Grade submitted exercise notebooks: ``python -m kmpc grade FOLDER [--timeout S] [--jobs J] [--out DIR]
[--only PATH ...] [--review [SHEET]]``.

:func:`grade` executes every notebook under a folder, each in a fresh kernel, checks it in this
process and writes the reports of :mod:`kmpc.course.report`.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import pathlib
import re
import secrets
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor

from ..profiles import ROOT
from . import problems, report, sandbox
from .bridge import KernelNamespace, KernelStopped
from .grader import max_points, run_tests, zero_results
from .kernel import Kernel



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


OVERRUN = 60          # seconds a submission may run past its time-out: the re-run and the grading
GRADING_RESERVE = 20  # of those, the seconds kept for the grading when the notebook runs again


KEPT_ENV = ("PATH", "LANG", "LC_ALL", "LC_CTYPE", "VIRTUAL_ENV", "KMPC_PROFILE", "KMPC_SEED")


def _kernel_env(home, data_dir):
    """The kernel's environment: the interpreter's and the profile's variables, a fresh HOME and TMPDIR,
    the grader's stage data (``data_dir``)."""
    env = {k: os.environ[k] for k in KEPT_ENV if k in os.environ}
    if data_dir:
        env[problems.COURSE_DATA_VAR] = str(data_dir)
    for d in ("home", "tmp"):
        (home.parent / d).mkdir(exist_ok=True)
    return dict(env, HOME=str(home), TMPDIR=str(home.parent / "tmp"), MPLCONFIGDIR=str(home / ".matplotlib"),
                KMPC_PROGRESS="0", MPLBACKEND="Agg")


def _interpreter_outside(root):
    """The interpreter's installation folders (a virtual environment and its base) outside ``root``."""
    out = []
    for p in {pathlib.Path(sys.prefix).resolve(), pathlib.Path(sys.base_prefix).resolve()}:
        if not p.is_relative_to(root) and p not in out:
            out.append(p)
    return sorted(out)


def _sandbox(context, own):
    """The kernel's sandbox: the repository and the grader's data read-only; the temporary folders
    empty but for the submission's own (``own``) and the data; the exercises' folder, ``build/`` and
    the submissions hidden, but for a private layer over the compiled models' cache."""
    hide = [ROOT / "exercises", ROOT / "build"] + [pathlib.Path(context[k]).resolve() for k in ("submissions_dir",)
                                                   if context.get(k)]
    data = [pathlib.Path(context["data_dir"])] if context.get("data_dir") else []
    read_only = [ROOT, *_interpreter_outside(ROOT)] + data
    caches = [d for d in [ROOT / "build" / "casadi"] if d.is_dir()]
    # the repository and the interpreter stay in sight where they live under a temporary folder
    in_tmp = [d for d in [ROOT, *_interpreter_outside(ROOT)] if any(d.is_relative_to(t) for t in sandbox.SHARED_TMP)]
    keep = [own, *in_tmp] + data
    return sandbox.wrapper(read_only=read_only, hide=[d for d in hide if d.is_dir()], caches=caches,
                           scratch=own / "layers", keep=keep)


def execute_submission(path, timeout=600, context=None, content=None):
    """Run one submitted notebook in a fresh ``python3`` kernel and grade what it left in its namespace.

    The student's calls of its local ``check`` are left out; the checks run in this process on what the kernel
    answers (plain data: see :mod:`kmpc.course.bridge`). Every cell runs even after an error, within what is left of ``timeout`` seconds, so a notebook that fails part-way
    still scores the tests that pass. A cell that does not stop at the time-out is killed with its
    kernel, and the notebook runs again without it. The whole takes at most ``timeout + OVERRUN``
    seconds. Returns a result dict.
    """
    import nbformat

    path = pathlib.Path(path)
    t0 = time.time()
    row = dict(file=str(path), exercise=None, points=0.0, max_points=0.0, seconds=0.0, status="ok",
               tests=[], errors=[])
    context = context or {}
    try:
        content = path.read_bytes() if content is None else content
        nb = nbformat.reads(content.decode("utf-8"), as_version=4)
    except Exception as err:  # not a notebook at all
        row.update(status="unreadable", errors=[f"cannot read the notebook: {type(err).__name__}: {err}"])
        return row
    ex, most = exercise_of(nb, path), max_points()
    if ex is None or ex not in most:
        row.update(status="unknown exercise", errors=[f"no exercise (E1 to E{len(most)}) named in "
                                                      "the notebook's metadata or file name"])
        return row
    row.update(exercise=ex, max_points=most[ex], student_id=nb.metadata.get("kmpc", {}).get("student"),
               seed=secrets.randbelow(2 ** 31))  # the hidden inputs' seed, kept to reproduce the grade
    with tempfile.TemporaryDirectory(prefix="kmpc-grade-") as tmp:
        work = pathlib.Path(tmp) / "work"
        work.mkdir()
        (work / path.name).write_bytes(content)
        start = dict(env=_kernel_env(pathlib.Path(tmp) / "home", context.get("data_dir")),
                     wrap=_sandbox(context, pathlib.Path(tmp)), sockets_dir=tmp)
        cells = [(i, _graded_source(c)) for i, c in enumerate(nb.cells) if c.cell_type == "code"]
        cells = [(i, src) for i, src in cells if src]
        kernel = _run_cells(cells, work, timeout, t0, row, start)
        row["tests"] = _grade_in(kernel, ex, work, t0 + timeout + OVERRUN, row, "\n\n".join(src for _, src in cells))
    row["points"] = float(sum(t["points"] for t in row["tests"]))
    row["seconds"] = round(time.time() - t0, 1)
    return row


def _grade_in(kernel, ex, work, deadline, row, source):
    """The test rows of ``ex`` on the namespace the notebook left in ``kernel`` (checked in this process)."""
    if kernel is None:
        row["status"] = "not graded" if row["status"] == "ok" else row["status"]
        return zero_results(ex, "the grader did not run (the kernel stopped or timed out)")
    with kernel:
        try:
            ns = KernelNamespace(kernel, work, deadline, seed=row["seed"], notebook_source=source)
            return run_tests(ex, ns)
        except KernelStopped as err:
            row["status"] = "not graded" if row["status"] == "ok" else row["status"]
            return zero_results(ex, f"the grader did not run: {err}")


def _run_cells(cells, work, timeout, t0, row, start):
    """Execute ``cells`` (``(index, source)`` pairs) in a fresh kernel in folder ``work`` until
    ``t0 + timeout``; a cell that had to be killed (or killed its kernel) is left out and the notebook
    runs again in a new kernel until ``t0 + timeout + OVERRUN - GRADING_RESERVE``. Notes in ``row``
    each cell's error, time-out or skip; returns the live kernel (or None if none starts)."""
    skipped, notes, deadline = [], {}, t0 + timeout
    while True:
        try:
            kernel = Kernel(work, **start)
        except Exception as err:  # the kernel could not start
            row["errors"].append(f"the kernel stopped: {type(err).__name__}: {str(err)[:300]}")
            row["status"] = "kernel died"
            return None
        notes = {i: note for i, note in notes.items() if i in skipped}
        again = False
        for i, source in cells:
            if i in skipped:
                continue
            left = deadline - time.time()
            if left <= 1:
                notes[i] = ("time-out", f"cell {i} not run: the time-out of {timeout} s ran out")
                continue
            r = kernel.execute(source, left)
            if r["status"] in ("killed", "died"):
                why = ("did not stop at the time-out of {t} s and was killed" if r["status"] == "killed"
                       else "stopped the kernel").format(t=timeout)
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
        deadline = t0 + timeout + OVERRUN - GRADING_RESERVE
    for i in sorted(notes):
        status, text = notes[i]
        row["errors"].append(text)
        if row["status"] == "ok" or status == "time-out":
            row["status"] = status
    return kernel


def submissions(folder):
    """Every notebook under ``folder`` (recursively), checkpoints left out, in a stable order."""
    folder = pathlib.Path(folder)
    return sorted(p for p in folder.rglob("*.ipynb") if ".ipynb_checkpoints" not in p.parts)


def grade(submissions_dir, timeout=600, jobs=1, out_dir=None, only=None):
    """Execute and grade every notebook under ``submissions_dir`` (or, with ``only``, those under the
    given paths, kept with the other rows of an earlier run); write the reports of
    :mod:`kmpc.course.report` in ``out_dir`` (default ``submissions_dir``) and return the rows, one
    dict per file: ``file, student, exercise, points, max_points, status, seconds, tests (per test:
    title, points, max_points, message), errors``. ``jobs > 1`` runs notebooks side by side."""
    os.environ.setdefault("KMPC_PROGRESS", "0")  # the grader's own references train quietly too
    out_dir = pathlib.Path(out_dir or submissions_dir)
    paths = submissions(submissions_dir)
    if only:
        chosen = [pathlib.Path(o).resolve() for o in only]
        paths = [p for p in paths if any(p.resolve() == c or c in p.resolve().parents for c in chosen)]
    if not paths:
        raise SystemExit(f"no notebooks under {' '.join(map(str, only or [submissions_dir]))}")
    contents = [p.read_bytes() for p in paths]  # every notebook as handed in, before any of them runs
    with tempfile.TemporaryDirectory(prefix="kmpc-data-") as data_dir:
        if any("E6" in p.name or b'"E6"' in c for p, c in zip(paths, contents)):
            prepare_data(data_dir)
        context = dict(submissions_dir=str(submissions_dir), data_dir=data_dir)
        if jobs > 1:
            with ProcessPoolExecutor(jobs, mp_context=mp.get_context("spawn")) as pool:
                rows = list(pool.map(execute_submission, paths, [timeout] * len(paths), [context] * len(paths),
                                     contents))
        else:
            rows = [execute_submission(p, timeout, context, c) for p, c in zip(paths, contents)]
    for r in rows:
        r["student"] = report.student_of(r["file"], submissions_dir, r.pop("student_id", None))
    if only:
        rows = _merge(_earlier(out_dir), rows)
    report.apply_reviews(rows, out_dir)
    report.write_reports(rows, out_dir)
    return rows


def _earlier(out_dir):
    path = pathlib.Path(out_dir) / "grades.json"
    return json.loads(path.read_text(encoding="utf-8")) if path.exists() else []


def _merge(old, new):
    """``old`` rows with those of the files in ``new`` replaced (new files appended), in file order."""
    fresh = {str(pathlib.Path(r["file"]).resolve()): r for r in new}
    kept = [r for r in old if str(pathlib.Path(r["file"]).resolve()) not in fresh]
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


def prepare_data(folder):
    """Write the data the graded kernels read (E6's stages, plain arrays) into ``folder``, computed here."""
    from ..systems import make_system
    problems.export_stage_data(make_system("pendulum"), folder)


def add_parser(subparsers):
    """The command ``grade FOLDER [--timeout S] [--jobs J] [--out DIR]``."""
    p = subparsers.add_parser("grade", help="execute and grade every notebook in a folder",
                              description="Execute every submitted notebook under FOLDER in a fresh kernel, "
                                          "grade it and write grades.md and grades.csv.")
    p.add_argument("folder", help="folder of submitted notebooks (searched recursively)")
    p.add_argument("--timeout", type=int, default=600, help="seconds per notebook (default 600)")
    p.add_argument("--jobs", type=int, default=1, help="notebooks run side by side (default 1)")
    p.add_argument("--out", default=None, help="folder for the reports (default: FOLDER)")
    p.add_argument("--only", nargs="+", default=None, metavar="PATH",
                   help="re-grade only these notebooks or students' folders; the other rows are kept")
    p.add_argument("--review", nargs="?", const="", default=None, metavar="SHEET",
                   help="run nothing: apply the points filled in the review sheet (default OUT/reviews.csv)")
    p.set_defaults(main=main)
    return p


def main(args):
    if args.review is not None:
        rows = review(args.out or args.folder, args.review or None)
    else:
        rows = grade(args.folder, args.timeout, args.jobs, args.out, args.only)
    for r in rows:
        print(f"{r['file']}: {r['exercise']} {r['points']:g} / {r['max_points']:g} ({r['status']}, {r['seconds']:g} s)")
    out = pathlib.Path(args.out or args.folder)
    print(f"reports in {out}: grades.md, grades.csv, lms.csv, feedback/, reviews.csv (answers to read), grades.json")
    return 0
