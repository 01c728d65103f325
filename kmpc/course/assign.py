"""The student copies of the exercises: ``python -m kmpc assign [--source DIR] [--out DIR] [--release DIR]``.

Exercise sources live in ``exercises/source/E<k>_<topic>.ipynb`` with the solutions in them:

* in a code cell, the lines between ``# BEGIN SOLUTION`` and ``# END SOLUTION`` are the solution;
  the student copy has ``# YOUR CODE HERE`` there instead, followed by the region's
  ``# STUDENT DEFAULT: <line>`` lines uncommented (defaults that let the notebook run unfinished);
* a cell tagged ``solution`` is left out of the student copy;
* the cell tagged ``check`` calls the grader, ``check("E<k>", globals())``.

:func:`assign` writes the student copies (outputs cleared, deterministic); :func:`release` writes
what students get and nothing else (the package, the student notebooks, the public local checks).
"""
from __future__ import annotations

import copy
import pathlib
import re
import shutil

from ..profiles import ROOT

SOURCE_DIR = ROOT / "exercises" / "source"
STUDENT_DIR = ROOT / "exercises" / "student"
from .checks import BEGIN, DEFAULT, END, STUDENT_MARK  # noqa: F401 (the markers, named here too)
EXERCISE_NAME = re.compile(r"(E\d+)_")


def strip_solutions(source):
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


def solution_split(source_dir=SOURCE_DIR):
    """``(inside, outside)``: the stripped lines of the source notebooks' code cells within their solution
    regions, and those the student copies keep (the ``# STUDENT DEFAULT:`` lines among them); markers left out."""
    import nbformat

    inside_lines, outside_lines = set(), set()
    for path in source_notebooks(source_dir):
        for cell in nbformat.read(path, as_version=4).cells:
            inside = False
            for line in cell.source.splitlines():
                s = line.strip()
                if s.startswith(BEGIN) or s.startswith(END):
                    inside = s.startswith(BEGIN)
                elif s.startswith(DEFAULT):  # a default the student copy shows
                    outside_lines.add(s[len(DEFAULT):].strip())
                else:
                    (inside_lines if inside else outside_lines).add(s)
    return inside_lines, outside_lines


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
            cell["source"] = strip_solutions(cell["source"])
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


# ----- the release: what students get, and nothing else -----
# the package, the student notebooks, a short README and, as exercises/checks/E<k>.py, the public
# local checks (kind and shape of each answer, from the check file's FORM); the sources with their
# solutions and the graded checks with their reference solutions stay with the instructor

PACKAGE_FILES = ("pyproject.toml", "environment.txt")
README = """# Exercises

{n} exercise{s}, one notebook each, in `student/`: {names}. Install the package (`pip install -e .` in
the folder above this one, with the packages of `environment.txt`), then `jupyter lab exercises/student/`.
Replace the lines under each `# YOUR CODE HERE`, then *Kernel -> Restart & Run All*. The last cell
checks the kind and shape of your answers and says which parts you have not started; it gives no
points: your grade is computed by your instructor on inputs the notebook does not use. Hand in the
notebook file itself.

In this copy of the package the functions that these exercises ask you to write (and the package's
other routes to the same results) are withheld: calling one says so. Write them yourself.
"""
PUBLIC_CHECK = '''"""{ex}'s public local check: the kind and shape of each answer (the graded checks, on hidden
inputs, are the instructor's)."""
from kmpc.course.public_check import form_tests

TESTS = form_tests({title!r}, {form!r}, graded={graded!r})
'''


def release(dest, source_dir=SOURCE_DIR, exercises=None):
    """Write the student release of ``exercises`` (a list, e.g. ``['E1', 'E2']``; none that uses another's
    step, see :func:`waves`) into ``dest`` (which must not exist yet): the package with what those exercises
    teach withheld (:mod:`kmpc.course.withhold`: an exercise whose deadline has passed is left out of the
    list, and its functions are back), ``pyproject.toml``,
    ``environment.txt``, those exercises' student notebooks in ``exercises/student/``, an
    ``exercises/README.md`` and their public local checks ``exercises/checks/E<k>.py``
    (:func:`kmpc.course.public_check.form_tests`); returns ``dest``."""
    from . import grader
    from .withhold import withheld_package

    dest = pathlib.Path(dest)
    if dest.exists():
        raise SystemExit(f"{dest} exists: a release goes into a new folder")
    known = grader.exercises()
    order = "; then ".join(" ".join(w) for w in waves())
    if not exercises:
        raise SystemExit(f"name the exercises this release hands out (--exercises E1 E2): an exercise's notebook uses "
                         f"the package's own steps of the exercises before it, so they go out in waves: {order}")
    chosen = list(dict.fromkeys(exercises))
    unknown = [e for e in chosen if e not in known]
    if unknown:
        raise SystemExit(f"unknown exercise(s) {', '.join(unknown)}: the exercises are {', '.join(known)}")
    clash = [(e, a) for e in chosen for a in after(e) if a in chosen]
    if clash:
        e, a = clash[0]
        raise SystemExit(f"{e} cannot go out with {a}: {e}'s notebook uses the package's own step of {a}, which "
                         f"a release of {a} withholds. Hand {e} out once {a}'s deadline has passed; the waves: {order}")
    for ex in chosen:
        if getattr(grader.load_checks(ex), "FORM", None) is None:
            raise SystemExit(f"exercises/checks/{ex}.py has no FORM: the release's public check needs it")
    dest.mkdir(parents=True)
    withheld_package(chosen, dest)
    for name in PACKAGE_FILES:
        if (ROOT / name).exists():
            shutil.copyfile(ROOT / name, dest / name)
    students = dest / "exercises" / "student"
    assign(source_dir, students)
    for nb in students.glob("*.ipynb"):
        m = EXERCISE_NAME.match(nb.name)
        if m is None or m.group(1) not in chosen:
            nb.unlink()
    (dest / "exercises" / "README.md").write_text(
        README.format(n=len(chosen), s="" if len(chosen) == 1 else "s", names=", ".join(chosen)), encoding="utf-8")
    checks = dest / "exercises" / "checks"
    checks.mkdir()
    for ex in chosen:
        cls = grader.exercise_tests(ex)
        graded = (len(grader.test_names(cls)), grader.max_points()[ex])
        (checks / f"{ex}.py").write_text(PUBLIC_CHECK.format(ex=ex, title=cls.title, form=grader.load_checks(ex).FORM,
                                                             graded=graded), encoding="utf-8")
    return dest


def after(exercise):
    """The exercises whose steps ``exercise``'s notebook uses from the package (its check file's ``AFTER``)."""
    from .checks import load_checks
    return tuple(getattr(load_checks(exercise), "AFTER", ()))


def waves():
    """The exercises in release waves: each wave's notebooks use only steps of earlier waves."""
    from .checks import exercises

    left, done, out = list(exercises()), set(), []
    while left:
        wave = [e for e in left if set(after(e)) <= done]
        if not wave:
            raise ValueError(f"the AFTER of {left} form a cycle")
        out.append(wave)
        done |= set(wave)
        left = [e for e in left if e not in done]
    return out


def add_parser(subparsers):
    """The command ``assign [--source DIR] [--out DIR] [--release DIR [--exercises E ...]]``."""
    p = subparsers.add_parser("assign", help="write the student copies of the exercises (exercises/student/)",
                              description="Write the student copy of every exercise notebook: solutions "
                                          "replaced by their defaults, outputs cleared.")
    p.add_argument("--source", default=str(SOURCE_DIR), help="folder of the source notebooks (with solutions)")
    p.add_argument("--out", default=str(STUDENT_DIR), help="folder for the student copies")
    p.add_argument("--release", default=None, metavar="DIR",
                   help="instead, write what students get into the new folder DIR: the package with the exercises' "
                        "steps withheld, the student notebooks and the public local checks, no solution and no reference")
    p.add_argument("--exercises", nargs="+", default=None, metavar="E",
                   help="with --release: the exercises handed out (e.g. E1 E2); the others' functions are not "
                        "withheld, as for exercises whose deadline has passed")
    p.set_defaults(main=main)
    return p


def main(args):
    if args.release:
        print(f"wrote the release {release(args.release, args.source, args.exercises)}")
        return 0
    for p in assign(args.source, args.out):
        print(f"wrote {p}")
    return 0
