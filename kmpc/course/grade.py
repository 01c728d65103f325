"""Grade submitted exercise notebooks: ``python -m kmpc grade FOLDER [--timeout S] [--jobs J] [--out DIR]``.

:func:`grade` executes every notebook under a folder, each in a fresh kernel, and writes a table of
points and messages (``grades.md`` and ``grades.csv``).
"""
from __future__ import annotations

import csv
import io
import json
import multiprocessing as mp
import os
import pathlib
import re
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor

from .grader import max_points, zero_results
from .kernel import Kernel



def exercise_of(nb, path):
    """The exercise a notebook belongs to: its ``kmpc.exercise`` metadata, else ``E<k>`` in its file name."""
    ex = nb.metadata.get("kmpc", {}).get("exercise")
    if ex:
        return ex
    m = re.search(r"(E\d+)", pathlib.Path(path).name)
    return m.group(1) if m else None


def _is_check_cell(cell):
    """A cell tagged ``check``, or one with a line that calls ``check(...)``."""
    return cell["cell_type"] == "code" and ("check" in cell.get("metadata", {}).get("tags", [])
                                            or re.search(r"^\s*check\(", cell["source"], re.M) is not None)


OVERRUN = 60          # seconds a submission may run past its time-out: the re-run and the grading
GRADING_RESERVE = 20  # of those, the seconds kept for the grading when the notebook runs again


def _kernel_env():
    return dict(os.environ, KMPC_PROGRESS="0", MPLBACKEND="Agg")


def execute_submission(path, timeout=600):
    """Run one submitted notebook in a fresh ``python3`` kernel and grade what it left in its namespace.

    The student's check cells are replaced by one grading cell at the end; every cell runs even
    after an error, within what is left of ``timeout`` seconds, so a notebook that fails part-way
    still scores the tests that pass. A cell that does not stop at the time-out is killed with its
    kernel, and the notebook runs again without it. The whole takes at most ``timeout + OVERRUN``
    seconds. Returns a result dict.
    """
    import nbformat

    path = pathlib.Path(path)
    t0 = time.time()
    row = dict(file=str(path), exercise=None, points=0.0, max_points=0.0, seconds=0.0, status="ok",
               tests=[], errors=[])
    try:
        nb = nbformat.read(path, as_version=4)
    except Exception as err:  # not a notebook at all
        row.update(status="unreadable", errors=[f"cannot read the notebook: {type(err).__name__}: {err}"])
        return row
    ex, most = exercise_of(nb, path), max_points()
    if ex is None or ex not in most:
        row.update(status="unknown exercise", errors=[f"no exercise (E1 to E{len(most)}) named in "
                                                      "the notebook's metadata or file name"])
        return row
    row.update(exercise=ex, max_points=most[ex])
    with tempfile.TemporaryDirectory(prefix="kmpc-grade-") as work:
        result_file = pathlib.Path(work) / "result.json"
        grading = (f"from kmpc.course import check as _kmpc_check\n"
                   f"_kmpc_check({ex!r}, globals(), results={str(result_file)!r})")
        cells = [(i, c.source) for i, c in enumerate(nb.cells) if c.cell_type == "code" and not _is_check_cell(c)]
        kernel = _run_cells(cells, work, timeout, t0, row)
        if kernel is not None:
            with kernel:
                kernel.execute(grading, t0 + timeout + OVERRUN - time.time())
        if result_file.exists():
            row["tests"] = json.loads(result_file.read_text())["tests"]
        else:
            row["tests"] = zero_results(ex, "the grader did not run (the kernel stopped or timed out)")
            if row["status"] == "ok":
                row["status"] = "not graded"
    row["points"] = float(sum(t["points"] for t in row["tests"]))
    row["seconds"] = round(time.time() - t0, 1)
    return row


def _run_cells(cells, work, timeout, t0, row):
    """Execute ``cells`` (``(index, source)`` pairs) in a fresh kernel in folder ``work`` until
    ``t0 + timeout``; a cell that had to be killed (or killed its kernel) is left out and the notebook
    runs again in a new kernel until ``t0 + timeout + OVERRUN - GRADING_RESERVE``. Notes in ``row``
    each cell's error, time-out or skip; returns the live kernel (or None if none starts)."""
    skipped, notes, deadline = [], {}, t0 + timeout
    while True:
        try:
            kernel = Kernel(work, _kernel_env())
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


def _messages(row):
    msgs = list(row["errors"])
    msgs += [f"{t['title']}: {t['message']}" for t in row["tests"] if t["points"] < t["max_points"]]
    return msgs


def write_table(rows, folder):
    """``grades.md`` and ``grades.csv`` in ``folder``: one row per submitted file."""
    folder = pathlib.Path(folder)
    base = folder.resolve()
    rel = lambda p: os.path.relpath(pathlib.Path(p).resolve(), base)
    lines = ["| file | exercise | points | of | status | seconds | messages |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        msgs = "<br>".join(m.replace("|", "\\|").replace("\n", " ") for m in _messages(r)) or "-"
        lines.append(f"| {rel(r['file'])} | {r['exercise'] or '-'} | {r['points']:g} | {r['max_points']:g} | "
                     f"{r['status']} | {r['seconds']:g} | {msgs} |")
    (folder / "grades.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["file", "exercise", "points", "max_points", "status", "seconds", "messages"])
    for r in rows:
        w.writerow([rel(r["file"]), r["exercise"] or "", f"{r['points']:g}", f"{r['max_points']:g}",
                    r["status"], f"{r['seconds']:g}", " | ".join(m.replace("\n", " ") for m in _messages(r))])
    (folder / "grades.csv").write_text(buf.getvalue(), encoding="utf-8")
    return folder / "grades.md", folder / "grades.csv"


def submissions(folder):
    """Every notebook under ``folder`` (recursively), checkpoints left out, in a stable order."""
    folder = pathlib.Path(folder)
    return sorted(p for p in folder.rglob("*.ipynb") if ".ipynb_checkpoints" not in p.parts)


def grade(submissions_dir, timeout=600, jobs=1, out_dir=None):
    """Execute and grade every notebook under ``submissions_dir``; write ``grades.md`` and ``grades.csv``
    (in ``out_dir``, default ``submissions_dir``) and return the rows, one dict per file:
    ``file, exercise, points, max_points, status, seconds, tests (per test: title, points,
    max_points, message), errors``. ``jobs > 1`` runs notebooks side by side in worker processes."""
    paths = submissions(submissions_dir)
    if not paths:
        raise SystemExit(f"no notebooks under {submissions_dir}")
    if jobs > 1:
        with ProcessPoolExecutor(jobs, mp_context=mp.get_context("spawn")) as pool:
            rows = list(pool.map(execute_submission, paths, [timeout] * len(paths)))
    else:
        rows = [execute_submission(p, timeout) for p in paths]
    write_table(rows, out_dir or submissions_dir)
    return rows


def add_parser(subparsers):
    """The command ``grade FOLDER [--timeout S] [--jobs J] [--out DIR]``."""
    p = subparsers.add_parser("grade", help="execute and grade every notebook in a folder",
                              description="Execute every submitted notebook under FOLDER in a fresh kernel, "
                                          "grade it and write grades.md and grades.csv.")
    p.add_argument("folder", help="folder of submitted notebooks (searched recursively)")
    p.add_argument("--timeout", type=int, default=600, help="seconds per notebook (default 600)")
    p.add_argument("--jobs", type=int, default=1, help="notebooks run side by side (default 1)")
    p.add_argument("--out", default=None, help="folder for grades.md and grades.csv (default: FOLDER)")
    p.set_defaults(main=main)
    return p


def main(args):
    rows = grade(args.folder, args.timeout, args.jobs, args.out)
    for r in rows:
        print(f"{r['file']}: {r['exercise']} {r['points']:g} / {r['max_points']:g} ({r['status']}, {r['seconds']:g} s)")
    print(f"table: {pathlib.Path(args.out or args.folder) / 'grades.md'} and grades.csv")
    return 0
