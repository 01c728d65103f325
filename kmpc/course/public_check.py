"""A release's public local check: each answer's kind and shape, and whether the student started it.

:func:`form_tests` makes the test class a release's ``exercises/checks/E<k>.py`` holds (from the graded
check file's ``FORM``, :mod:`kmpc.course.assign`): it holds no reference and scores no points; the
engine (:mod:`kmpc.course.grader`) runs it and writes its table as it does the graded checks'. An answer
whose solution region still holds the student copy's defaults (:func:`untouched`) is "not started".
"""
from __future__ import annotations

import numpy as np

from .checks import STUDENT_MARK
from .grader import ExerciseTest, NotStarted
from .rpc import MISSING, LocalNamespace, RemoteFunction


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


def _lines(text):
    """The non-blank lines of ``text``, stripped."""
    return [line.strip() for line in (text or "").splitlines() if line.strip()]


def untouched(text, regions):
    """Whether ``text`` (a function's or a cell's code) still holds one of ``regions`` as the student copy
    has it: the ``# YOUR CODE HERE`` marker, then the region's defaults unchanged, then the line that
    follows the region (``None``: the end of ``text``). ``regions``: ``((defaults, after), ...)``."""
    lines = _lines(text)
    for i, line in enumerate(lines):
        if line != STUDENT_MARK:
            continue
        for defaults, after in regions:
            n = len(defaults)
            rest = lines[i + 1 + n] if i + 1 + n < len(lines) else None
            if lines[i + 1:i + 1 + n] == [d.strip() for d in defaults] and rest == (after.strip() if after else None):
                return True
    return False


def _assigns(code, name):
    """Whether the cell ``code`` assigns ``name`` at its top level (or defines it)."""
    import ast
    try:
        tree = ast.parse(code)
    except SyntaxError:
        return False
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) and node.name == name:
            return True
        targets = node.targets if isinstance(node, ast.Assign) else \
            [node.target] if isinstance(node, (ast.AugAssign, ast.AnnAssign)) else []
        if any(isinstance(n, ast.Name) and n.id == name for t in targets for n in ast.walk(t)):
            return True
    return False


def _function_source(ns, name, f):
    """The text of the notebook's function ``name`` (``f``, its handle), or None where it cannot be read."""
    import inspect
    if isinstance(ns, LocalNamespace):  # the notebook's own check: the function itself is at hand
        try:
            return inspect.getsource(ns.namespace[name])
        except (OSError, TypeError, KeyError):
            return None
    try:
        return ns._value(ns._exchange({"op": "source", "handle": f.handle}))
    except Exception:
        return None


class FormTest(ExerciseTest):
    """Base of a release's public local check: each answer's form, and whether it was started."""
    form_only = True
    graded = None   # (tests, points) the instructor's grader runs, if known

    def not_started(self, name, regions):
        """Raise :class:`NotStarted` if the code that defines ``name`` still holds one of its ``regions``
        untouched: a function's own source, or else the last cell of the notebook's history (IPython's
        ``In``) that assigns it."""
        value = self.ns.get(name, MISSING)
        if value is MISSING:
            return
        if isinstance(value, RemoteFunction):
            texts = [_function_source(self.ns, name, value)]
        else:
            history = self.ns.get("In", MISSING)
            history = self.ns.get("_ih", []) if history is MISSING else history
            cells = [c for c in (history if isinstance(history, list) else []) if isinstance(c, str)]
            texts = [next((c for c in reversed(cells) if _assigns(c, name)), None)]
        if any(t and untouched(t, regions) for t in texts):
            raise NotStarted(f"`{name}` is not started: its `{STUDENT_MARK}` is still followed by the student "
                             "copy's default lines. Replace them with your code, then run the notebook again.")


def form_tests(title, form, graded=None):
    """A test class that checks only the kind and shape of each name of ``form`` (a check file's
    ``FORM``: ``{name: (kind, arg[, regions])}`` with ``kind, arg`` one of ``('array', shape)``,
    ``('function', None)``, ``('dict', keys)``, ``('number', None)``, ``('text', None)``, ``('object', None)``
    and ``regions`` the untouched forms of the solution regions that define ``name``, see
    :func:`untouched`): the public local check of a release, which holds no reference. Its rows score
    no points: an answer's form is ok or not, a region still untouched is "not started", and the grade
    (``graded``: ``(tests, points)`` of the instructor's checks, if given) is computed on hidden inputs."""
    def make(name, spec):
        def test(self):
            if len(spec) > 2 and spec[2]:
                self.not_started(name, spec[2])
            _check_form(self, name, spec)
        test.__doc__ = f"`{name}` is defined, of the expected kind" + (" and shape" if spec[0] == "array" else "")
        return test
    tests = {f"test_{i:02d}_{name}": make(name, spec) for i, (name, spec) in enumerate(form.items(), 1)}
    return type("FormTests", (FormTest,), dict(tests, graded=None if graded is None else tuple(graded),
                                               title=f"{title} (public check of form only)"))
