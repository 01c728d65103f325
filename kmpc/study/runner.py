"""Running the notebooks of a seed in kernels that an interrupt ends: the environment the kernels inherit, the
prediction stages computed first (the prefetch), each notebook's execution and what stopped it.

An interrupt (Ctrl-C, SIGTERM) at any moment ends a run within seconds: while a notebook runs, the signal only raises
a flag; the notebook's kernel (its own process group, with the worker processes it started) is killed whether it is
running, starting, or about to be launched. :mod:`kmpc.study.reproduce` and :mod:`kmpc.study.verify` run seeds with it.
"""
from __future__ import annotations

import atexit
import contextlib
import json
import os
import pathlib
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time

from jupyter_client.manager import AsyncKernelManager
from tqdm import tqdm

from ..profiles import ENV_VAR, OUTPUT_ROOT_VAR, SEED_VAR, STUDY_VAR, get_profile
from .cluster import environment, scheduler_address
from .seeds import STOP_SIGNALS, notebook_metadata

# the stages ``prefetch`` computes (with what they depend on: the data, the ensemble) for the systems whose
# prediction stages a notebook uses (its metadata: "kmpc": {"prediction_stages_of": [...]})
PREFETCH = ("ensemble_weights", "test_trajectories")
CELL_TIMEOUT = 7200.0  # seconds a cell may run: a cell that never ends stops the run
# why: docs/decisions/2026-12-23-cell-timeout.md
WORKER_GRACE = 10.0  # seconds the notebook's worker thread gets to clean up once its kernel is killed


def recorded_sections(path):
    """The sections of ``results.json`` the notebook at ``path`` records (``record("NAME", ...)`` in its code)."""
    cells = json.loads(path.read_text())["cells"]
    code = "\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "code")
    return set(re.findall(r"record\(\s*[\"'](\w+)[\"']", code))


def kernel_environment(prof, staging):
    """The environment the kernels inherit: profile, seed, outputs into ``staging``, no progress bars, no display."""
    return environment({ENV_VAR: prof.name, SEED_VAR: str(prof.seed), STUDY_VAR: prof.study,
                        OUTPUT_ROOT_VAR: str(staging), "KMPC_PROGRESS": "0", "MPLBACKEND": "Agg"})


def prefetch_systems(notebooks):
    """The systems whose prediction stages the notebooks use, as their metadata declare them
    (``"kmpc": {"prediction_stages_of": ["pendulum"]}``)."""
    return sorted({s for path in notebooks for s in notebook_metadata(path).get("prediction_stages_of", [])})


def prefetch(prof, notebooks, staging):
    """Compute the prediction stages (:data:`PREFETCH`) of every system the notebooks need, side by side in two
    processes (each system's training takes one core), into the stage cache the notebooks then read. Not with a
    Dask scheduler (its workers would fill their own caches). Returns the seconds it took (0: nothing to do).

    It runs in a process group of its own, so that an interrupt ends it (and its workers) as it ends a kernel."""
    systems = prefetch_systems(notebooks)
    if not systems or scheduler_address():
        return 0.0
    # the longest first (the trainings, the one over the most samples times epochs first), so that the two processes
    # finish near together
    passes = {s: training_passes(s) for s in systems}
    longest = lambda task: (task[1] != PREFETCH[0], -passes[task[0]])
    tasks = sorted(((s, stage) for stage in PREFETCH for s in systems), key=longest)
    code = f"from kmpc.study.runner import compute_stages; compute_stages({prof.name!r}, {prof.seed}, {tasks!r})"
    log = staging / "prefetch.log"
    t0 = time.time()
    with open(log, "wb") as out:
        proc = subprocess.Popen([sys.executable, "-c", code], stdout=out, stderr=subprocess.STDOUT, start_new_session=True)

        def kill():
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        stopped = wait_or_stop(lambda: proc.poll() is None, kill)
    text = log.read_text(errors="replace")
    log.unlink()
    if stopped:
        raise SystemExit(f"reproduce interrupted while computing the prediction stages of {', '.join(systems)}: "
                         "nothing committed was changed")
    if proc.returncode != 0:
        print(text, end="", file=sys.stderr)
        raise SystemExit(f"reproduce failed while computing the prediction stages of {', '.join(systems)} "
                         f"(exit code {proc.returncode}, its output above): nothing committed was changed")
    seconds = time.time() - t0
    tqdm.write(f"prediction stages of {', '.join(systems)}: {seconds:.0f} s")
    return seconds


def training_passes(system_name):
    """How many samples the training of ``system_name``'s ensemble passes over: its training data's samples times its
    epochs (the measure of its length the prefetch orders by)."""
    from ..systems import make_system

    config = make_system(system_name).config
    return config.data.samples * config.training.epochs


def wait_or_stop(running, kill, poll=0.1):
    """Wait while ``running()``; a SIGINT or SIGTERM meanwhile ends the wait. ``kill()`` runs when the wait was
    stopped, and also when it ends by an exception (the handlers are restored either way). Returns whether a
    signal stopped it."""
    stop = threading.Event()
    handlers = {s: signal.signal(s, lambda *_: stop.set()) for s in STOP_SIGNALS}
    done = False
    try:
        while running() and not stop.wait(poll):
            pass
        done = True
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
        if stop.is_set() or not done:
            kill()
    return stop.is_set()


def compute_stages(profile, seed, tasks):
    """``tasks``, ``[(system, stage)]`` of :mod:`kmpc.study.stages`, in two local processes (the prefetch's job)."""
    from .cluster import run_tasks

    run_tasks(_compute_stage, [(profile, seed, system, stage) for system, stage in tasks], processes=2,
              desc="prediction stages", scheduler=None)


def _compute_stage(args):
    import torch

    from ..systems import make_system
    from . import stages
    profile, seed, system, stage = args
    torch.set_num_threads(1)
    getattr(stages, stage)(make_system(system), get_profile(profile, seed))


def execute_all(prof, notebooks, staging, cell_timeout=CELL_TIMEOUT):
    """Execute ``notebooks`` in order, saving each into ``staging``; ``{notebook: seconds}``. A cell that runs
    longer than ``cell_timeout`` seconds stops the run, as a failing cell does."""
    from nbclient.exceptions import CellExecutionError, CellTimeoutError, DeadKernelError  # nbclient loads slowly

    times = {}
    with tempfile.TemporaryDirectory(prefix="kmpc-kernel-") as sockets:
        for path in tqdm(notebooks, desc=f"reproduce ({prof.name}, seed {prof.seed})"):
            dest = prof.notebooks_dir(staging) / path.name
            t0 = time.time()
            try:
                execute(path, dest, os.path.join(sockets, path.stem[:2]), cell_timeout)
            except (CellExecutionError, CellTimeoutError, DeadKernelError, KeyboardInterrupt) as err:
                raise SystemExit(failure_message(err, path, dest, staging, cell_timeout)) from None
            times[path.name] = time.time() - t0
            tqdm.write(f"{path.name}: {times[path.name]:.0f} s")
    return times


def failure_message(err, notebook, dest, staging, limit=None):
    """What stopped the run, in which notebook and cell, that nothing committed changed, and where the outputs are."""
    from nbclient.exceptions import CellExecutionError, CellTimeoutError

    if isinstance(err, CellTimeoutError):
        what = (f"\nreproduce stopped in {notebook.name}, {running_cell(dest)}: it ran longer than the time limit "
                f"of a cell, {limit:.0f} s (--cell-timeout SECONDS sets another)")
    elif isinstance(err, CellExecutionError):  # nbclient's text: the cell's source and traceback
        what = f"{err}\nreproduce failed in {notebook.name}, {failed_cell(dest)}: {err.ename}: {err.evalue}"
    elif isinstance(err, KeyboardInterrupt):
        what = f"\nreproduce interrupted in {notebook.name}"
    else:
        what = f"\nreproduce stopped in {notebook.name}: its kernel died"
    return (f"{what}\nnothing committed was changed; the partial outputs are in {staging}/ "
            f"(this notebook as far as it ran: {dest})")


class KillableKernel(AsyncKernelManager):
    """A kernel manager whose launch and :meth:`kill` exclude each other: a kernel killed before its launch is
    never launched, one being launched is killed as soon as its process exists, and a running one at once."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._launch_lock, self._killed = threading.Lock(), False

    async def _async_launch_kernel(self, kernel_cmd, **kw):
        with self._launch_lock:
            if self._killed:
                raise RuntimeError("the run was interrupted before this notebook's kernel started")
            await super()._async_launch_kernel(kernel_cmd, **kw)

    def kill(self):
        """SIGKILL the kernel's process group (its own session: the kernel and the worker processes it started)."""
        with self._launch_lock:
            self._killed = True
            pgid = getattr(self.provisioner, "pgid", None) if self.has_kernel else None
            if pgid:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(pgid, signal.SIGKILL)


def execute(src, dest, sockets, cell_timeout=CELL_TIMEOUT):
    """Run the notebook ``src`` in a kernel of this interpreter, in its folder, and save it with its outputs as
    ``dest`` (also when a cell fails, to show where). IPC, not TCP: no warning about unencrypted TCP per kernel.

    nbclient runs in a worker thread (off the main thread it installs no signal handler of its own); the main
    thread waits, and a SIGINT or SIGTERM meanwhile kills the kernel and raises KeyboardInterrupt."""
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(src, as_version=4)
    km = KillableKernel(kernel_name="python3", kernel_spec_manager=current_interpreter_specs(), transport="ipc",
                        ip=sockets)
    client = NotebookClient(nb, km=km, timeout=cell_timeout, resources={"metadata": {"path": str(src.parent)}})
    failure = []
    log = open(sockets + ".kernel.log", "wb")  # the kernel process's own output: shown when the notebook fails

    def run():
        try:  # shut the kernel down afterwards, although we made its manager
            client.execute(cleanup_kc=True, stdout=log, stderr=log)
        except Exception as err:
            failure.append(err)

    worker = threading.Thread(target=run, name=src.name, daemon=True)

    def kill():
        km.kill()  # the worker then sees a dead (or no) kernel and cleans up
        worker.join(WORKER_GRACE)
    try:
        worker.start()
        stopped = wait_or_stop(worker.is_alive, kill)
    finally:
        atexit.unregister(client._cleanup_kernel)  # nbclient's exit hook would wait on a kernel that is gone
        dest.parent.mkdir(parents=True, exist_ok=True)
        nbformat.write(nb, dest)
    log.close()
    if stopped:
        raise KeyboardInterrupt
    if failure:
        print(pathlib.Path(log.name).read_text(errors="replace"), end="", file=sys.stderr)
        raise failure[0]


def _first_cell(notebook, where):
    """The first cell of the saved ``notebook`` for which ``where(cell)`` holds: its number (from 1, markdown cells
    included) and first line."""
    import nbformat

    cells = nbformat.read(notebook, as_version=4).cells
    for i, cell in enumerate(cells, 1):
        if where(cell):
            return f"cell {i} of {len(cells)} ({cell.source.splitlines()[0]})"
    return "a cell"


def running_cell(notebook):
    """The cell that was running when ``notebook`` stopped: its execution began (nbclient's timing metadata), no
    reply came."""
    def running(cell):
        timing = cell.get("metadata", {}).get("execution", {})
        return "iopub.execute_input" in timing and "shell.execute_reply" not in timing
    return _first_cell(notebook, running)


def failed_cell(notebook):
    """Which cell of the executed ``notebook`` raised."""
    return _first_cell(notebook, lambda cell: any(o.get("output_type") == "error" for o in cell.get("outputs", [])))


def current_interpreter_specs():
    """A kernel-spec manager whose every kernel is this interpreter's ipykernel (as nbval's ``--nbval-current-env``),
    so that the notebooks run with the packages of the environment that runs ``reproduce``."""
    import ipykernel.kernelspec
    from jupyter_client.kernelspec import KernelSpecManager

    class Specs(KernelSpecManager):
        def get_kernel_spec(self, kernel_name):
            return self.kernel_spec_class(resource_dir=ipykernel.kernelspec.RESOURCES,
                                          **ipykernel.kernelspec.get_kernel_dict())

    return Specs()
