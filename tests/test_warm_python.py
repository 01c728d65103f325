"""The tests' forked interpreter (tests/warm_python.py) runs a command as a new interpreter would: its arguments,
folder, environment and exit status, the package from the copy on its PYTHONPATH, output and errors apart, a time
limit, and a new interpreter where the environment asks for libraries loaded otherwise."""
import os
import subprocess
import sys

import pytest

import warm_python

SHOW = """import json, os, sys, tempfile
import kmpc
print("noise")
print(json.dumps(dict(argv=sys.argv, cwd=os.getcwd(), var=os.environ.get("A_VAR"), kmpc=kmpc.__file__,
                      tmp=tempfile.gettempdir(), path0=sys.path[0], name=__name__, pid=os.getpid())))
print("to stderr", file=sys.stderr)
"""


@pytest.fixture
def copy(tmp_path, copy_package):
    return copy_package(tmp_path / "root")


def test_a_script_sees_its_arguments_folder_environment_and_the_copy_of_the_package(copy, tmp_path):
    (tmp_path / "tmp").mkdir()
    env = dict(os.environ, PYTHONPATH=str(copy), A_VAR="x", TMPDIR=str(tmp_path / "tmp"))
    for how in ("warm", "fresh"):
        if how == "warm":
            r = warm_python.run(["-c", SHOW, "one", "two"], cwd=copy, env=env)
        else:
            r = subprocess.run([sys.executable, "-c", SHOW, "one", "two"], cwd=copy, env=env, capture_output=True,
                               text=True)
        assert r.returncode == 0 and r.stderr.strip() == "to stderr", (how, r.stderr)
        import json
        got = json.loads(r.stdout.splitlines()[-1])
        assert r.stdout.splitlines()[0] == "noise"
        assert got["pid"] != os.getpid()
        got.pop("pid")
        assert got == dict(argv=["-c", "one", "two"], cwd=str(copy), var="x", kmpc=str(copy / "kmpc" / "__init__.py"),
                           tmp=str(tmp_path / "tmp"), path0="", name="__main__"), how


def test_a_module_runs_as_main_and_its_exit_status_and_message_come_back(copy):
    env = dict(os.environ, PYTHONPATH=str(copy))
    r = warm_python.run(["-m", "kmpc", "no-such-command"], cwd=copy, env=env)
    fresh = subprocess.run([sys.executable, "-m", "kmpc", "no-such-command"], cwd=copy, env=env, capture_output=True,
                           text=True)
    assert r.returncode == fresh.returncode == 2
    assert "invalid choice: 'no-such-command'" in r.stderr and r.stderr == fresh.stderr
    failed = warm_python.run(["-c", "raise SystemExit('python -m kmpc: a message')"], cwd=copy, env=env)
    assert failed.returncode == 1 and failed.stderr.strip() == "python -m kmpc: a message"
    raised = warm_python.run(["-c", "import kmpc\nraise ValueError('what was wrong')"], cwd=copy, env=env)
    assert raised.returncode == 1 and "ValueError: what was wrong" in raised.stderr
    with pytest.raises(ValueError, match="takes \\[.-c., script"):
        warm_python.run(["script.py"], cwd=copy, env=env)


def test_a_run_over_its_time_is_stopped_and_said_so(copy):
    with pytest.raises(subprocess.TimeoutExpired):
        warm_python.run(["-c", "import time\nprint('started', flush=True)\ntime.sleep(60)"], cwd=copy,
                        env=dict(os.environ), timeout=2)


def test_what_a_new_interpreter_gives_a_script_a_forked_one_gives_too(copy, tmp_path):
    """A ``__main__`` module of its own (what it defines pickles), fresh seeds for numpy's and torch's global
    generators, its exit handlers run, and the output of a process it left running read to the end."""
    env = dict(os.environ, PYTHONPATH=str(copy))
    code = ("import atexit, pickle, subprocess, sys, numpy, torch\n"
            "def f():\n    pass\n"
            "assert pickle.loads(pickle.dumps(f)) is f\n"
            f"atexit.register(lambda: open({str(tmp_path / 'exited')!r}, 'w').write('yes'))\n"
            "subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(1); print(\"late\")'])\n"
            "print(numpy.random.random(), torch.rand(1).item())\n")
    first, second = (warm_python.run(["-c", code], cwd=copy, env=env, timeout=60) for _ in range(2))
    assert (first.returncode, second.returncode) == (0, 0), (first.stderr, second.stderr)
    assert first.stdout.split()[-1] == "late" == second.stdout.split()[-1], "read until the last holder closed it"
    assert first.stdout.split()[:2] != second.stdout.split()[:2], "the global generators are seeded afresh"
    assert (tmp_path / "exited").read_text() == "yes"


def test_an_environment_the_libraries_load_otherwise_gets_a_new_interpreter(copy):
    """A thread count or a pinned instruction set is read when torch or OpenBLAS load, a ``PYTHON*`` variable when
    the interpreter starts: the server was started with this process's values, so a run that asks for others starts
    a real interpreter."""
    code = "import sys; print('torch' in sys.modules)"  # loaded before the run starts: a forked one
    same = warm_python.run(["-c", code], cwd=copy, env=dict(os.environ))
    others = [warm_python.run(["-c", code], cwd=copy, env=dict(os.environ, **{var: "2"}))
              for var in ("OMP_NUM_THREADS", "ATEN_CPU_CAPABILITY", "PYTHONHASHSEED")]
    loaded = [r.stdout.strip() for r in (same, *others)]
    assert loaded == ["True", "False", "False", "False"], (warm_python.differs(dict(os.environ)), same.stderr,
                                                          [r.stderr for r in others])
