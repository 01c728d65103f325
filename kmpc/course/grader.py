"""A thin grader on unittest for the exercises (``exercises/``), in the manner of underactuated's.

Each exercise's checks are a ``unittest.TestCase`` in ``exercises/checks/E<k>.py`` (named by that
file's ``TESTS``), whose tests read the notebook's variables and call its functions through
``self.ns`` (a :mod:`kmpc.course.bridge` namespace: plain data only, so the references, the
comparisons and the points stay in the grader's process); a test's ``@weight`` is its points,
``@timeout`` its time limit in seconds. A failing test says what is wrong and where to look; a test
that records no outcome fails. In a notebook (the student's own feedback)::

    from kmpc.course import check
    check("E1", globals())

prints points per test and the message of each failure. :func:`kmpc.course.grade.grade` runs the
same tests in its own process on what the submission's kernel answers. The check files hold the
reference solutions; the package holds none.
"""
from __future__ import annotations

import importlib
import importlib.machinery
import importlib.util
import json
import re
import sys
import textwrap
import unittest

import numpy as np

from . import remote
from .bridge import MISSING, GradingTimeout, KernelNamespace, KernelStopped, LocalNamespace, RemoteError, RemoteFunction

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


MAX_REVIEW_CHARS = 6000  # a written answer's length in the instructor's report


class AwaitingReview(Exception):
    """A test's answer that a person scores (its text is the argument)."""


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
        raise AwaitingReview(str(text)[:MAX_REVIEW_CHARS])

    def hidden_rng(self, key):
        """A generator of the grader's hidden inputs for ``key`` (an int): fresh each grading run."""
        return np.random.default_rng([key, self.ns.seed])

    def not_delegated(self, name, forbidden, step):
        """Fail if the code of function ``name`` (or, for a variable, the notebook's code) calls one of
        ``forbidden``, the package's own implementation of ``step``, the very thing being taught."""
        f = self.ns.get(name, MISSING)
        text = self.ns.source(f) if isinstance(f, RemoteFunction) else self.ns.notebook_source
        code = "\n".join(line.split("#")[0] for line in (text or "").splitlines())
        used = [n for n in forbidden if re.search(rf"\b{re.escape(n)}\b", code)]
        if used:
            self.fail(f"{'`' + name + '`' if isinstance(f, RemoteFunction) else 'your notebook'} calls "
                      f"`{used[0]}`, the package's own implementation of {step}: that is the step this exercise "
                      "teaches, so this part earns nothing. Write it yourself (the package may check your result).")

    def function(self, name):
        f = self.get(name)
        if not isinstance(f, RemoteFunction):
            self.fail(f"`{name}` must be a function, got {_type_name(f)}.")
        return f


def _type_name(v):
    return v.type_name if isinstance(v, (remote.Opaque, remote.ModuleData)) else type(v).__name__


def _check_form(case, name, spec):
    """Fail ``case`` unless ``name`` has the kind (and shape) ``spec`` of a check file's ``FORM``."""
    kind, arg = spec[0], (spec[1] if len(spec) > 1 else None)
    if kind == "array":
        v = np.asarray(case.get(name).detach() if hasattr(case.get(name), "detach") else case.get(name))
        if arg is not None:
            case.array(name, arg)
        elif v.dtype == object or v.size == 0:
            case.fail(f"`{name}` must be a non-empty numeric array.")
    elif kind == "function":
        case.function(name)
    elif kind == "dict":
        v = case.get(name)
        if not isinstance(v, dict) or (arg is not None and set(v) != set(arg)):
            case.fail(f"`{name}` must be a dict" + (f" with the keys {list(arg)}." if arg is not None else "."))
    elif kind == "number":
        try:
            float(case.get(name))
        except (TypeError, ValueError):
            case.fail(f"`{name}` must be a number.")
    elif kind == "text" and not isinstance(case.get(name), str):
        case.fail(f"`{name}` must be a string.")
    else:
        case.get(name)


def form_tests(title, form):
    """A test class that checks only the kind and shape of each name of ``form`` (a check file's
    ``FORM``: ``{name: ('array', shape) | ('function',) | ('dict', keys) | ('number',) | ('text',) |
    ('object',)}``): the public local check of a release, which holds no reference."""
    def make(name, spec):
        def test(self):
            _check_form(self, name, spec)
        test.__doc__ = f"`{name}` is defined, of the expected kind" + (" and shape" if spec[0] == "array" else "")
        return test
    tests = {f"test_{i:02d}_{name}": make(name, spec) for i, (name, spec) in enumerate(form.items(), 1)}
    return type("FormTests", (ExerciseTest,), dict(tests, title=f"{title} (public check of form only; the "
                                                                  "grade is computed on hidden inputs)"))


def test_names(cls):
    return sorted(n for n in dir(cls) if n.startswith("test_"))


def _title(cls, name):
    """A test's title: the first line of its docstring."""
    return (getattr(cls, name).__doc__ or name).strip().splitlines()[0]


def _points(cls, name):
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
        self.outcome = ("review", err[1].args[0]) if isinstance(err[1], AwaitingReview) else ("error", err)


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
        return f"your code raised {exc.type_name}: {str(exc)[:300]}{where}."
    return f"your answer could not be checked ({exc_type.__name__}: {str(exc)[:200]}): check its type and shape."


def run_tests(exercise, namespace, only=None):
    """Run the tests of ``exercise`` (or those named in ``only``) on ``namespace``; one dict per test:
    ``name, title, points, max_points, message`` (message empty when the test passed)."""
    cls = exercise_tests(exercise)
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
