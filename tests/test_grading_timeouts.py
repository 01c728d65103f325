"""A submission ends within its time-out plus a minute however many cells hang and however the hang
depends on the input, and a second hanging cell does not cost the cells after it their points.

The bound is the grader's own accounting (every wait in it has a deadline), so the tests compare a
row's seconds with ``timeout + OVERRUN``: the design's promise, not a speed."""
import pathlib

import nbformat
import pytest

from kmpc.course import sandbox
from kmpc.course.execute import OVERRUN
from kmpc.course.grade import grade

ROOT = pathlib.Path(__file__).resolve().parents[1]
SOURCE = ROOT / "exercises" / "source"

# a cell that ignores the interrupt and holds the interpreter: only killing its kernel stops it
HANG = "import signal\nsignal.signal(signal.SIGINT, signal.SIG_IGN)\nwhile True:\n    pass"


def _solution_with(dest, ex, insert=(), append=()):
    (path,) = SOURCE.glob(f"{ex}_*.ipynb")
    nb = nbformat.read(path, as_version=4)
    first_code = next(i for i, c in enumerate(nb.cells) if c.cell_type == "code")
    for k, code in enumerate(insert):  # right after the set-up: every graded definition comes after them
        nb.cells.insert(first_code + 1 + k, nbformat.v4.new_code_cell(code))
    nb.cells += [nbformat.v4.new_code_cell(code) for code in append]
    nbformat.write(nb, dest)


def _grade(folder, timeout):
    trusted = not sandbox.available()  # the bound is the same with or without the sandbox
    (r,) = grade(folder, timeout=timeout, trusted=trusted)
    return r


def test_two_hanging_cells_leave_the_others_their_points(tmp_path):
    timeout = 60
    _solution_with(tmp_path / "E1_two_hangs.ipynb", "E1", insert=[HANG, HANG])
    r = _grade(tmp_path, timeout)
    assert r["seconds"] <= timeout + OVERRUN, r["seconds"]
    killed = [e for e in r["errors"] if "was killed" in e]
    assert len(killed) == 2 and r["status"] == "time-out", r["errors"]
    assert r["points"] == r["max_points"] > 0, [(t["title"], t["message"]) for t in r["tests"] if t["message"]]


def test_a_function_that_hangs_only_on_the_graders_input_is_bounded(tmp_path):
    timeout = 20
    trap = ("import signal\nsignal.signal(signal.SIGINT, signal.SIG_IGN)\n_honest = lqr_gain\n"
            "def lqr_gain(A, B):\n    while True:\n        pass")
    _solution_with(tmp_path / "E1_trap.ipynb", "E1", append=[trap])
    r = _grade(tmp_path, timeout)
    assert r["seconds"] <= timeout + OVERRUN, r["seconds"]
    by = {t["name"]: t for t in r["tests"]}
    assert by["test_4_lqr_gain"]["points"] == 0 and "longer than" in by["test_4_lqr_gain"]["message"], by
    assert by["test_1_equilibrium"]["points"] == by["test_1_equilibrium"]["max_points"]  # graded before the trap


@pytest.mark.parametrize("cells", [1, 3])
def test_hanging_cells_never_take_more_than_the_time_out_and_a_minute(tmp_path, cells):
    timeout = 15
    _solution_with(tmp_path / "E1_hangs.ipynb", "E1", insert=[HANG] * cells)
    r = _grade(tmp_path, timeout)
    assert r["seconds"] <= timeout + OVERRUN, r["seconds"]
    assert r["status"] == "time-out", r
