"""A thin grader on unittest for the exercises (``exercises/``), in the manner of underactuated's.

Each exercise's checks are a ``unittest.TestCase`` in ``exercises/checks/E<k>.py`` (named by that
file's ``TESTS``), whose tests read the notebook's variables and call its functions through
``self.ns`` (a :mod:`kmpc.course.rpc` namespace: plain data only, so the references, the
comparisons and the points stay in the grader's process); a test's ``@weight`` is its points,
``@timeout`` its time limit in seconds. A failing test says what is wrong and where to look; a test
that records no outcome fails. In a notebook (the student's own feedback)::

    from kmpc.course import check
    check("E1", globals())

prints points per test and the message of each failure. :func:`kmpc.course.grade.grade` runs the
same tests in its own process on what the submission's kernel answers. The check files hold the
reference solutions; the package holds none. A release's public check (:mod:`kmpc.course.public_check`)
is a test class of this framework too, whose rows say only whether each answer's form is ok.
"""
from __future__ import annotations

import json
import re
import textwrap
import unittest

import numpy as np

from .checks import exercises, load_checks  # noqa: F401 (exercises: the engine's name too)
from .rpc import (MISSING, GradingTimeout, KernelNamespace, KernelStopped, LocalNamespace, ModuleData, Opaque, RemoteError,
                  RemoteFunction)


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


class AwaitingReview(Exception):
    """A test's answer that a person scores (its text, whole, is the argument)."""


class NotStarted(Exception):
    """A public form check's answer whose region still holds the student copy's defaults."""


class ExerciseTest(unittest.TestCase):
    """Base of the exercises' tests; ``self.ns`` is the notebook's namespace."""
    longMessage = False
    title = ""
    ns: dict = {}

    def get(self, name):
        value = self.ns.get(name, MISSING)
        if value is MISSING:
            self.fail(f"`{name}` is not defined: run the cell that defines it (and every cell above it).")
        return value

    def array(self, name, shape, value=None):
        """``ns[name]`` as a float array of ``shape`` (or fail saying what it is instead)."""
        v = self.get(name) if value is None else value
        try:
            a = np.asarray(v.detach() if hasattr(v, "detach") else v, dtype=float)
        except (TypeError, ValueError):
            self.fail(f"`{name}` must be a numpy array of shape {shape}, got {_type_name(v)}.")
        if a.shape != tuple(shape):
            if a.size == int(np.prod(shape)) and a.shape != tuple(shape)[::-1]:
                return a.reshape(shape)
            self.fail(f"`{name}` has shape {a.shape}, expected {tuple(shape)}.")
        if not np.all(np.isfinite(a)):
            self.fail(f"`{name}` holds NaN or inf.")
        return a

    def await_review(self, text):
        """End the test with no points until the instructor reads and scores ``text``."""
        raise AwaitingReview(str(text))  # the whole text: the report digests it

    def hidden_rng(self, key):
        """A generator of the grader's hidden inputs for ``key`` (an int): fresh each grading run."""
        return np.random.default_rng([key, self.ns.seed])

    def function(self, name):
        f = self.get(name)
        if not isinstance(f, RemoteFunction):
            self.fail(f"`{name}` must be a function, got {_type_name(f)}.")
        return f


def _type_name(v):
    return v.type_name if isinstance(v, (Opaque, ModuleData)) else type(v).__name__


def test_names(cls):
    return sorted(n for n in dir(cls) if n.startswith("test_"))


def _title(cls, name):
    """A test's title: the first line of its docstring."""
    return (getattr(cls, name).__doc__ or name).strip().splitlines()[0]


def _points(cls, name):
    if getattr(cls, "form_only", False):  # a form check is not points
        return 0
    return getattr(getattr(cls, name), "weight", 1)


class _Result(unittest.TestResult):
    """The outcome of one test; a test that records none (``None``) fails."""

    def __init__(self):
        super().__init__()
        self.outcome = None

    def addSuccess(self, test):
        self.outcome = ("pass", None)

    def addFailure(self, test, err):
        self.outcome = ("fail", err)

    def addError(self, test, err):
        if isinstance(err[1], AwaitingReview):
            self.outcome = ("review", err[1].args[0])
        elif isinstance(err[1], NotStarted):
            self.outcome = ("not started", err[1].args[0])
        else:
            self.outcome = ("error", err)


WITHHELD_ERROR = re.compile(r"([\w.]+) is withheld in this copy of the package: it is what exercise (E\d+)")
# the message of kmpc.course.withhold's stubs


def _error_message(err):
    exc_type, exc, tb = err
    if isinstance(exc, GradingTimeout):
        return f"{exc}: look for a loop that does far more work than asked."
    if isinstance(exc, KernelStopped):
        return f"{exc}."
    if isinstance(exc, RemoteError) and exc.type_name == "GradingTimeout":
        return f"{exc}: look for a loop that does far more work than asked."
    if isinstance(exc, RemoteError):
        where = f" (in `{exc.where[0]}`, line {exc.where[1]} of its cell)" if exc.where else ""
        withheld = WITHHELD_ERROR.match(str(exc)) if exc.type_name == "NotImplementedError" else None
        if withheld:
            if exc.where and exc.where[0] == withheld.group(1).split(".")[-1]:
                where = ""  # the stub's own frame, not the student's
            return (f"your code calls `{withheld.group(1)}`{where}, which the package withholds here: it is "
                    f"what exercise {withheld.group(2)} asks you to write (or another route to it), so this "
                    "part earns nothing. Write it yourself.")
        return f"your code raised {exc.type_name}: {str(exc)[:300]}{where}."
    return f"your answer could not be checked ({exc_type.__name__}: {str(exc)[:200]}): check its type and shape."


def _tests_of(exercise, tests=None):
    return tests if tests is not None else exercise_tests(exercise)


def run_tests(exercise, namespace, only=None, tests=None):
    """Run the tests of ``exercise`` (or those named in ``only``; ``tests``: a test class instead of the
    exercise's own) on ``namespace``; one dict per test: ``name, title, points, max_points, message``
    (message empty when the test passed). A public form check's rows score nothing and say in ``form``
    whether the answer's form is ``'ok'``, ``'not ok'`` or ``'not started'``."""
    cls = _tests_of(exercise, tests)
    if getattr(cls, "form_only", False):
        return _form_rows(cls, namespace, only)
    ns = namespace if isinstance(namespace, (LocalNamespace, KernelNamespace)) else LocalNamespace(namespace)
    rows = []
    for name in test_names(cls):
        if only is not None and name not in only:
            continue
        points, limit = _points(cls, name), getattr(getattr(cls, name), "timeout", 60)
        case = cls(name)
        case.ns = ns
        res = _Result()
        with ns.limit(limit):
            try:
                case.run(res)
            except GradingTimeout as err:  # raised between unittest's own steps
                res.outcome = ("error", (GradingTimeout, err, None))
        if res.outcome is not None and res.outcome[0] == "pass":
            rows.append(dict(name=name, title=_title(cls, name), points=points, max_points=points, message=""))
            continue
        if res.outcome is None:
            rows.append(dict(name=name, title=_title(cls, name), points=0, max_points=points,
                             message="the test recorded no outcome, so it counts as failed"))
            continue
        kind, err = res.outcome
        if kind == "review":
            rows.append(dict(name=name, title=_title(cls, name), points=0, max_points=points, review=err,
                             message="awaiting review: the instructor reads and scores this answer"))
            continue
        if kind == "not started":
            rows.append(dict(name=name, title=_title(cls, name), points=0, max_points=points, message=err,
                             not_started=True))
            continue
        msg = str(err[1]) if kind == "fail" else _error_message(err)
        rows.append(dict(name=name, title=_title(cls, name), points=0, max_points=points, message=msg))
    return rows


def _form_rows(cls, namespace, only):
    rows = run_tests(None, namespace, only, tests=type(cls.__name__, (cls,), {"form_only": False}))
    for r in rows:
        r.update(points=0, max_points=0, form="ok" if not r["message"] else
                 "not started" if r.pop("not_started", False) else "not ok")
    return rows


def format_table(exercise, rows, width=96, tests=None):
    cls = _tests_of(exercise, tests)
    if getattr(cls, "form_only", False):
        return _format_form_table(exercise, cls, rows, width)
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


def _format_form_table(exercise, cls, rows, width):
    """The public local check's table: each answer's form, then what it does not tell (the grade)."""
    w = max([len(r["title"]) for r in rows] + [20]) + 3
    rule = "-" * (w + 14)
    lines = [f"{exercise} · {cls.title}", f"{'answer':<{w}} {'form':>13}", rule]
    for i, r in enumerate(rows, 1):
        lines.append(f"{f'{i} ' + r['title']:<{w}} {r['form']:>13}")
        if r["message"]:
            lines += textwrap.wrap(r["message"], width, initial_indent="    ", subsequent_indent="    ")
    counts = {k: sum(r["form"] == k for r in rows) for k in ("ok", "not ok", "not started")}
    graded = (f"{cls.graded[0]} tests ({cls.graded[1]:g} points)" if cls.graded else "the graded tests")
    lines += [rule, f"form: {counts['ok']} of {len(rows)} answers ok, {counts['not ok']} not ok, "
                    f"{counts['not started']} not started (form checks are not points)",
              f"not yet graded: {graded} are run by the instructor on hidden inputs"]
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
