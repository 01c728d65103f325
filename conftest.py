import os
import shutil
import tempfile

import pytest

# The tests and the notebooks nbval runs use the quick profile (forced: a shell's KMPC_PROFILE=paper does not
# make the suite paper-sized), a headless backend and no progress bars.
os.environ["KMPC_PROFILE"] = "quick"
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("KMPC_PROGRESS", "0")

# each pytest-xdist worker (and every process it starts) gets a temporary folder of its own: the grader's tests
# check that a grading leaves nothing behind there, which another worker's grading in progress would break
WORKER_TMP = None
if os.environ.get("PYTEST_XDIST_WORKER"):
    WORKER_TMP = tempfile.mkdtemp(prefix=f"kmpc_tests_{os.environ['PYTEST_XDIST_WORKER']}_")
    os.environ["TMPDIR"] = WORKER_TMP
    tempfile.tempdir = None


def pytest_unconfigure(config):
    if WORKER_TMP:
        shutil.rmtree(WORKER_TMP, ignore_errors=True)


def pytest_collection_modifyitems(config, items):
    """Tests that grade submissions need the sandbox (bubblewrap). Where it cannot run they are skipped with
    the reason and how to install it, and fail instead where ``KMPC_REQUIRE_SANDBOX=1`` (CI) says it must."""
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
