"""Grade submitted exercise notebooks: ``python -m kmpc grade FOLDER [--timeout S] [--jobs J] [--out DIR]
[--only PATH ...] [--review [SHEET]]``.

:func:`grade` finds every notebook handed in under a folder (no link followed), reads them all before
any runs, executes and grades each in a fresh kernel (:mod:`kmpc.course.execute`), side by side with
``--jobs``, and writes the reports of :mod:`kmpc.course.gradebook`; ``--review`` applies a filled review
sheet to the last run's rows.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import pathlib
import secrets
import stat
import tempfile
import unittest.mock
from concurrent.futures import ProcessPoolExecutor

from . import problems, sandbox
from .execute import blank_row, execute_submission, exercise_of, remove_folder
from .gradebook.reports import write_reports
from .gradebook.reviews import apply_reviews
from .gradebook.rows import assign_students
from .grader import load_checks, max_points
from .rpc import COURSE_CASE
from .withhold import withheld_package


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


def _safe_execute(args):
    """:func:`execute_submission`, whose own failure costs only this submission's row."""
    path, timeout, context, content, slot = args
    try:
        return execute_submission(path, timeout, context, content, slot)
    except Exception as err:  # a fault of the grader's, reported in the row instead of ending the run
        return blank_row(path, "grader error",
                         f"the grader failed on this notebook: {type(err).__name__}: {str(err)[:300]}")


def grade(submissions_dir, timeout=600, jobs=1, out_dir=None, only=None, trusted=False):
    """Execute and grade every notebook under ``submissions_dir`` (or, with ``only``, those under the
    given paths, kept with the other rows of an earlier run); write the reports of
    :mod:`kmpc.course.gradebook` in ``out_dir`` (default ``submissions_dir``) and return the rows, one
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
        remove_folder(run)
    rows += [blank_row(p, "refused", f"not graded: {why}") for p, why in refused]
    assign_students(rows, submissions_dir)
    if only:
        rows = _merge(_earlier(out_dir), rows)
    apply_reviews(rows, out_dir)
    write_reports(rows, out_dir)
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
    apply_reviews(rows, out_dir, sheet)
    write_reports(rows, out_dir)
    return rows


def prepare_data(folder, seed=None, systems=(COURSE_CASE,)):
    """Write the data the graded kernels read (the stages of ``systems`` that a check file's ``STAGE_DATA``
    names, plain arrays) into ``folder``, computed here; with ``seed``, each ensemble's models in an order
    drawn from it in which no model keeps its committed index (so that no answer given by index on the committed
    order, e.g. "every model but the widest", holds): the same for every submission of a run (the grader's checks
    read these very files), other in every run."""
    import numpy as np

    from ..systems import make_system
    rng = np.random.default_rng(seed)
    for name in systems:
        system = make_system(name)
        order = None if seed is None else hidden_order(rng, len(system.config.training.widths))
        problems.export_stage_data(system, folder, order)


def hidden_order(rng, L):
    """An order of ``L`` models drawn from ``rng`` in which every model moves (a derangement; ``[0]`` for one)."""
    order = list(range(L))
    while L > 1 and any(o == i for i, o in enumerate(order)):
        order = [int(i) for i in rng.permutation(L)]
    return order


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
