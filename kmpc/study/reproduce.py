"""``python -m kmpc reproduce``: execute every notebook in order with a profile, once per seed, each seed into a
staging folder that replaces the committed outputs only when all its notebooks have succeeded.

An interrupt (Ctrl-C, SIGTERM) at any moment ends the run within seconds: while a notebook runs, the signal
only raises a flag; the notebook's kernel (its own process group, with the worker processes it started) is
killed whether it is running, starting, or about to be launched, and the run exits with the committed
outputs unchanged. Publishing copies each file atomically, with the interrupt held off.

``--next`` runs the same into the next study (``figures/next/``, the same layout, its notebooks in
``figures/next/notebooks/``), so that a re-run of the whole study on new code is committed seed by seed while the
published study, its notebooks and the README's table stay as they are; ``--promote`` makes it the published one
once it is whole (:func:`promote`).
"""
from __future__ import annotations

import atexit
import contextlib
import hashlib
import json
import os
import pathlib
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import replace

from jupyter_client.manager import AsyncKernelManager
from tqdm import tqdm

from ..profiles import (ENV_VAR, OUTPUT_ROOT_VAR, PROFILES, ROOT, SEED_VAR, STUDY_DEFAULT, STUDY_VAR, get_profile,
                        study_profile)
from ..results import load, record
from .cluster import SCHEDULER_VAR, scheduler_address
from .report import figures_dir, write_report
from .seeds import (NOTEBOOKS, STOP_SIGNALS, made_by_this_code, made_here, other_code_seeds, promote,  # noqa: F401
                    reads_every_seed, seed_provenance)

STAGING = ROOT / "build" / "staging"
WORKER_GRACE = 10.0  # seconds the notebook's worker thread gets to clean up once its kernel is killed
CELL_TIMEOUT = 7200.0  # seconds a cell may run: a cell that never ends stops the run
                       # why: docs/decisions/2026-12-23-cell-timeout.md
# the stages ``prefetch`` computes (with what they depend on: the data, the ensemble) for the systems whose
# prediction stages a notebook uses (its metadata: "kmpc": {"prediction_stages_of": [...]})
PREFETCH = ("ensemble_weights", "test_trajectories")


def main(args):
    """Run the notebooks (``args.only``: those numbers) for ``args.seeds`` seeds from ``args.first_seed``,
    publishing each seed's outputs (:func:`run_seed`) and, for the paper profile, the report after each
    (``args.next``: into the next study; ``args.promote``: only :func:`promote`)."""
    if args.promote:
        if args.next or args.only or args.fresh or args.scheduler or args.profile not in (None, "paper"):
            raise SystemExit("--promote takes no other option: it moves the whole next study (figures/next/) into "
                             "figures/ and notebooks/")
        return promote()
    if args.next:
        os.environ[STUDY_VAR] = "next"
    if not args.cell_timeout > 0:
        raise SystemExit(f"--cell-timeout must be a positive number of seconds, got {args.cell_timeout}")
    if args.seeds < 1 or args.first_seed < 0:
        raise SystemExit(f"--seeds must be >= 1 and --first-seed >= 0, got {args.seeds} and {args.first_seed}")
    notebooks = NOTEBOOKS
    if args.only:
        notebooks = [p for p in NOTEBOOKS if p.name[:2] in args.only]
        if not notebooks:
            raise SystemExit(f"--only {' '.join(args.only)}: no notebook starts with these numbers "
                             f"(have {', '.join(p.name[:2] for p in NOTEBOOKS)})")
    name = study_profile(args.profile).name  # the main job is the paper's
    if args.scheduler:  # the kernels inherit it: their closed-loop runs go to that cluster
        os.environ[SCHEDULER_VAR] = args.scheduler
        try:
            scheduler_address()
        except ValueError as err:
            raise SystemExit(f"python -m kmpc: {err}") from None
    every_seed = [p for p in notebooks if not reads_every_seed(p)]  # what a seed other than 0 runs
    not_reproduced = []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        prof = get_profile(name, seed)
        mine = notebooks if seed == 0 else every_seed
        if not mine:
            print(f"seed {seed}: nothing to run ({', '.join(p.name for p in notebooks)} read every seed's results "
                  "and run with seed 0)")
            continue
        if not args.only and not args.fresh and made_by_this_code(prof):
            if made_here(prof):
                print(f"seed {seed}: its committed results were made by this code and these parameters, in this "
                      "clone; skipped (--fresh runs it again)")
                continue
            print(f"seed {seed}: its committed results were made by this code and these parameters, elsewhere (none "
                  "of its stages is in this clone's cache): computing them here")
        other = other_code_seeds(prof) if prof.name == "paper" and any(reads_every_seed(p) for p in mine) else []
        if other:
            raise SystemExit(
                f"seed {prof.seed}: the study in {prof.output_dir(ROOT).relative_to(ROOT)}/ holds seeds made by other code "
                f"than this checkout's (seeds {', '.join(map(str, other))}); notebooks 07 and 08 check the whole study, so "
                "this seed would fail there. To reproduce that study, check out the commit that made it (git log -1 -- "
                "figures/results.json); to make this code's study beside it, run reproduce --next (docs/reproduction.md, "
                "'A change to code'). Nothing was changed.")
        if args.fresh:
            shutil.rmtree(prof.cache_dir, ignore_errors=True)
        if not args.replace and held_by_study(prof, mine):
            if not compare_seed(prof, mine, partial=bool(args.only), cell_timeout=args.cell_timeout):
                not_reproduced.append(seed)
            continue
        run_seed(prof, mine, partial=bool(args.only), cell_timeout=args.cell_timeout)
        if prof.name == "paper":  # after each seed, so that the committed report always matches the committed results
            table = " (and the README's headline table)" if prof.study == "published" else ""
            print(f"report: {write_report(figures_dir(ROOT))}{table}")
    if not_reproduced:
        raise SystemExit(f"seeds {', '.join(map(str, not_reproduced))}: this run did not reproduce their committed "
                         "results (the leaves above); nothing committed was changed")


def held_by_study(prof, notebooks):
    """Whether the study holds ``prof``'s seed as made by some of ``notebooks`` already (a paper seed whose committed
    results record a run of one of them): a run of them then compares, and replaces nothing unless asked."""
    done = load(prof)
    ran = set(done.get("run", {}).get("notebook_seconds", {})) | \
        set(done.get("run_partial", {}).get("notebook_seconds", {}))
    return prof.name == "paper" and bool(ran & {p.name for p in notebooks})


def compare_seed(prof, notebooks, partial=False, cell_timeout=CELL_TIMEOUT):
    """Run ``notebooks`` for a seed the study holds, in staging, and compare its results with the committed ones,
    leaf by leaf, bitwise, times aside; print whether it reproduced them and change nothing committed. Returns
    whether every leaf was equal."""
    from ..results import compare_results, describe_moved

    staging, _ = stage(prof, partial)
    with kernel_environment(prof, staging):
        prefetch(prof, notebooks, staging)
        execute_all(prof, notebooks, staging, cell_timeout)
    new_path = prof.output_dir(staging) / "results.json"
    new = json.loads(new_path.read_text()) if new_path.exists() else {}
    sections = sorted({s for p in notebooks for s in recorded_sections(p)})
    n, moved, missing, added = compare_results(load(prof), new, sections)
    shutil.rmtree(staging)
    with contextlib.suppress(OSError):
        STAGING.rmdir()
    where = prof.output_dir(ROOT).relative_to(ROOT)
    if not moved and not missing:
        extra = f"; {len(added)} sections it does not hold yet ({', '.join(added)})" if added else ""
        print(f"seed {prof.seed}: reproduced: {n} result leaves of {where}/results.json bitwise equal, times aside"
              f"{extra}. Nothing committed was changed (--replace stores this run's outputs)")
        return True
    print(f"seed {prof.seed}: NOT reproduced: {len(moved)} of {n} result leaves of {where}/results.json moved, "
          f"{len(missing)} missing:\n" + "\n".join(describe_moved(moved, missing)) + "\nNothing committed was "
          "changed: --replace stores this run's numbers over the committed ones; reproduce --next makes a new study")
    return False


def recorded_sections(path):
    """The sections of ``results.json`` the notebook at ``path`` records (``record("NAME", ...)`` in its code)."""
    cells = json.loads(path.read_text())["cells"]
    code = "\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "code")
    return set(re.findall(r"record\(\s*[\"'](\w+)[\"']", code))


def run_seed(prof, notebooks, partial=False, cell_timeout=CELL_TIMEOUT):
    """Run ``notebooks`` for one profile and seed in a staging folder and publish what they wrote; on a failure or an
    interrupt exit with a message, leaving every committed file as it was and the partial outputs in staging.
    The results record the stages' provenance (:func:`seed_provenance`); a partial run adds only to results made by
    the same code, and a run during which the code changed publishes nothing."""
    made_by = seed_provenance(prof)
    if partial and load(prof) and load(prof).get("provenance") != made_by:
        raise SystemExit(f"reproduce --only adds to the committed results of seed {prof.seed}, but they were made by "
                         "other code or parameters (or do not record theirs): run the whole seed instead "
                         "(without --only); nothing was changed")
    staging, before = stage(prof, partial)
    t0 = time.time()
    with kernel_environment(prof, staging):
        # first, so that a notebook that pools the seeds by their setup (the report's) counts this one
        record("provenance", made_by, prof)
        stages_seconds = prefetch(prof, notebooks, staging)
        times = execute_all(prof, notebooks, staging, cell_timeout)
        wall = time.time() - t0
        from . import stages  # loaded by seed_provenance above: the code this run started with
        changed = stages.code_changed()
        if changed or seed_provenance(prof) != made_by:
            what = f"the code of stages {', '.join(changed)} on disk is not the code it started with" if changed \
                else "its stage keys differ before and after"
            raise SystemExit(f"the code or parameters changed while seed {prof.seed} ran ({what}): nothing committed "
                             f"was changed; run it again. Partial outputs: {staging}/")
        if partial:  # partial runs add up: their notebooks' times are merged with the earlier ones
            times = load(prof).get("run_partial", {}).get("notebook_seconds", {}) | times
            wall = float(sum(times.values()))
        record("run" if not partial else "run_partial",
               dict(notebook_seconds=times, prediction_stages_seconds=stages_seconds, total_seconds=wall), prof)
    published = publish(staging, before)
    shutil.rmtree(staging)
    with contextlib.suppress(OSError):  # the staging folder goes when no other run uses it
        STAGING.rmdir()
    print(f"seed {prof.seed} done in {wall:.0f} s; {len(published)} files updated, figures and results.json in "
          f"{prof.output_dir(ROOT)}")


def stage(prof, partial, root=STAGING):
    """A fresh staging folder for ``prof`` (under ``root``) with a copy of the committed outputs of every seed of its
    profile and of the paper's (notebook 07 reports on them), and the digests of what it holds before the run."""
    staging = root / f"{prof.name}-seed{prof.seed}"
    shutil.rmtree(staging, ignore_errors=True)
    for name in sorted({"paper", prof.name}):  # seed 0's folder holds the other seeds' folders (and the next study's)
        study = replace(PROFILES[name], study=prof.study)
        if study.output_dir(ROOT).exists():
            shutil.copytree(study.output_dir(ROOT), study.output_dir(staging),
                            ignore=shutil.ignore_patterns("cache", "notebooks", "next"))
    if not partial:  # a full run starts its results afresh; a partial one (--only) adds to the committed ones
        (prof.output_dir(staging) / "results.json").unlink(missing_ok=True)
    return staging, digests(staging)


def digests(folder):
    """``{path relative to folder: sha256}`` of every file under ``folder``."""
    return {p.relative_to(folder): hashlib.sha256(p.read_bytes()).hexdigest() for p in folder.rglob("*") if p.is_file()}


def publish(staging, before):
    """Copy every file the run wrote or changed in ``staging`` over its committed counterpart; returns them. Only
    those: a copied-in file of another seed, unchanged here, must not overwrite that seed's newer committed one."""
    after = digests(staging)
    changed = sorted(rel for rel, digest in after.items() if before.get(rel) != digest)
    handlers = {s: signal.signal(s, signal.SIG_IGN) for s in STOP_SIGNALS}  # now it would leave the outputs half-new
    try:
        for rel in changed:
            dest = ROOT / rel
            dest.parent.mkdir(parents=True, exist_ok=True)
            part = dest.with_name(dest.name + ".part")
            shutil.copy2(staging / rel, part)
            os.replace(part, dest)  # atomic: a killed run leaves each file whole, old or new
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
    return changed


@contextlib.contextmanager
def kernel_environment(prof, staging):
    """The environment the kernels inherit: profile, seed, outputs into ``staging``, no progress bars, no display."""
    values = {ENV_VAR: prof.name, SEED_VAR: str(prof.seed), STUDY_VAR: prof.study, OUTPUT_ROOT_VAR: str(staging),
              "KMPC_PROGRESS": "0", "MPLBACKEND": "Agg"}
    saved = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k)
            else:
                os.environ[k] = v


def prefetch_systems(notebooks):
    """The systems whose prediction stages the notebooks use, as their metadata declare them
    (``"kmpc": {"prediction_stages_of": ["pendulum"]}``)."""
    return sorted({s for path in notebooks for s in notebook_metadata(path).get("prediction_stages_of", [])})


def notebook_metadata(path):
    """The ``kmpc`` part of the notebook's metadata (``{}`` if none)."""
    return json.loads(path.read_text()).get("metadata", {}).get("kmpc", {})


def prefetch(prof, notebooks, staging):
    """Compute the prediction stages (:data:`PREFETCH`) of every system the notebooks need, side by side in two
    processes (each system's training takes one core), into the stage cache the notebooks then read. Not with a
    Dask scheduler (its workers would fill their own caches). Returns the seconds it took (0: nothing to do).

    It runs in a process group of its own, so that an interrupt ends it (and its workers) as it ends a kernel."""
    systems = prefetch_systems(notebooks)
    if not systems or scheduler_address():
        return 0.0
    # the longest first (the quadrotor's training), so that the two processes finish near together
    longest = lambda task: (task[1] != PREFETCH[0], task[0] != "quadrotor")
    tasks = sorted(((s, stage) for stage in PREFETCH for s in systems), key=longest)
    code = f"from kmpc.study.reproduce import compute_stages; compute_stages({prof.name!r}, {prof.seed}, {tasks!r})"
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


def add_parser(subparsers):
    profiles = sorted(PROFILES)
    r = subparsers.add_parser("reproduce", help="run every notebook with a profile, write figures/ and results.json")
    r.add_argument("--profile", choices=profiles, help=f"default ${ENV_VAR}, else {STUDY_DEFAULT}")
    r.add_argument("--only", nargs="+", metavar="NN",
                   help="run only these notebooks (e.g. 05 06), adding to the committed results")
    r.add_argument("--seeds", type=int, default=1, help="number of independent seeds to run (default 1)")
    r.add_argument("--first-seed", type=int, default=0,
                   help="first seed (default 0); seeds k >= 1 write to figures/seeds/")
    r.add_argument("--fresh", action="store_true",
                   help="clear the profile's stage cache first (recompute every stage); runs also the seeds whose "
                        "committed results this code made in this clone (else skipped: a run resumes where they end)")
    r.add_argument("--scheduler", metavar="ADDRESS",
                   help="a Dask scheduler (tcp://HOST:8786): the closed-loop runs go to that cluster (default: 2 local "
                        "processes)")
    r.add_argument("--cell-timeout", type=float, default=CELL_TIMEOUT, metavar="SECONDS",
                   help=f"the most a notebook cell may run before the run stops (default {CELL_TIMEOUT:.0f} s)")
    r.add_argument("--replace", action="store_true",
                   help="a seed the study holds is re-run and compared, and nothing committed changes; with --replace "
                        "this run's outputs replace the committed ones")
    r.add_argument("--next", action="store_true",
                   help="write the next study (figures/next/, the same layout) instead of the published one: a re-run "
                        "of the whole study on new code, committed seed by seed")
    r.add_argument("--promote", action="store_true",
                   help="make the next study the published one (figures/, the stored notebooks, the README's table) "
                        "once it holds every seed and sensitivity entry of the published one, made by this code")
    r.set_defaults(main=main)
