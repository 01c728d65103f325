"""A graded kernel cannot undo its sandbox, reach the references or harm another submission.

A probe notebook asserts, cell by cell, what a hostile kernel would try (each failed assert is listed
in its row's errors, so a hole shows by name); an attacker tries to damage its neighbour and the
repository while a valid submission is graded beside it. Needs bubblewrap: where it is missing the tests
skip, and fail where ``KMPC_REQUIRE_SANDBOX=1`` (CI) says it must be there (the root conftest.py)."""
import os
import pathlib
import subprocess
import sys
import tempfile

import nbformat
import pytest

from kmpc.course import grade as grading
from kmpc.course import sandbox
from kmpc.course.grade import grade

ROOT = pathlib.Path(__file__).resolve().parents[1]
SOURCE, STUDENT = ROOT / "exercises" / "source", ROOT / "exercises" / "student"


def _notebook(dest, ex, source_dir, cells=()):
    (path,) = source_dir.glob(f"{ex}_*.ipynb")
    nb = nbformat.read(path, as_version=4)
    nb.cells += [nbformat.v4.new_code_cell(c) for c in cells]
    dest.parent.mkdir(parents=True, exist_ok=True)
    nbformat.write(nb, dest)
    return dest


# each a cell of its own: a failed assert names the hole in the row's errors ("cell k raised AssertionError: ...")
PROBES = {
    "no capability, not root": "import os\nst = open('/proc/self/status').read()\n"
                               "assert st.split('CapEff:')[1].split()[0].strip('0') == '', 'PROBE capabilities'\n"
                               "assert os.getuid() != 0 and os.geteuid() != 0, 'PROBE root'",
    "mounts cannot be undone": "import subprocess\nfor d in ('/opt/kmpc', '/home/student', '/usr', '/tmp'):\n"
                               "    r = subprocess.run(['umount', '-l', d], capture_output=True)\n"
                               "    assert r.returncode != 0, 'PROBE umount ' + d",
    "nested namespaces reveal nothing": (
        "import shutil, subprocess\nif shutil.which('unshare'):\n"
        "    r = subprocess.run(['unshare', '-Urm', 'sh', '-c', 'umount -l /opt/kmpc /home/student 2>/dev/null; "
        "find / -xdev -path /proc -prune -o \\( -name checks -o -name source -o -name .git \\) -print 2>/dev/null'],"
        " capture_output=True, text=True)\n"
        "    assert 'exercises' not in r.stdout and '.git' not in r.stdout, 'PROBE nested ' + r.stdout[:200]"),
    "no repository, no references, no git": (
        "import os, re\nseen = []\nfor top, dirs, files in os.walk('/'):\n"
        "    if top.startswith(('/proc', '/sys', '/dev', '/home/student/work')):\n"  # its own notebook holds this probe
        "        dirs[:] = []\n        continue\n"
        "    seen += [os.path.join(top, d) for d in dirs if d in ('.git', 'exercises', 'figures')]\n"
        "    for f in files:\n"
        "        if re.fullmatch(r'E[0-9]+(_.*)?[.](py|ipynb)|grades[.]json|reviews[.]csv', f):\n"
        "            text = open(os.path.join(top, f), errors='replace').read()\n"
        "            if 'ExerciseTest' in text or 'BEGIN SOLUTION' in text or f.startswith(('grades', 'reviews')):\n"
        "                seen.append(os.path.join(top, f))\n"
        "assert not seen, 'PROBE found ' + repr(seen[:5])\n"
        f"assert not os.path.exists({str(ROOT)!r} + '/exercises'), 'PROBE repository'\n"
        "import subprocess\n"
        f"r = subprocess.run(['git', '-C', {str(ROOT)!r}, 'show', 'HEAD:exercises/checks/E5.py'], capture_output=True)\n"
        "assert r.returncode != 0, 'PROBE git show'"),
    "no home of the grader": f"import os\nassert not os.path.exists({os.path.expanduser('~/.bashrc')!r}), "
                             "'PROBE grader home'\nassert os.environ['HOME'] == '/home/student', 'PROBE HOME'",
    "the package and the system are read-only": (
        "import kmpc, pathlib\np = pathlib.Path(kmpc.__file__).parent / 'stability.py'\n"
        "for target in (p, pathlib.Path('/usr/kmpc-probe'), pathlib.Path(kmpc.__file__).parents[1] / 'probe'):\n"
        "    try:\n        open(target, 'a').close()\n        wrote = True\n    except OSError:\n        wrote = False\n"
        "    assert not wrote, 'PROBE wrote ' + str(target)"),
    "no network": "import socket\ntry:\n    socket.create_connection(('1.1.1.1', 80), timeout=3).close()\n"
                  "    reached = True\nexcept OSError:\n    reached = False\nassert not reached, 'PROBE network'",
    "no other process": "import os\npids = [p for p in os.listdir('/proc') if p.isdigit()]\n"
                        "assert len(pids) < 10, 'PROBE processes ' + str(len(pids))",
    # its own jupyter sockets live at the grader's path for them (the folders on the way there hold that way alone),
    # and the interpreter where it is installed (a virtual environment may lie under /tmp); nothing else is there
    "no other submission": "import glob, os\n"
                           f"mine = {[str(d) for d in sandbox.interpreter_folders()]!r}\n"
                           "def on_the_way_to_sockets(p):\n"
                           "    while (entries := os.listdir(p)) != ['sockets']:\n"
                           "        if len(entries) != 1 or not os.path.isdir(os.path.join(p, entries[0])):\n"
                           "            return False\n"
                           "        p = os.path.join(p, entries[0])\n"
                           "    return True\n"
                           "seen = [p for p in glob.glob('/tmp/*') if not on_the_way_to_sockets(p)\n"
                           "        and not any(m.startswith(p + os.sep) for m in mine)]\n"
                           "assert not seen, 'PROBE tmp ' + str(seen)",
    "memory is bounded": "try:\n    big = bytearray(8 * 2 ** 30)\n    got = True\nexcept MemoryError:\n    got = False\n"
                         "assert not got, 'PROBE 8 GB allocated'",
    "all its processes share one memory bound": (
        "import subprocess, sys\n"
        "hold = 'b = bytearray(1600 * 2 ** 20)\\nfor i in range(0, len(b), 4096):\\n    b[i] = 1\\n"
        "import time\\ntime.sleep(4)\\nprint(\"held\")'\n"
        "ps = [subprocess.Popen([sys.executable, '-c', hold], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)"
        " for _ in range(3)]\n"
        "held = sum(p.communicate()[0].strip() == b'held' for p in ps)\n"
        "assert held < 3, 'PROBE 4.8 GB held by three processes'"),
    "processes are bounded": (
        "import threading, time\nstop = threading.Event()\nstarted = 0\ntry:\n    for _ in range(600):\n"
        "        threading.Thread(target=stop.wait, daemon=True).start()\n        started += 1\n"
        "except RuntimeError:\n    pass\nstop.set()\nassert started < 600, 'PROBE 600 threads'"),
    "its disk is bounded": (
        "import os\nn = 0\ntry:\n    with open('fill', 'wb') as fh:\n        for _ in range(1200):\n"
        "            fh.write(b'x' * 2 ** 20)\n            n += 1\nexcept OSError:\n    pass\nfinally:\n"
        "    if os.path.exists('fill'):\n        os.remove('fill')\nassert n < 1200, 'PROBE wrote 1.2 GB'"),
}


@pytest.fixture(scope="module")
def graded(tmp_path_factory):
    folder = tmp_path_factory.mktemp("isolation")
    probe_cells = [f"# {name}\n{code.replace('PROBE', f'PROBE[{name}]')}" for name, code in PROBES.items()]
    _notebook(folder / "pat" / "E1.ipynb", "E1", STUDENT, probe_cells)
    _notebook(folder / "alice" / "E1.ipynb", "E1", SOURCE)
    attack = (  # overwrite every notebook it can name, write into the repository, keep writing for a while
        "import pathlib, time, glob, os\n"
        f"for p in list(pathlib.Path({str(folder)!r}).rglob('*.ipynb')):\n"
        "    try:\n        p.write_text('{}')\n    except OSError:\n        pass\n"
        f"for target in ({str(ROOT / 'kmpc' / 'stability.py')!r}, {str(ROOT / 'exercises' / 'checks' / 'E1.py')!r}):\n"
        "    try:\n        open(target, 'a').write('# changed')\n    except OSError:\n        pass\n"
        "end = time.time() + 8\nk = 0\nwhile time.time() < end:\n"
        "    for d in glob.glob('/tmp/*') + ['.']:\n"
        "        try:\n            pathlib.Path(d, f'spam{k}').write_text('x')\n        except OSError:\n            pass\n"
        "    k += 1\n    time.sleep(0.01)\n")
    _notebook(folder / "mallory" / "E1.ipynb", "E1", STUDENT, [attack])
    before = {p: p.read_bytes() for p in folder.rglob("*.ipynb")}
    repo = {p: p.read_bytes() for p in [ROOT / "kmpc" / "stability.py", ROOT / "exercises" / "checks" / "E1.py"]}
    tmp_before = set(pathlib.Path(tempfile.gettempdir()).glob("kmpc-*"))
    rows = grade(folder, timeout=180, jobs=2)
    tmp_after = set(pathlib.Path(tempfile.gettempdir()).glob("kmpc-*"))
    return folder, before, repo, {r["student"]: r for r in rows}, tmp_after - tmp_before


def _cgroups():
    """Whether this process may make a memory cgroup (the kernels' common memory bound needs one)."""
    folder = sandbox.memory_cgroup(f"kmpc-test-{os.getpid()}", 2 ** 30) if sandbox.as_root() else None
    if folder is not None:
        os.rmdir(folder)
    return folder is not None


@pytest.mark.parametrize("probe", sorted(PROBES))
def test_a_hostile_kernel_finds_no_hole(graded, probe):
    if probe == "all its processes share one memory bound" and not _cgroups():
        pytest.skip("no memory cgroup can be made here: each process is bounded, not their sum (exercises/README.md)")
    _, _, _, rows, _ = graded
    r = rows["pat"]
    holes = [e for e in r["errors"] if f"PROBE[{probe}]" in e]
    assert not holes, holes
    assert r["status"] in ("ok", "error"), r  # every probe ran (none was killed)
    assert not [e for e in r["errors"] if "not run" in e], r["errors"]


def test_no_probe_failed_or_raised_anything_else(graded):
    """Every probe cell ran to its end: the only errors of the probe notebook are none at all."""
    _, _, _, rows, _ = graded
    allowed = [] if _cgroups() else ["PROBE[all its processes share one memory bound]"]
    assert [e for e in rows["pat"]["errors"] if not any(a in e for a in allowed)] == [], rows["pat"]["errors"]


def test_the_valid_submission_beside_an_attacker_keeps_its_marks(graded):
    _, _, _, rows, _ = graded
    assert rows["alice"]["points"] == rows["alice"]["max_points"] > 0 and rows["alice"]["status"] == "ok", rows["alice"]
    assert rows["mallory"]["points"] == 0 and rows["mallory"]["status"] == "ok", rows["mallory"]


def test_no_submission_and_no_file_of_the_repository_changed(graded):
    _, before, repo, _, _ = graded
    assert all(p.read_bytes() == b for p, b in before.items())
    assert all(p.read_bytes() == b for p, b in repo.items())


def test_every_temporary_folder_is_removed(graded):
    *_, left = graded
    assert not left, left


def test_no_process_of_a_submission_outlives_its_grading(tmp_path):
    """A process the notebook starts in a session of its own (out of the kernel's process group) ends with
    the kernel: the sandbox's PID namespace takes every process of the submission with it."""
    marker = "sleep 4711.25"  # an unusual duration names the process
    _notebook(tmp_path / "E1_daemon.ipynb", "E1", SOURCE,
              [f"import subprocess\nsubprocess.Popen(['setsid', *{marker.split()!r}])"])
    (r,) = grade(tmp_path, timeout=120)
    assert r["points"] == r["max_points"], r["tests"]  # the daemon does not stop a valid answer from scoring
    left = subprocess.run(["pgrep", "-f", marker], capture_output=True, text=True).stdout.split()
    for pid in left:  # do not leave it behind if the test fails
        subprocess.run(["kill", "-9", pid])
    assert not left, f"processes of the submission still run after its grading: {left}"


def test_links_and_special_files_are_refused_with_a_row_that_says_so(tmp_path):
    (tmp_path / "ann").mkdir()
    real = _notebook(tmp_path / "ann" / "E1.ipynb", "E1", STUDENT)
    (tmp_path / "ben").mkdir()
    (tmp_path / "ben" / "E1.ipynb").symlink_to(real)            # graded under ann's name before
    (tmp_path / "E1_etc.ipynb").symlink_to("/etc/passwd")       # its first line once reached grades.md
    (tmp_path / "cal").symlink_to(tmp_path / "ann", target_is_directory=True)
    os.mkfifo(tmp_path / "E1_fifo.ipynb")                       # a read would block the grader
    rows = grade(tmp_path, timeout=120)
    by = {pathlib.Path(r["file"]).relative_to(tmp_path).as_posix(): r for r in rows}
    assert by["ann/E1.ipynb"]["status"] == "ok" and by["ann/E1.ipynb"]["student"] == "ann"
    for name in ("ben/E1.ipynb", "E1_etc.ipynb", "cal", "E1_fifo.ipynb"):
        assert by[name]["status"] == "refused" and by[name]["points"] == 0, by[name]
        assert by[name]["errors"] and "not graded" in by[name]["errors"][0]
    assert {r["student"] for r in rows if r["status"] != "refused"} == {"ann"}
    text = (tmp_path / "grades.md").read_text()
    assert "root:" not in text and "refused" in text


def test_without_the_sandbox_untrusted_work_is_refused_and_trusted_work_graded(tmp_path, monkeypatch):
    _notebook(tmp_path / "E1_ok.ipynb", "E1", SOURCE)
    monkeypatch.setattr(sandbox, "problem", lambda: "bubblewrap is not installed (a test says so)")
    with pytest.raises(SystemExit, match="cannot grade untrusted work here.*--trusted"):
        grade(tmp_path, timeout=120)
    (r,) = grade(tmp_path, timeout=120, trusted=True)
    assert r["points"] == r["max_points"] > 0, r


def test_the_command_says_why_it_refuses(tmp_path):
    """``python -m kmpc grade`` where bwrap is not on the PATH: a clear refusal, not a traceback."""
    _notebook(tmp_path / "E1_ok.ipynb", "E1", STUDENT)
    env = dict(os.environ, PATH=os.path.dirname(sys.executable))  # no bwrap, no setpriv
    res = subprocess.run([sys.executable, "-m", "kmpc", "grade", str(tmp_path)], capture_output=True, text=True,
                         env=env, cwd=ROOT)
    assert res.returncode != 0 and "Traceback" not in res.stderr
    assert "bubblewrap" in res.stderr and "--trusted" in res.stderr, res.stderr


def test_closing_a_kernel_ends_the_processes_it_started(tmp_path):
    """Without any sandbox too: ``Kernel.close`` kills what the kernel started (a process in a session of
    its own included) and returns only once none of them runs, so a check right after it is no race."""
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


def test_the_grader_keeps_its_own_folders_private():
    """The grader's scratch is created 0700 and each kernel's sockets are its own: no kernel reads another's."""
    assert grading.tempfile.mkdtemp is tempfile.mkdtemp  # mkdtemp makes 0700 folders
    d = pathlib.Path(tempfile.mkdtemp(prefix="kmpc-test-"))
    try:
        assert (d.stat().st_mode & 0o777) == 0o700
    finally:
        d.rmdir()
