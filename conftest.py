import multiprocessing.util
import os
import shutil
import tempfile

import pytest

# The tests and the notebooks nbval runs use the quick profile (forced: a shell's KMPC_PROFILE=paper does not
# make the suite paper-sized), a headless backend and no progress bars.
os.environ["KMPC_PROFILE"] = "quick"
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("KMPC_PROGRESS", "0")
# one BLAS/OpenMP thread in every process of the suite (as in the study's workers, kmpc.study.cluster): three
# pytest workers with two threads each on two cores oversubscribe them, and spinning BLAS threads burn the CPU the
# others need (measured beside a long run: the regression chain took 25 s of CPU with two threads, 11.5 s with one,
# bitwise the same numbers)
from kmpc.study.cluster import ONE_THREAD  # noqa: E402 (light: no numeric library)

os.environ.update(ONE_THREAD)

# each pytest-xdist worker (and every process it starts) gets a temporary folder of its own: the grader's tests
# check that a grading leaves nothing behind there, which another worker's grading in progress would break
WORKER_TMP = None
if os.environ.get("PYTEST_XDIST_WORKER"):
    # multiprocessing's own folder (a forkserver's socket: tests/warm_python.py) stays outside it: the worker's folder
    # is removed before multiprocessing removes its own at exit
    multiprocessing.util.get_temp_dir()
    WORKER_TMP = tempfile.mkdtemp(prefix=f"kmpc_tests_{os.environ['PYTEST_XDIST_WORKER']}_")
    os.environ["TMPDIR"] = WORKER_TMP
    tempfile.tempdir = None


def pytest_unconfigure(config):
    if WORKER_TMP:
        shutil.rmtree(WORKER_TMP, ignore_errors=True)


def _shares_a_fixture(item):
    """Whether ``item`` uses a fixture made once for its module or class (a graded folder, a trained ensemble)."""
    info = getattr(item, "_fixtureinfo", None)
    return info is not None and any(defs[-1].scope in ("module", "class", "package")
                                    for defs in info.name2fixturedefs.values() if defs)


@pytest.hookimpl(trylast=True)  # after tests/conftest.py has marked the slow tests
def pytest_collection_modifyitems(config, items):
    """pytest-xdist (``-n 3 --dist loadgroup``): a notebook's cells run in one kernel in order, and a module whose
    tests share a module-scoped fixture makes it once, so each stays on one worker; every other test goes where there
    is room (here, in the root conftest, so that it holds for a run of the notebooks alone too).

    Tests that grade submissions need the sandbox (bubblewrap). Where it cannot run they are skipped with
    the reason and how to install it, and fail instead where ``KMPC_REQUIRE_SANDBOX=1`` (CI) says it must."""
    together = {item.path for item in items if item.path.suffix == ".ipynb" or _shares_a_fixture(item)}
    for item in items:
        if item.path in together:
            item.add_marker(pytest.mark.xdist_group(item.path.name))
    # the long work first, in the order tests/conftest.py gives the slow tests, the unit tests last: the workers share
    # out the long tasks at the start and fill the end with short ones (the collection's order within each part)
    slow = lambda item: item.get_closest_marker("slow")
    items.sort(key=lambda item: (0, slow(item).kwargs.get("order", 0)) if slow(item) else (1, 0))
    from kmpc.course import grade as grading
    from kmpc.course import sandbox

    if sandbox.available():
        return
    why = f"grading needs the sandbox: {sandbox.problem()}"
    needs = [item for item in items if getattr(getattr(item, "module", None), "grade", None) is grading.grade]
    if os.environ.get("KMPC_REQUIRE_SANDBOX"):
        raise pytest.UsageError(why + f"; KMPC_REQUIRE_SANDBOX is set, and {len(needs)} tests need it")
    for item in needs:
        item.add_marker(pytest.mark.skip(reason=why))
