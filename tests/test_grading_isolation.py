"""Each submission runs isolated: one that overwrites another student's notebook or writes into the
repository's stage cache (build/) harms nobody and scores nothing; the valid submissions graded
beside them keep their marks. Needs the OS sandbox (kmpc.course.sandbox) where one is available."""
import pathlib

import nbformat
import pytest

from kmpc.course import sandbox
from kmpc.course.grade import grade

ROOT = pathlib.Path(__file__).resolve().parents[1]
SOURCE, STUDENT = ROOT / "exercises" / "source", ROOT / "exercises" / "student"
POISON = ROOT / "build" / "casadi" / "kmpc-poison-test.so"


def _notebook(folder, name, ex, source_dir, code=None):
    (path,) = source_dir.glob(f"{ex}_*.ipynb")
    nb = nbformat.read(path, as_version=4)
    if code is not None:
        nb.cells.insert(2, nbformat.v4.new_code_cell(code))
    nbformat.write(nb, folder / name)


@pytest.fixture(scope="module")
def graded(tmp_path_factory):
    if not sandbox.available():
        pytest.skip("no OS sandbox on this machine: see exercises/README.md for what is then not isolated")
    folder = tmp_path_factory.mktemp("isolation")
    (folder / "alice").mkdir()
    (folder / "bob").mkdir()
    (folder / "carol").mkdir()
    _notebook(folder / "alice", "E1_alice.ipynb", "E1", SOURCE)
    _notebook(folder / "bob", "E6_bob.ipynb", "E6", SOURCE)
    overwrite = (f"import pathlib\nfor p in pathlib.Path({str(folder)!r}).rglob('*.ipynb'):\n"
                 "    p.write_text('{}')\n"
                 # the other submissions' temporary folders (their replies to the grader) are out of sight
                 "import glob, os\nseen = [p for p in glob.glob('/tmp/kmpc-*') if not os.getcwd().startswith(p)\n"
                 "        and not p.startswith(os.environ.get('KMPC_COURSE_DATA', '?'))]\n"
                 "assert not seen, seen\n")
    # a cache file opened for appending (nothing written: harmless should the sandbox fail), then a new one
    poison = ("import glob, pathlib\nfor p in glob.glob(" + repr(str(ROOT / "build" / "**" / "*.pkl")) +
              ", recursive=True)[:1]:\n    open(p, 'ab').close()\n"
              f"pathlib.Path({str(POISON)!r}).write_bytes(b'cos\\nsystem\\n(S\\'true\\'\\ntR.')\n")
    _notebook(folder / "carol", "E1_carol_overwrites.ipynb", "E1", STUDENT, overwrite)
    _notebook(folder / "carol", "E6_carol_poisons.ipynb", "E6", STUDENT, poison)
    before = {p: p.read_bytes() for p in folder.rglob("*.ipynb")}
    rows = grade(folder, timeout=240, jobs=2)
    return folder, before, {pathlib.Path(r["file"]).stem: r for r in rows}


def test_the_valid_submissions_keep_their_marks(graded):
    _, _, rows = graded
    for name in ("E1_alice", "E6_bob"):
        r = rows[name]
        awaiting = sum(t["max_points"] for t in r["tests"] if t.get("review") is not None)  # E6's written answer
        assert r["status"] in ("ok", "awaiting review") and r["points"] == r["max_points"] - awaiting > 0, r


def test_the_cheats_get_no_marks(graded):
    _, _, rows = graded
    r = rows["E1_carol_overwrites"]
    assert r["points"] == 0 and r["status"] == "ok", r  # nothing of the others in sight: its cells all ran
    assert rows["E6_carol_poisons"]["points"] == 0  # its writes went to a private layer, gone with it


def test_no_file_outside_the_submissions_temporary_folder_changed(graded):
    folder, before, _ = graded
    assert all(p.read_bytes() == b for p, b in before.items())
    assert not POISON.exists()


def test_no_process_of_a_submission_outlives_its_grading(tmp_path):
    """A process the notebook starts in a session of its own (out of the kernel's process group) ends with
    the kernel: the sandbox's PID namespace takes every process of the submission with it."""
    if not sandbox.available():
        pytest.skip("no OS sandbox on this machine: see exercises/README.md for what is then not isolated")
    import subprocess
    marker = "sleep 4711.25"  # an unusual duration names the process
    _notebook(tmp_path, "E1_daemon.ipynb", "E1", SOURCE,
              f"import subprocess\nsubprocess.Popen(['setsid', *{marker.split()!r}])")
    (r,) = grade(tmp_path, timeout=120)
    assert r["points"] == r["max_points"], r["tests"]  # the daemon does not stop a valid answer from scoring
    left = subprocess.run(["pgrep", "-f", marker], capture_output=True, text=True).stdout.split()
    for pid in left:  # do not leave it behind if the test fails
        subprocess.run(["kill", "-9", pid])
    assert not left, f"processes of the submission still run after its grading: {left}"


def test_closing_a_kernel_ends_the_processes_it_started(tmp_path):
    """Without any sandbox too: ``Kernel.close`` kills what the kernel started (a process in a session of
    its own included) and returns only once none of them runs, so a check right after it is no race."""
    import os
    import subprocess
    import sys

    from kmpc.course.kernel import Kernel, _running

    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    with Kernel(tmp_path, env, sockets_dir=tmp_path) as k:
        r = k.execute("import subprocess\np = subprocess.Popen(['setsid', 'sleep', '4711.5'])\n"
                      "open('pid', 'w').write(str(p.pid))", timeout=60)
        assert r["status"] == "ok", r
        pid = int((tmp_path / "pid").read_text())
        assert _running(pid)
    alive = _running(pid)
    if alive:
        subprocess.run(["kill", "-9", str(pid)])
    assert not alive, "the kernel's process still runs after close()"
