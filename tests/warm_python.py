"""``python -c SCRIPT`` and ``python -m MODULE ARGS`` for the tests, in a process forked from one that has already
imported the numeric libraries (multiprocessing's forkserver, its ``set_forkserver_preload``).

Each run of a test that computes stages in a package copy used to start a new interpreter, and each spent 3.5-4 s of
CPU importing torch, python-control, scipy and CasADi before its own work. A forked child starts with those libraries
loaded and nothing of ``kmpc``: it imports the package from the copy it is given (``PYTHONPATH``, as a new
interpreter would), with that run's environment, working folder and arguments. What a test checks about a command is
the same; a test of what a process *loads* (``sys.modules``) must start a real interpreter instead.

``run(argv, cwd, env, timeout)`` returns a :class:`subprocess.CompletedProcess` (text output) like
``subprocess.run(..., capture_output=True, text=True)``, and raises :class:`subprocess.TimeoutExpired` the same way.
"""
from __future__ import annotations

import atexit
import multiprocessing
import os
import subprocess
import sys
import tempfile

# imported once by the server: what every stage, kernel build and command of the package loads (none of kmpc)
PRELOAD = ["numpy", "scipy.integrate", "scipy.signal", "casadi", "torch", "torchdiffeq", "control", "matplotlib.pyplot"]
# what these libraries read from the environment when they load (the instruction sets kmpc.cpu pins, the thread
# counts, matplotlib's backend): a run whose environment differs in one of them starts a real interpreter
AT_LOAD = ("ATEN_CPU_CAPABILITY", "MKL_ENABLE_INSTRUCTIONS", "OPENBLAS_CORETYPE", "OMP_NUM_THREADS", "MKL_NUM_THREADS",
           "OPENBLAS_NUM_THREADS", "MPLBACKEND")

_server = None  # (the forkserver context, the AT_LOAD values it loaded the libraries with)


def _context(env):
    """The forkserver (started with this process's environment on first use), or None where ``env`` differs from
    the one it loaded the libraries with."""
    global _server
    if _server is None:
        import kmpc  # noqa: F401  (importing kmpc pins the instruction sets, kmpc.cpu: the server loads torch pinned)
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload(PRELOAD)
        _server = context, {k: os.environ.get(k) for k in AT_LOAD}
        atexit.register(_stop)
    context, loaded = _server
    return context if all(env.get(k) == v for k, v in loaded.items()) else None


def _stop():
    """Stop the server and wait for it, so that the CPU of the runs it forked counts as this process's children's
    (``time -v``, ``getrusage``). Python's own tests stop it so (``ForkServer._stop``); where a later Python lacks
    that method the server ends with this process as before, only uncounted."""
    from multiprocessing import forkserver
    stop = getattr(forkserver._forkserver, "_stop", None)
    if stop is not None:
        stop()


def _child(argv, cwd, env, out_path, err_path):
    """In the forked process: this run's environment, folder, output files and import path, then the command."""
    import runpy
    for fd, path in ((1, out_path), (2, err_path)):
        f = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
        os.dup2(f, fd)
        os.close(f)
    sys.stdout = open(1, "w", closefd=False, buffering=1)
    sys.stderr = open(2, "w", closefd=False, buffering=1)
    os.environ.clear()
    os.environ.update(env)
    os.chdir(cwd)
    tempfile.tempdir = None  # as a new interpreter: the temporary folder from this run's TMPDIR
    for name in [m for m in sys.modules if m == "kmpc" or m.startswith("kmpc.")]:
        del sys.modules[name]
    extra = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    sys.path[:] = ["" if argv[0] == "-c" else os.getcwd(), *extra, *[p for p in sys.path if p not in extra]]
    if argv[0] == "-c":
        sys.argv = ["-c", *argv[2:]]
        exec(compile(argv[1], "<string>", "exec"), {"__name__": "__main__", "__builtins__": __builtins__})
    else:
        sys.argv = [argv[1], *argv[2:]]
        runpy.run_module(argv[1], run_name="__main__", alter_sys=True)


def run(argv, cwd, env, timeout=None):
    """``python *argv`` (``-c SCRIPT ...`` or ``-m MODULE ...``) in folder ``cwd`` with environment ``env``."""
    argv = list(argv)
    if len(argv) < 2 or argv[0] not in ("-c", "-m"):
        raise ValueError(f"warm_python.run takes ['-c', script, ...] or ['-m', module, ...], not {argv[:2]}")
    context = _context(env)
    if context is None:
        return subprocess.run([sys.executable, *argv], cwd=cwd, env=env, capture_output=True, text=True,
                              timeout=timeout)
    with tempfile.TemporaryDirectory(prefix="warm_python_") as tmp:
        out_path, err_path = os.path.join(tmp, "out"), os.path.join(tmp, "err")
        proc = context.Process(target=_child, args=(argv, str(cwd), dict(env), out_path, err_path))
        proc.start()
        proc.join(timeout)
        timed_out = proc.is_alive()
        if timed_out:
            proc.kill()
            proc.join()
        read = lambda p: open(p, errors="replace").read() if os.path.exists(p) else ""
        out, err = read(out_path), read(err_path)
    if timed_out:
        raise subprocess.TimeoutExpired([sys.executable, *argv], timeout, output=out, stderr=err)
    return subprocess.CompletedProcess([sys.executable, *argv], proc.exitcode, out, err)
