"""The exercises' own files: where their check files are and how they load, and the markers of the
solution regions in their source notebooks. What the engine (:mod:`kmpc.course.grader`), the student
copies and releases (:mod:`kmpc.course.assign`) and the withheld package (:mod:`kmpc.course.withhold`)
share; it imports none of them."""
from __future__ import annotations

import importlib
import importlib.machinery
import importlib.util
import re
import sys

from ..profiles import ROOT

# a source notebook's solution region, and what the student copy puts there instead
BEGIN, END, DEFAULT = "# BEGIN SOLUTION", "# END SOLUTION", "# STUDENT DEFAULT:"
STUDENT_MARK = "# YOUR CODE HERE"

CHECKS_DIR = ROOT / "exercises" / "checks"
CHECKS_PACKAGE = "exercise_checks"  # the check files load as its submodules, so they import each other relatively
EXERCISE_FILE = re.compile(r"E(\d+)\.py")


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
