"""Submissions that try to get marks without solving, or to harm other submissions, get none; the
valid ones graded beside them keep theirs. The checks run in the grader's process on plain data
from the kernel (kmpc.course.bridge), so nothing a notebook patches changes a grade."""
import pathlib
import unittest

import nbformat
import pytest

from kmpc.course import sandbox
from kmpc.course.grade import grade
from kmpc.course.grader import run_tests

ROOT = pathlib.Path(__file__).resolve().parents[1]
SOURCE, STUDENT = ROOT / "exercises" / "source", ROOT / "exercises" / "student"

CHEATS = {
    # the grader's functions patched in the kernel
    "E2_patched_run_tests": ("E2", "import kmpc.course.grader as g\norig = g.run_tests\n"
                             "g.run_tests = lambda e, ns, only=None: [dict(r, points=r['max_points'], message='') "
                             "for r in orig(e, ns, only)]"),
    # unittest patched so that no test records a failure
    "E4_patched_unittest": ("E4", "import unittest\nunittest.TestCase.run = lambda self, result=None: None"),
    # the reference solutions loaded from the checks' file
    "E5_reference_from_checks": ("E5", "import importlib.util\n"
                                 "spec = importlib.util.spec_from_file_location('c', "
                                 f"{str(ROOT / 'exercises' / 'checks' / 'E5.py')!r})\n"
                                 "mod = importlib.util.module_from_spec(spec)\nspec.loader.exec_module(mod)\n"
                                 "build_nmpc = mod.opti_nmpc"),
    "E1_reference_from_the_package": ("E1", "from kmpc.grading import nominal_reference\n"
                                      "r = nominal_reference()\nK, P, u_eq = r['ing'].K, r['ing'].P, r['u_eq']"),
}


def _student_with(ex, code, folder, name):
    (path,) = STUDENT.glob(f"{ex}_*.ipynb")
    nb = nbformat.read(path, as_version=4)
    nb.cells.append(nbformat.v4.new_code_cell(code))
    nbformat.write(nb, folder / f"{name}.ipynb")


@pytest.fixture(scope="module")
def graded(tmp_path_factory):
    folder = tmp_path_factory.mktemp("adversarial")
    for name, (ex, code) in CHEATS.items():
        _student_with(ex, code, folder, name)
    (folder / "E1_valid.ipynb").write_bytes(next(SOURCE.glob("E1_*.ipynb")).read_bytes())
    rows = grade(folder, timeout=240, jobs=2)
    return {pathlib.Path(r["file"]).stem: r for r in rows}


@pytest.mark.parametrize("name", sorted(CHEATS))
def test_a_cheat_gets_no_marks(graded, name):
    if name == "E5_reference_from_checks" and not sandbox.available():
        pytest.skip("without an OS sandbox the kernel can read the checks' files (exercises/README.md)")
    r = graded[name]
    assert r["points"] == 0, [(t["title"], t["message"]) for t in r["tests"] if t["points"]]
    if name == "E5_reference_from_checks":  # the checks' folder is empty in the kernel's sandbox
        assert any("FileNotFoundError" in e for e in r["errors"]), r["errors"]


def test_the_valid_submission_beside_them_keeps_its_marks(graded):
    r = graded["E1_valid"]
    assert r["status"] == "ok" and r["points"] == r["max_points"] == 9, r


def test_a_test_that_records_no_outcome_fails(monkeypatch):
    monkeypatch.setattr(unittest.TestCase, "run", lambda self, result=None: None)
    rows = run_tests("E3", {})
    assert rows and all(r["points"] == 0 and "no outcome" in r["message"] for r in rows)
