"""``python -c SCRIPT`` and ``python -m MODULE ARGS`` for the tests, in a process forked from one that has already
imported the numeric libraries (multiprocessing's forkserver, its ``set_forkserver_preload``).

Each run of a test that computes stages in a package copy used to start a new interpreter, and each spent 3.5-4 s of
CPU importing torch, python-control, scipy and CasADi before its own work. A forked child starts with those libraries
loaded and nothing of ``kmpc``: it imports the package from the copy it is given (``PYTHONPATH``, as a new
interpreter would), with that run's environment, working folder, arguments, a ``__main__`` module of its own, a new
interpreter's import path, freshly seeded numpy and torch generators and its exit handlers run. Its output is read
until every process holding it has closed it, as ``subprocess.run`` reads a pipe.

What a fork cannot give: the interpreter's own start-up (its flags and ``PYTHON*`` variables, its string-hash seed,
shared by every forked run) and the state a library took when it loaded. So a run whose environment differs from
the server's in a variable read at start-up or when the libraries load starts a real interpreter, and a test of what
a process *loads* (``sys.modules``) or of what must not depend on the hash seed starts one itself.

``run(argv, cwd, env, timeout)`` returns a :class:`subprocess.CompletedProcess` (text output) like
``subprocess.run(..., capture_output=True, text=True)``, and raises :class:`subprocess.TimeoutExpired` the same way.
"""
from __future__ import annotations

import atexit
import json
import multiprocessing
import multiprocessing.forkserver
import os
import runpy
import subprocess
import sys
import tempfile
import threading
import time
import traceback
import types

# imported once by the server: what every stage, kernel build and command of the package loads (none of kmpc)
PRELOAD = ["numpy", "scipy.integrate", "scipy.signal", "casadi", "torch", "torchdiffeq", "control", "matplotlib.pyplot"]
# variables read when the interpreter starts or the libraries load (the interpreter's flags, the thread counts and
# instruction sets of OpenMP, MKL, OpenBLAS, numpy and torch, kmpc.cpu's pins among them, matplotlib's backend and
# folders, the dynamic loader): a run whose environment differs from the server's in one starts a real interpreter
AT_LOAD = ("PYTHON", "OMP_", "KMP_", "MKL_", "OPENBLAS_", "GOTO", "NPY_", "ATEN_", "TORCH_", "MPL", "LD_", "HOME")
PER_RUN = ("PYTHONPATH",)  # read by the forked process itself

_server = None  # (the forkserver context, the server's environment, a new interpreter's default import path)


def _loaded(env):
    return {k: v for k, v in env.items() if k.startswith(AT_LOAD) and k not in PER_RUN}


def _context(env):
    """The forkserver (started now with this process's environment), or None where ``env`` differs from the one it
    loaded the libraries with."""
    global _server
    if _server is None:
        import kmpc  # noqa: F401  (importing kmpc pins the instruction sets, kmpc.cpu: the server loads torch pinned)
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload(PRELOAD)
        multiprocessing.forkserver.ensure_running()
        plain = {k: v for k, v in os.environ.items() if k not in PER_RUN}
        path = json.loads(subprocess.run([sys.executable, "-c", "import json, sys; print(json.dumps(sys.path))"],
                                         env=plain, capture_output=True, text=True, check=True).stdout)
        _server = context, _loaded(os.environ), path[1:]  # without the script's folder ('' for -c)
        atexit.register(_stop)
    return None if differs(env) else _server[0]


def differs(env):
    """The variables read at start-up or load that ``env`` sets otherwise than the server was started with."""
    if _server is None:
        return []
    loaded, asked = _server[1], _loaded(env)
    return sorted(k for k in loaded.keys() | asked.keys() if loaded.get(k) != asked.get(k))


def _stop():
    """Stop the server and wait for it, so that the CPU of the runs it forked counts as this process's children's
    (``time -v``, ``getrusage``). Python's own tests stop it so (``ForkServer._stop``); where a later Python lacks
    that method the server ends with this process as before, only uncounted."""
    stop = getattr(multiprocessing.forkserver._forkserver, "_stop", None)
    if stop is not None:
        stop()


def _child(argv, cwd, env, default_path, out, err):
    """In the forked process: this run's environment, folder, output pipes and import path, then the command."""
    import numpy  # loaded already: the server's preload
    import torch
    for conn, fd in ((out, 1), (err, 2)):
        os.dup2(conn.fileno(), fd)
        conn.close()
    sys.stdout = open(1, "w", closefd=False, buffering=1, encoding=sys.__stdout__.encoding,
                      errors=sys.__stdout__.errors)
    sys.stderr = open(2, "w", closefd=False, buffering=1, encoding=sys.__stderr__.encoding,
                      errors=sys.__stderr__.errors)
    os.environ.clear()
    os.environ.update(env)
    os.chdir(cwd)
    tempfile.tempdir = None  # as a new interpreter: the temporary folder from this run's TMPDIR
    numpy.random.seed()      # the global generators a new interpreter seeds afresh (Python's random is, after a fork)
    torch.seed()
    for name in [m for m in sys.modules if m == "kmpc" or m.startswith("kmpc.")]:
        del sys.modules[name]
    extra = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    sys.path[:] = ["" if argv[0] == "-c" else os.getcwd(), *extra, *default_path]
    try:
        if argv[0] == "-c":
            sys.argv = ["-c", *argv[2:]]
            main = types.ModuleType("__main__")
            main.__dict__.update(__builtins__=__builtins__, __loader__=None, __annotations__={})
            sys.modules["__main__"] = main
            exec(compile(argv[1], "<string>", "exec"), main.__dict__)
        else:
            sys.argv = [argv[1], *argv[2:]]
            runpy.run_module(argv[1], run_name="__main__", alter_sys=True)
    except SystemExit:
        raise
    except BaseException:
        traceback.print_exc()  # as the interpreter prints it, without the forked process's own frames
        sys.exit(1)
    finally:
        atexit._run_exitfuncs()


def _drain(conn, into):
    """Read ``conn`` until every process that holds its other end has closed it."""
    chunks = []
    try:
        while True:
            chunk = os.read(conn.fileno(), 65536)
            if not chunk:
                break
            chunks.append(chunk)
    finally:
        conn.close()
    into.append(b"".join(chunks))


def run(argv, cwd, env, timeout=None, fresh=False):
    """``python *argv`` (``-c SCRIPT ...`` or ``-m MODULE ...``) in folder ``cwd`` with environment ``env``; in a new
    interpreter where ``fresh`` (a test of what a new interpreter loads, or of what must not depend on the hash
    seed)."""
    argv = list(argv)
    if len(argv) < 2 or argv[0] not in ("-c", "-m"):
        raise ValueError(f"warm_python.run takes ['-c', script, ...] or ['-m', module, ...], not {argv[:2]}")
    context = None if fresh else _context(env)
    if context is None:
        return subprocess.run([sys.executable, *argv], cwd=cwd, env=env, capture_output=True, text=True,
                              timeout=timeout)
    deadline = None if timeout is None else time.monotonic() + timeout
    pipes = [context.Pipe(duplex=False) for _ in range(2)]  # (read end, write end) for stdout and stderr
    proc = context.Process(target=_child, args=(argv, str(cwd), dict(env), _server[2], pipes[0][1], pipes[1][1]))
    proc.start()
    for _, write in pipes:
        write.close()  # the child holds its own copies: the reads end when it and what it started close them
    got = [[], []]
    readers = [threading.Thread(target=_drain, args=(read, into), daemon=True) for (read, _), into in zip(pipes, got)]
    for t in readers:
        t.start()
    left = lambda: None if deadline is None else max(0.0, deadline - time.monotonic())
    proc.join(left())
    for t in readers:
        t.join(left())
    timed_out = proc.is_alive() or any(t.is_alive() for t in readers)
    if proc.is_alive():
        proc.kill()
        proc.join()
    text = lambda parts: parts[0].decode(errors="replace") if parts else ""
    if timed_out:
        raise subprocess.TimeoutExpired([sys.executable, *argv], timeout, output=text(got[0]), stderr=text(got[1]))
    return subprocess.CompletedProcess([sys.executable, *argv], proc.exitcode, text(got[0]), text(got[1]))
