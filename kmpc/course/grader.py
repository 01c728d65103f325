"""A thin grader on unittest for the exercises (``exercises/``), in the manner of underactuated's.

Each exercise's checks are a ``unittest.TestCase`` in ``exercises/checks/E<k>.py`` (named by that
file's ``TESTS``), whose tests read the notebook's variables (``self.ns``); a test's ``@weight`` is
its points, ``@timeout`` its time limit in seconds. A failing test says what is wrong and where to
look. In a notebook::

    from kmpc.course import check
    check("E1", globals())

prints points per test and the message of each failure; ``results=path`` also writes them as JSON
(what :func:`kmpc.course.grade.grade` reads). The check files hold the reference solutions; the
package holds none.
"""
from __future__ import annotations

import contextlib
import importlib
import importlib.machinery
import importlib.util
import json
import re
import signal
import sys
import textwrap
import threading
import traceback
import unittest

import numpy as np

from ..profiles import ROOT

CHECKS_DIR = ROOT / "exercises" / "checks"
CHECKS_PACKAGE = "exercise_checks"  # the check files load as its submodules, so they import each other relatively
EXERCISE_FILE = re.compile(r"E(\d+)\.py")


# ----- the exercises' checks, loaded from exercises/checks/ -----

def exercises():
    """The exercises that have a check file ``exercises/checks/E<k>.py``: ``['E1', 'E2', ...]``."""
    found = [(int(m.group(1)), p.stem) for p in CHECKS_DIR.glob("E*.py") if (m := EXERCISE_FILE.fullmatch(p.name))]
    return [stem for _, stem in sorted(found)]


def load_checks(name):
    """The module ``exercises/checks/<name>.py`` (``'E1'``, ``'_common'``, ...), loaded once per process."""
    module_name = f"{CHECKS_PACKAGE}.{name}"
    if module_name in sys.modules:
        return sys.modules[module_name]
    path = CHECKS_DIR / f"{name}.py"
    if not path.is_file():
        raise ValueError(f"unknown exercise {name!r}: its checks, {path}, are missing "
                         f"(exercises with checks: {exercises()})")
    if CHECKS_PACKAGE not in sys.modules:
        package = importlib.machinery.ModuleSpec(CHECKS_PACKAGE, None, is_package=True)
        package.submodule_search_locations = [str(CHECKS_DIR)]
        sys.modules[CHECKS_PACKAGE] = importlib.util.module_from_spec(package)
    spec = importlib.util.spec_from_file_location(module_name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[module_name]
        raise
    return module


def exercise_tests(exercise):
    """The test class of ``exercise``: ``TESTS`` of ``exercises/checks/<exercise>.py``."""
    module = load_checks(exercise)
    if not hasattr(module, "TESTS"):
        raise ValueError(f"{module.__file__} defines no TESTS (the exercise's test class)")
    return module.TESTS


# ----- the framework -----

def weight(points):
    """Points a test is worth."""
    def mark(f):
        f.weight = points
        return f
    return mark


def timeout(seconds):
    """Time limit of a test in seconds (enforced in the main thread)."""
    def mark(f):
        f.timeout = seconds
        return f
    return mark


class GradingTimeout(Exception):
    pass


@contextlib.contextmanager
def time_limit(seconds):
    """Raise :class:`GradingTimeout` in the main thread after ``seconds`` (no limit elsewhere)."""
    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "SIGALRM"):
        yield
        return

    def handler(signum, frame):
        raise GradingTimeout(f"the test took longer than {seconds} s")
    old = signal.signal(signal.SIGALRM, handler)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


class ExerciseTest(unittest.TestCase):
    """Base of the exercises' tests; ``self.ns`` is the notebook's namespace."""
    longMessage = False
    title = ""
    ns: dict = {}

    def get(self, name):
        if name not in self.ns:
            self.fail(f"`{name}` is not defined: run the cell that defines it (and every cell above it).")
        return self.ns[name]

    def array(self, name, shape, value=None):
        """``ns[name]`` as a float array of ``shape`` (or fail saying what it is instead)."""
        v = self.get(name) if value is None else value
        try:
            a = np.asarray(v.detach() if hasattr(v, "detach") else v, dtype=float)
        except (TypeError, ValueError):
            self.fail(f"`{name}` must be a numpy array of shape {shape}, got {type(v).__name__}.")
        if a.shape != tuple(shape):
            if a.size == int(np.prod(shape)) and a.shape != tuple(shape)[::-1]:
                return a.reshape(shape)
            self.fail(f"`{name}` has shape {a.shape}, expected {tuple(shape)}.")
        if not np.all(np.isfinite(a)):
            self.fail(f"`{name}` holds NaN or inf.")
        return a

    def function(self, name):
        f = self.get(name)
        if not callable(f):
            self.fail(f"`{name}` must be a function, got {type(f).__name__}.")
        return f


def test_names(cls):
    return sorted(n for n in dir(cls) if n.startswith("test_"))


def _title(cls, name):
    """A test's title: the first line of its docstring."""
    return (getattr(cls, name).__doc__ or name).strip().splitlines()[0]


def _points(cls, name):
    return getattr(getattr(cls, name), "weight", 1)


class _Result(unittest.TestResult):
    def __init__(self):
        super().__init__()
        self.outcome = None

    def addFailure(self, test, err):
        self.outcome = ("fail", err)

    def addError(self, test, err):
        self.outcome = ("error", err)


def _is_grader_frame(frame):
    """A frame of the grader or of the checks, not of the student's code."""
    return frame.filename.endswith(("grader.py", "unittest/case.py")) or frame.filename.startswith(str(CHECKS_DIR))


def _error_message(err):
    exc_type, exc, tb = err
    if isinstance(exc, GradingTimeout):
        return f"{exc}: look for a loop that does far more work than asked."
    frames = [f for f in traceback.extract_tb(tb) if not _is_grader_frame(f)]
    where = f" (in `{frames[-1].name}`, line {frames[-1].lineno} of its cell)" if frames else ""
    return f"your code raised {exc_type.__name__}: {str(exc)[:300]}{where}."


def run_tests(exercise, namespace, only=None):
    """Run the tests of ``exercise`` (or those named in ``only``) on ``namespace``; one dict per test:
    ``name, title, points, max_points, message`` (message empty when the test passed)."""
    cls = exercise_tests(exercise)
    rows = []
    for name in test_names(cls):
        if only is not None and name not in only:
            continue
        points, limit = _points(cls, name), getattr(getattr(cls, name), "timeout", 60)
        case = cls(name)
        case.ns = namespace
        res = _Result()
        with time_limit(limit):
            try:
                case.run(res)
            except GradingTimeout as err:  # raised between unittest's own steps
                res.outcome = ("error", (GradingTimeout, err, None))
        if res.outcome is None:
            rows.append(dict(name=name, title=_title(cls, name), points=points, max_points=points, message=""))
            continue
        kind, err = res.outcome
        msg = str(err[1]) if kind == "fail" else _error_message(err)
        rows.append(dict(name=name, title=_title(cls, name), points=0, max_points=points, message=msg))
    return rows


def format_table(exercise, rows, width=96):
    cls = exercise_tests(exercise)
    total, most = sum(r["points"] for r in rows), sum(r["max_points"] for r in rows)
    w = max([len(r["title"]) for r in rows] + [20]) + 3
    rule = "-" * (w + 12)
    lines = [f"{exercise} · {cls.title}", f"{'test':<{w}} {'points':>8}", rule]
    for i, r in enumerate(rows, 1):
        mark = "ok" if r["points"] == r["max_points"] else "--"
        lines.append(f"{f'{i} ' + r['title']:<{w}} {r['points']:>3g} / {r['max_points']:<3g} {mark}")
        if r["message"]:
            lines += textwrap.wrap(r["message"], width, initial_indent="    ", subsequent_indent="    ")
    lines += [rule, f"{'total':<{w}} {total:>3g} / {most:g}"]
    return "\n".join(lines)


def check(exercise, namespace, results=None, quiet=False):
    """Grade ``exercise`` (``'E1'`` ... ``'E6'``) on a notebook's ``globals()``: print the table (unless
    ``quiet``) and write the rows to ``results`` (a JSON path) if given. Returns nothing, so that a
    notebook's check cell shows the table only; :func:`run_tests` returns the rows."""
    rows = run_tests(exercise, namespace)
    if not quiet:
        print(format_table(exercise, rows))
    if results is not None:
        with open(results, "w", encoding="utf-8") as fh:
            json.dump(dict(exercise=exercise, tests=rows), fh, indent=1)


def max_points():
    """``{exercise: points}``."""
    return {ex: sum(_points(exercise_tests(ex), n) for n in test_names(exercise_tests(ex))) for ex in exercises()}


def zero_results(exercise, message):
    """Rows of zero points for every test of ``exercise``, each with ``message``."""
    cls = exercise_tests(exercise)
    return [dict(name=n, title=_title(cls, n), points=0, max_points=_points(cls, n), message=message)
            for n in test_names(cls)]
