"""What the tests share: the session's fixtures and the ``slow`` marker.

The root ``conftest.py`` forces the quick profile for every test and notebook, keeps a notebook's cells (and a module
whose tests share a module-scoped fixture) on one pytest-xdist worker, and gives each worker a temporary folder. ``python -m pytest -m "not slow"``
is the inner loop (the unit tests, a few minutes); the whole suite adds what starts kernels, subprocesses or a
browser: every notebook under nbval, the grader's sandboxed kernels, ``reproduce`` and ``verify`` on package
copies, the book.
"""
import pathlib
import shutil

import pytest

from kmpc.systems import make_system

REPO = pathlib.Path(__file__).resolve().parent.parent

# the test modules and notebooks that run kernels, subprocesses of python -m kmpc or a browser: each a minute or more,
# in the order the workers take them up (pytest-xdist's --no-loadscope-reorder keeps it): first the grader's time-out
# tests, which mostly wait (one worker takes them all, see WAITING, and waits while the other two compute), then the
# longest first, as measured on two cores (a notebook's cells are one task: the longest notebooks go with the long
# modules, so that none of them is left for the end), the other notebooks last
SLOW_MODULES = ("test_grading_timeouts", "test_verify", "test_exercises", "06_quadrotor_closed_loop",
                "04_closed_loop_pendulum", "test_reproduce", "09_your_own_system", "test_grading_release",
                "test_cache", "test_grading_adversarial", "test_book", "test_grading_isolation", "test_exercises_e4_e6",
                "test_grading_feedback", "test_grading_reports", "test_cluster", "test_stored_outputs",
                "test_warm_python")
# modules whose tests mostly wait (on a time-out): kept on one worker (an xdist group), so that at most one worker
# waits and the others have the two cores
WAITING = ("test_grading_timeouts",)


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: starts kernels, subprocesses or a browser (deselect with -m 'not slow')")


def pytest_collection_modifyitems(config, items):
    """Mark the slow tests, each with its place in the order the workers take them up (``order``: a notebook by its
    name in SLOW_MODULES, else after them; the root conftest sorts by it), and keep the WAITING modules on one worker."""
    for item in items:
        module = getattr(item, "module", None)
        name = module.__name__.rsplit(".", 1)[-1] if module is not None else None
        if item.path.suffix == ".ipynb":
            name = item.path.stem
            item.add_marker(pytest.mark.slow(order=SLOW_MODULES.index(name) if name in SLOW_MODULES
                                             else len(SLOW_MODULES)))
        elif name in SLOW_MODULES:
            item.add_marker(pytest.mark.slow(order=SLOW_MODULES.index(name)))
        if name in WAITING:
            item.add_marker(pytest.mark.xdist_group(name))


@pytest.fixture(scope="session")
def pendulum():
    """The pendulum case study with the paper's parameters."""
    return make_system("pendulum")


@pytest.fixture(scope="session")
def copy_package():
    """``copy_package(root)``: the package copied to ``root/kmpc`` (without bytecode) for a test that edits it or runs
    commands in it; the copy's compiled libraries (``root/build/casadi``) are this checkout's, so that it compiles
    only what its own code makes differently (a library is named by a digest of all it is compiled from)."""
    def copy(root):
        shutil.copytree(REPO / "kmpc", root / "kmpc", ignore=shutil.ignore_patterns("__pycache__"))
        shared, link = REPO / "build" / "casadi", root / "build" / "casadi"
        shared.mkdir(parents=True, exist_ok=True)
        link.parent.mkdir(parents=True, exist_ok=True)
        if not link.is_symlink():
            link.symlink_to(shared, target_is_directory=True)
        return root
    return copy
