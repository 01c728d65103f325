"""The course: six graded exercises, their small problems, and the tools to hand them out and grade them.

Exercise sources live in ``exercises/source/E<k>_<topic>.ipynb`` with the solutions in them:

* in a code cell, the lines between ``# BEGIN SOLUTION`` and ``# END SOLUTION`` are the solution;
  the student copy has ``# YOUR CODE HERE`` there instead, followed by the region's
  ``# STUDENT DEFAULT: <line>`` lines uncommented (defaults that let the notebook run unfinished);
* a cell tagged ``solution`` is left out of the student copy;
* the cell tagged ``check`` calls the grader, ``check("E<k>", globals())``.

:func:`assign` writes the student copies (outputs cleared, deterministic); :func:`grade` executes
submitted notebooks and writes a table of points and messages. Command line::

    python -m kmpc.course assign [--source exercises/source] [--out exercises/student]
    python -m kmpc.course grade FOLDER [--timeout 600] [--jobs 1]

The helpers :func:`transitions`, :func:`small_ensemble`, :func:`closed_loop_tasks` build the small
problems the exercises share; the grader rebuilds the same problems with them.
"""
from __future__ import annotations

import argparse
import copy
import csv
import io
import json
import os
import pathlib
import re
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
import multiprocessing as mp

import numpy as np

from .profiles import ROOT

SOURCE_DIR = ROOT / "exercises" / "source"
STUDENT_DIR = ROOT / "exercises" / "student"
BEGIN, END, DEFAULT = "# BEGIN SOLUTION", "# END SOLUTION", "# STUDENT DEFAULT:"
STUDENT_MARK = "# YOUR CODE HERE"
EXERCISE_NAME = re.compile(r"(E\d+)_")
GRACE_SECONDS = 180  # the grading cell's own budget, after the student's cells have used theirs


# ----- the exercises' small problems (one definition for the notebooks and the grader) -----

def transitions(system, n, seed, state_scale=(1.0, 3.0)):
    """``n`` transitions ``(x, u, x_next)`` of the true plant from states and inputs drawn uniformly
    (pendulum: |theta| <= 1 rad, |theta_dot| <= 3 rad/s, the full torque range), one sample ``dt`` each."""
    from .simulation import plant_step

    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, (n, system.nx)) * np.asarray(state_scale)
    u = rng.uniform(system.u_min, system.u_max, (n, system.nu))
    x_next = np.array([plant_step(system, xi, ui) for xi, ui in zip(x, u)])
    return x, u, x_next


def small_ensemble(system, widths=(8, 16, 32), epochs=100, n=600, seed=0, holdout_fraction=0.25):
    """A small KNODE ensemble trained in seconds on :func:`transitions`.

    Returns ``dict(ensemble, train=(x, u, x_next), holdout=(x, u, x_next), losses)`` (losses per epoch and model).
    """
    from .knode import make_ensemble, train

    x, u, xn = transitions(system, n, seed)
    m = int(round((1 - holdout_fraction) * n))
    ens = make_ensemble(system, widths, seed, x[:m], u[:m])
    losses = train(system, ens, x[:m], u[:m], xn[:m], replace(system.config.training, epochs=epochs), seed)
    return dict(ensemble=ens, train=(x[:m], u[:m], xn[:m]), holdout=(x[m:], u[m:], xn[m:]), losses=losses)


def closed_loop_tasks(system, n=2, duration=5.0, seed=7):
    """``n`` closed-loop test cases ``(x0, x_ref)`` with the closed-loop study's command schedule."""
    return [system.sample_task(np.random.default_rng([seed, i]), duration, closed_loop=True) for i in range(n)]


# ----- assign: the student copies -----

def _strip_solutions(source):
    """A code cell's text with every solution region replaced by ``# YOUR CODE HERE`` and its defaults."""
    out, region = [], None
    for line in source.splitlines():
        stripped = line.strip()
        if stripped.startswith(BEGIN):
            if region is not None:
                raise ValueError(f"nested {BEGIN!r}")
            region = (line[: len(line) - len(line.lstrip())], [])
            continue
        if stripped.startswith(END):
            if region is None:
                raise ValueError(f"{END!r} without {BEGIN!r}")
            indent, defaults = region
            out.append(indent + STUDENT_MARK)
            out.extend(indent + d for d in defaults)
            region = None
            continue
        if region is not None:
            if stripped.startswith(DEFAULT):
                code = stripped[len(DEFAULT):]
                region[1].append(code[1:] if code.startswith(" ") else code)  # keeps further indentation
            continue
        out.append(line)
    if region is not None:
        raise ValueError(f"{BEGIN!r} without {END!r}")
    return "\n".join(out)


def _clean_cell(cell, index, stem):
    cell = copy.deepcopy(cell)
    cell["id"] = f"{stem.lower().replace('_', '-')}-{index:02d}"
    keep = {k: cell["metadata"][k] for k in ("tags",) if cell.get("metadata", {}).get(k)}
    cell["metadata"] = keep
    if cell["cell_type"] == "code":
        cell["outputs"], cell["execution_count"] = [], None
    cell.pop("attachments", None)
    return cell


def student_notebook(nb, stem):
    """The student copy of source notebook ``nb`` (an nbformat node)."""
    import nbformat

    cells = []
    for cell in nb.cells:
        if "solution" in cell.get("metadata", {}).get("tags", []):
            continue
        cell = copy.deepcopy(cell)
        if cell["cell_type"] == "code":
            cell["source"] = _strip_solutions(cell["source"])
        elif BEGIN in cell["source"]:
            raise ValueError(f"{stem}: a markdown cell holds {BEGIN!r}; tag the cell 'solution' instead")
        cells.append(_clean_cell(cell, len(cells), stem))
    out = nbformat.v4.new_notebook()
    out.cells = cells
    out.metadata = {"kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"},
                    "language_info": {"name": "python"},
                    "kmpc": {"exercise": EXERCISE_NAME.match(stem).group(1)}}
    return out


def _write(nb, path):
    import nbformat

    text = nbformat.writes(nb, version=4)
    path.write_text(text if text.endswith("\n") else text + "\n", encoding="utf-8")


def source_notebooks(source_dir=SOURCE_DIR):
    return sorted(pathlib.Path(source_dir).glob("E[0-9]*_*.ipynb"))


def assign(source_dir=SOURCE_DIR, out_dir=STUDENT_DIR):
    """Write the student copy of every ``E<k>_*.ipynb`` in ``source_dir`` to ``out_dir``; returns the paths."""
    import nbformat

    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for src in source_notebooks(source_dir):
        nb = nbformat.read(src, as_version=4)
        path = out_dir / src.name
        _write(student_notebook(nb, src.stem), path)
        written.append(path)
    if not written:
        raise SystemExit(f"no exercise notebooks (E<k>_<topic>.ipynb) in {source_dir}")
    return written


# ----- grade: execute submissions, collect points -----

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


def _error_text(output, index):
    name, value = output.get("ename", "Error"), str(output.get("evalue", ""))
    return f"cell {index} raised {name}: {value[:300]}"


def execute_submission(path, timeout=600):
    """Run one submitted notebook in a fresh ``python3`` kernel and grade what it left in its namespace.

    The student's check cells are replaced by one grading cell at the end; every cell runs even
    after an error (``allow_errors``), each within what is left of ``timeout`` seconds, so a
    notebook that fails part-way still scores the tests that pass. Returns a result dict.
    """
    import nbformat
    from nbclient import NotebookClient

    from .grading import max_points, zero_results

    path = pathlib.Path(path)
    t0 = time.time()
    row = dict(file=str(path), exercise=None, points=0.0, max_points=0.0, seconds=0.0, status="ok",
               tests=[], errors=[])
    try:
        nb = nbformat.read(path, as_version=4)
    except Exception as err:  # not a notebook at all
        row.update(status="unreadable", errors=[f"cannot read the notebook: {type(err).__name__}: {err}"])
        return row
    ex = exercise_of(nb, path)
    if ex is None or ex not in max_points():
        row.update(status="unknown exercise", errors=[f"no exercise (E1 to E{len(max_points())}) named in "
                                                      "the notebook's metadata or file name"])
        return row
    row.update(exercise=ex, max_points=max_points()[ex])
    with tempfile.TemporaryDirectory(prefix="kmpc-grade-") as work:
        result_file = pathlib.Path(work) / "result.json"
        cells = [c for c in nb.cells if not _is_check_cell(c)]
        grading = nbformat.v4.new_code_cell(
            f"from kmpc.grading import check as _kmpc_check\n"
            f"_kmpc_check({ex!r}, globals(), results={str(result_file)!r})")
        nb.cells = cells + [grading]
        env = dict(os.environ, KMPC_PROGRESS="0", MPLBACKEND="Agg")
        client = NotebookClient(nb, timeout=timeout, kernel_name="python3", allow_errors=True,
                                interrupt_on_timeout=True, resources={"metadata": {"path": work}},
                                error_on_timeout={"ename": "TimeoutError",
                                                  "evalue": f"the notebook's time-out of {timeout} s ran out"})
        deadline = t0 + timeout
        try:
            with client.setup_kernel(env=env):
                for i, cell in enumerate(nb.cells):
                    last = i == len(nb.cells) - 1
                    left = deadline - time.time()
                    if cell["cell_type"] != "code":
                        continue
                    if left <= 1 and not last:
                        row["errors"].append(f"cell {i} not run: the time-out of {timeout} s ran out")
                        row["status"] = "time-out"
                        continue
                    client.timeout = int(GRACE_SECONDS if last else max(1, left))
                    client.execute_cell(cell, i)
        except Exception as err:  # the kernel died or could not start
            row["errors"].append(f"the kernel stopped: {type(err).__name__}: {str(err)[:300]}")
            row["status"] = "kernel died"
        for i, cell in enumerate(nb.cells[:-1]):
            errors = [out for out in cell.get("outputs", []) if out.get("output_type") == "error"]
            if any(out.get("ename") in ("TimeoutError", "KeyboardInterrupt") for out in errors):
                # the kernel was interrupted at the time-out
                row["errors"].append(f"cell {i} was stopped: the notebook's time-out of {timeout} s ran out")
                row["status"] = "time-out"
                continue
            for out in errors:
                row["errors"].append(_error_text(out, i))
                if row["status"] == "ok":
                    row["status"] = "error"
        if result_file.exists():
            row["tests"] = json.loads(result_file.read_text())["tests"]
        else:
            row["tests"] = zero_results(ex, "the grader did not run (the kernel stopped or timed out)")
            if row["status"] == "ok":
                row["status"] = "not graded"
    row["points"] = float(sum(t["points"] for t in row["tests"]))
    row["seconds"] = round(time.time() - t0, 1)
    return row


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


def main(argv=None):
    """``assign [--source DIR] [--out DIR]`` or ``grade FOLDER [--timeout S] [--jobs J] [--out DIR]``."""
    parser = argparse.ArgumentParser(prog="python -m kmpc.course", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    a = sub.add_parser("assign", help="write the student copies of the exercises")
    a.add_argument("--source", default=str(SOURCE_DIR), help="folder of the source notebooks (with solutions)")
    a.add_argument("--out", default=str(STUDENT_DIR), help="folder for the student copies")
    g = sub.add_parser("grade", help="execute and grade every notebook in a folder")
    g.add_argument("folder", help="folder of submitted notebooks (searched recursively)")
    g.add_argument("--timeout", type=int, default=600, help="seconds per notebook (default 600)")
    g.add_argument("--jobs", type=int, default=1, help="notebooks run side by side (default 1)")
    g.add_argument("--out", default=None, help="folder for grades.md and grades.csv (default: FOLDER)")
    args = parser.parse_args(argv)
    if args.command == "assign":
        for p in assign(args.source, args.out):
            print(f"wrote {p}")
        return 0
    rows = grade(args.folder, args.timeout, args.jobs, args.out)
    for r in rows:
        print(f"{r['file']}: {r['exercise']} {r['points']:g} / {r['max_points']:g} ({r['status']}, {r['seconds']:g} s)")
    print(f"table: {pathlib.Path(args.out or args.folder) / 'grades.md'} and grades.csv")
    return 0


if __name__ == "__main__":
    sys.exit(main())
