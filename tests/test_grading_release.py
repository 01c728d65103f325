"""`python -m kmpc assign --release DIR` writes what students get and nothing else: no solution line,
no reference implementation, and a student notebook runs from it (with its public local check)."""
import ast
import os
import pathlib
import re
import subprocess
import sys

import nbformat
import pytest

from kmpc.course.assign import BEGIN, END, solution_split
from kmpc.course.kernel import Kernel

ROOT = pathlib.Path(__file__).resolve().parents[1]


def solution_lines():
    """Every line between the solution markers of the source notebooks that says something and is
    not also a line outside them (``for name in VARIANTS:`` is both)."""
    inside, outside = solution_split()
    return {s for s in inside - outside if len(s) >= 12 and not s.startswith("#")}


def _defined(paths):
    names = set()
    for path in paths:
        tree = ast.parse(path.read_text())
        names |= {n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
    return names


def reference_names():
    """The functions and classes only the graded checks define (their references among them), not
    the public package's of the same name."""
    return _defined((ROOT / "exercises" / "checks").glob("*.py")) - _defined((ROOT / "kmpc").rglob("*.py"))


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    dest = tmp_path_factory.mktemp("release") / "course"
    subprocess.run([sys.executable, "-m", "kmpc", "assign", "--release", str(dest)], check=True, capture_output=True)
    return dest


def test_the_release_holds_no_solution_and_no_reference(release):
    files = [p for p in release.rglob("*") if p.is_file()]
    assert not (release / "exercises" / "source").exists()
    assert sorted(p.name for p in (release / "exercises" / "checks").iterdir()) == [f"E{k}.py" for k in range(1, 7)]
    sol, refs = solution_lines(), reference_names()
    assert len(sol) > 30 and {"opti_nmpc", "nominal_reference", "e2_reference"} <= refs
    for p in files:
        text = p.read_text(errors="replace")
        defined = set(re.findall(r"^(?:def|class)\s+(\w+)", text, re.M))
        assert not defined & refs, (p, defined & refs)
        if p.parts[len(release.parts)] != "kmpc":  # the package is the public research code itself
            assert BEGIN not in text and END not in text, p
            leaked = [line for line in sol if line in text]
            assert not leaked, (p, leaked[:3])


def test_a_student_notebook_runs_from_the_release(release):
    nb = nbformat.read(release / "exercises" / "student" / "E1_terminal_ingredients.ipynb", as_version=4)
    cells = [c.source for c in nb.cells if c.cell_type == "code"]
    cells.append(f"import kmpc, pathlib\nassert pathlib.Path(kmpc.__file__).is_relative_to({str(release)!r})")
    env = dict(os.environ, PYTHONPATH=str(release), MPLBACKEND="Agg", KMPC_PROGRESS="0")
    with Kernel(release / "exercises" / "student", env) as kernel:
        for source in cells:  # the last but one is the public check: check("E1", globals())
            r = kernel.execute(source, 120)
            assert r["status"] == "ok", (source[:80], r)
