"""What the tests share: the session's fixtures and the ``slow`` marker.

The root ``conftest.py`` forces the quick profile for every test and notebook, and gives each pytest-xdist worker a
temporary folder of its own. ``python -m pytest -m "not slow"``
is the inner loop (the unit tests, a few minutes); the whole suite adds what starts kernels, subprocesses or a
browser: every notebook under nbval, the grader's sandboxed kernels, ``reproduce`` and ``verify`` on package
copies, the book.
"""
import pytest

from kmpc.systems import make_system

# the test modules that run kernels, subprocesses of python -m kmpc or a browser: each a minute or more
SLOW_MODULES = {"test_book", "test_cache", "test_cluster", "test_exercises", "test_exercises_e4_e6",
                "test_grading_adversarial", "test_grading_feedback", "test_grading_isolation", "test_grading_release",
                "test_grading_reports", "test_grading_timeouts", "test_reproduce", "test_verify",
                "test_stored_outputs"}


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: starts kernels, subprocesses or a browser (deselect with -m 'not slow')")


def _shares_a_fixture(item):
    """Whether ``item`` uses a fixture made once for its module or class (a graded folder, a trained ensemble)."""
    info = getattr(item, "_fixtureinfo", None)
    return info is not None and any(defs[-1].scope in ("module", "class", "package")
                                    for defs in info.name2fixturedefs.values() if defs)


def pytest_collection_modifyitems(config, items):
    # pytest-xdist (-n 2 --dist loadgroup): a notebook's cells run in one kernel in order, and a module whose tests
    # share a module-scoped fixture makes it once: each stays on one worker; every other test goes where there is room
    together = {item.path for item in items if item.path.suffix == ".ipynb" or _shares_a_fixture(item)}
    for item in items:
        module = getattr(item, "module", None)
        if item.path.suffix == ".ipynb" or (module is not None and module.__name__.rsplit(".", 1)[-1] in SLOW_MODULES):
            item.add_marker(pytest.mark.slow)
        if item.path in together:
            item.add_marker(pytest.mark.xdist_group(item.path.name))


@pytest.fixture(scope="session")
def pendulum():
    """The pendulum case study with the paper's parameters."""
    return make_system("pendulum")
