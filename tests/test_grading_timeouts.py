"""A submission's grade ends however many cells hang and however the hang depends on the input, and a second
hanging cell does not cost the cells after it their points.

The hanging cells never end, so a grade that ends at all shows the time-outs working; what the tests assert is the
row's own record (its status, the cells it stopped, the points), never a wall-clock bound (every wait in the
grader has a deadline: at most the time-out plus ``kmpc.course.execute.OVERRUN``, by its design)."""
import pathlib

import nbformat
import pytest

from kmpc.course import sandbox
from kmpc.course.grade import grade

ROOT = pathlib.Path(__file__).resolve().parents[1]
SOURCE = ROOT / "exercises" / "source"

# a cell that ignores the interrupt and never returns: only killing its kernel stops it. It sleeps, so that the
# other tests have the CPU while it waits; SPIN holds the CPU as well (the same for the grader: an ignored interrupt)
HANG = "import signal, time\nsignal.signal(signal.SIGINT, signal.SIG_IGN)\nwhile True:\n    time.sleep(0.1)"
SPIN = "import signal\nsignal.signal(signal.SIGINT, signal.SIG_IGN)\nwhile True:\n    pass"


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
    r = _grade(tmp_path, timeout)  # the cells never end: that the grade ends at all is the time-out working
    killed = [e for e in r["errors"] if "was killed" in e]
    assert len(killed) == 2 and r["status"] == "time-out", r["errors"]
    assert r["points"] == r["max_points"] > 0, [(t["title"], t["message"]) for t in r["tests"] if t["message"]]


def test_a_function_that_hangs_only_on_the_graders_input_is_bounded(tmp_path):
    timeout = 20
    trap = ("import signal\nsignal.signal(signal.SIGINT, signal.SIG_IGN)\n_honest = lqr_gain\n"
            "import time\ndef lqr_gain(A, B):\n    while True:\n        time.sleep(0.1)")
    _solution_with(tmp_path / "E1_trap.ipynb", "E1", append=[trap])
    r = _grade(tmp_path, timeout)  # the function never returns: that the grade ends is its time limit working
    by = {t["name"]: t for t in r["tests"]}
    assert by["test_4_lqr_gain"]["points"] == 0 and "longer than" in by["test_4_lqr_gain"]["message"], by
    assert by["test_1_equilibrium"]["points"] == by["test_1_equilibrium"]["max_points"]  # graded before the trap


@pytest.mark.parametrize("cells, hang", [(1, SPIN), (3, HANG)], ids=["one spinning", "three sleeping"])
def test_hanging_cells_are_stopped_by_the_time_out(tmp_path, cells, hang):
    """Cells that never end: the grade ends (no wall-clock bound decides the outcome: the row's own record of the
    time-out and of each cell stopped does)."""
    timeout = 15
    _solution_with(tmp_path / "E1_hangs.ipynb", "E1", insert=[hang] * cells)
    r = _grade(tmp_path, timeout)
    assert r["status"] == "time-out", r
    assert any("was killed" in e or "time-out" in e or "interrupted" in e for e in r["errors"]), r["errors"]
