"""Command line: ``python -m kmpc reproduce|report|bench|clean|assign|grade``."""
from __future__ import annotations

import argparse
import contextlib
import hashlib
import os
import shutil
import signal
import sys
import tempfile
import threading
import time

from .profiles import ENV_VAR, OUTPUT_ROOT_VAR, PROFILES, ROOT, SEED_VAR, get_profile

NOTEBOOKS = sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb"))
STAGING = ROOT / "build" / "staging"


def reproduce(args):
    """Execute every notebook in order with the chosen profile, once per seed, each seed into a staging folder that
    replaces the committed outputs only when all its notebooks have succeeded (see :func:`run_seed`)."""
    if args.seeds < 1 or args.first_seed < 0:
        raise SystemExit(f"--seeds must be >= 1 and --first-seed >= 0, got {args.seeds} and {args.first_seed}")
    notebooks = NOTEBOOKS
    if args.only:
        notebooks = [p for p in NOTEBOOKS if p.name[:2] in args.only]
        if not notebooks:
            raise SystemExit(f"--only {' '.join(args.only)}: no notebook starts with these numbers "
                             f"(have {', '.join(p.name[:2] for p in NOTEBOOKS)})")
    name = args.profile or os.environ.get(ENV_VAR) or "paper"  # the main job is the paper's
    if args.scheduler:  # the kernels inherit it: their closed-loop runs go to that cluster
        from .cluster import SCHEDULER_VAR, scheduler_address
        os.environ[SCHEDULER_VAR] = args.scheduler
        try:
            scheduler_address()
        except ValueError as err:
            raise SystemExit(f"python -m kmpc: {err}") from None
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        prof = get_profile(name, seed)
        if args.fresh:
            shutil.rmtree(prof.cache_dir, ignore_errors=True)
        run_seed(prof, notebooks, partial=bool(args.only))
        if prof.name == "paper":  # after each seed, so that the committed report always matches the committed results
            from .report import figures_dir, write_report
            print(f"report: {write_report(figures_dir(ROOT))} (and the README's headline table)")


def run_seed(prof, notebooks, partial=False):
    """Run ``notebooks`` for one profile and seed in a staging folder and publish what they wrote; on a failure or an
    interrupt exit with a message, leaving every committed file as it was and the partial outputs in staging."""
    staging, before = stage(prof, partial)
    t0 = time.time()
    with kernel_environment(prof, staging):
        times = execute_all(prof, notebooks, staging)
        wall = time.time() - t0
        if partial:  # partial runs add up: their notebooks' times are merged with the earlier ones
            from .results import load
            times = load(prof).get("run_partial", {}).get("notebook_seconds", {}) | times
            wall = float(sum(times.values()))
        from .results import record
        record("run" if not partial else "run_partial", dict(notebook_seconds=times, total_seconds=wall), prof)
    published = publish(staging, before)
    shutil.rmtree(staging)
    with contextlib.suppress(OSError):  # the staging folder goes when no other run uses it
        STAGING.rmdir()
    print(f"seed {prof.seed} done in {wall:.0f} s; {len(published)} files updated, figures and results.json in "
          f"{prof.output_dir(ROOT)}")


def stage(prof, partial):
    """A fresh staging folder for ``prof`` with a copy of the committed outputs of every seed of its profile and of
    the paper's (notebook 07 reports on them), and the digests of what it holds before the run."""
    staging = STAGING / f"{prof.name}-seed{prof.seed}"
    shutil.rmtree(staging, ignore_errors=True)
    for name in sorted({"paper", prof.name}):  # seed 0's folder holds the other seeds' folders
        if PROFILES[name].output_dir(ROOT).exists():
            shutil.copytree(PROFILES[name].output_dir(ROOT), PROFILES[name].output_dir(staging),
                            ignore=shutil.ignore_patterns("cache", "notebooks"))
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
    handler = signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C now would leave the outputs half-new
    try:
        for rel in changed:
            dest = ROOT / rel
            dest.parent.mkdir(parents=True, exist_ok=True)
            part = dest.with_name(dest.name + ".part")
            shutil.copy2(staging / rel, part)
            os.replace(part, dest)  # atomic: a killed run leaves each file whole, old or new
    finally:
        signal.signal(signal.SIGINT, handler)
    return changed


@contextlib.contextmanager
def kernel_environment(prof, staging):
    """The environment the kernels inherit: profile, seed, outputs into ``staging``, no progress bars, no display."""
    values = {ENV_VAR: prof.name, SEED_VAR: str(prof.seed), OUTPUT_ROOT_VAR: str(staging), "KMPC_PROGRESS": "0",
              "MPLBACKEND": "Agg"}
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


def execute_all(prof, notebooks, staging):
    """Execute ``notebooks`` in order, saving each into ``staging``; ``{notebook: seconds}``."""
    from nbclient.exceptions import CellExecutionError, DeadKernelError
    from tqdm import tqdm

    times = {}
    with tempfile.TemporaryDirectory(prefix="kmpc-kernel-") as sockets:
        for path in tqdm(notebooks, desc=f"reproduce ({prof.name}, seed {prof.seed})"):
            dest = prof.notebooks_dir(staging) / path.name
            t0 = time.time()
            try:
                execute(path, dest, os.path.join(sockets, path.stem[:2]))
            except (CellExecutionError, DeadKernelError, KeyboardInterrupt) as err:
                raise SystemExit(failure_message(err, path, dest, staging)) from None
            times[path.name] = time.time() - t0
            tqdm.write(f"{path.name}: {times[path.name]:.0f} s")
    return times


def failure_message(err, notebook, dest, staging):
    """What stopped the run, in which notebook and cell, that nothing committed changed, and where the outputs are."""
    from nbclient.exceptions import CellExecutionError

    if isinstance(err, CellExecutionError):  # nbclient's text: the cell's source and traceback
        what = f"{err}\nreproduce failed in {notebook.name}, {failed_cell(dest)}: {err.ename}: {err.evalue}"
    elif isinstance(err, KeyboardInterrupt):
        what = f"\nreproduce interrupted in {notebook.name}"
    else:
        what = f"\nreproduce stopped in {notebook.name}: its kernel died"
    return (f"{what}\nnothing committed was changed; the partial outputs are in {staging}/ "
            f"(this notebook as far as it ran: {dest})")


def execute(src, dest, sockets):
    """Run the notebook ``src`` in a kernel of this interpreter, in its folder, and save it with its outputs as
    ``dest`` (also when a cell fails, to show where). IPC, not TCP: no warning about unencrypted TCP per kernel."""
    import nbformat
    from jupyter_client.manager import AsyncKernelManager
    from nbclient import NotebookClient

    nb = nbformat.read(src, as_version=4)
    km = AsyncKernelManager(kernel_name="python3", kernel_spec_manager=current_interpreter_specs(), transport="ipc",
                            ip=sockets)
    client = NotebookClient(nb, km=km, timeout=None, resources={"metadata": {"path": str(src.parent)}})
    failure = []

    def run():
        try:
            client.execute(cleanup_kc=True)  # shut the kernel down afterwards, although we made its manager
        except Exception as err:
            failure.append(err)

    # off the main thread, nbclient installs no SIGINT handler of its own (it would kill the kernel behind our back),
    # and a Ctrl-C is a KeyboardInterrupt here
    worker = threading.Thread(target=run, name=src.name, daemon=True)
    worker.start()
    try:
        worker.join()
    except KeyboardInterrupt:
        kill_kernel(km)  # the worker then sees a dead kernel and cleans up before we leave
        worker.join()
        raise
    finally:
        dest.parent.mkdir(parents=True, exist_ok=True)
        nbformat.write(nb, dest)
    if failure:
        raise failure[0]


def kill_kernel(km):
    """Kill the kernel of ``km`` and its child processes (its own process group), if it has started."""
    pgid = getattr(km.provisioner, "pgid", None)
    if pgid:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(pgid, signal.SIGKILL)


def failed_cell(notebook):
    """Which cell of the executed ``notebook`` raised: its number (from 1, markdown cells included) and first line."""
    import nbformat

    cells = nbformat.read(notebook, as_version=4).cells
    for i, cell in enumerate(cells, 1):
        if any(o.get("output_type") == "error" for o in cell.get("outputs", [])):
            return f"cell {i} of {len(cells)} ({cell.source.splitlines()[0]})"
    return "a cell"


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


def report(args):
    from .report import write_report
    print(f"written {write_report()}")


def clean(args):
    """Remove (or with ``--dry-run`` list) the stage-cache entries whose key no longer matches their inputs."""
    from .pipeline import clean_stale

    name = args.profile or os.environ.get(ENV_VAR) or "paper"
    seeds = cached_seeds(name) if args.all_seeds else [get_profile(name).seed]
    removed = [p for seed in seeds for p in clean_stale(get_profile(name, seed), dry_run=args.dry_run)]
    verb = "would remove" if args.dry_run else "removed"
    for p in removed:
        print(f"{verb} {p}")
    print(f"{verb} {len(removed)} stale cache entries ({name}, seeds {', '.join(map(str, seeds))})")


def sensitivity(args):
    """Run the named variants' prediction claims (or, with --closed-loop, the closed-loop claims) over seeds,
    merge them into figures/sensitivity.json, rewrite the report."""
    from .report import figures_dir, write_report
    from .sensitivity import PREDICTION_VARIANTS, VARIANTS, run, run_closed_loop
    if args.variants == ["all"]:
        names = list(VARIANTS) if args.closed_loop else PREDICTION_VARIANTS
    else:
        names = args.variants
    if args.systems != ["pendulum", "quadrotor"] and not args.closed_loop:
        raise SystemExit("python -m kmpc: --systems applies to --closed-loop only (a prediction variant runs "
                         "the systems it names)")
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    try:
        if args.closed_loop:
            run_closed_loop(names, seeds, args.systems, "paper", scheduler=args.scheduler)
        else:
            run(names, seeds, "paper", scheduler=args.scheduler)
    except ValueError as err:
        raise SystemExit(f"python -m kmpc: {err}") from None
    print(f"report: {write_report(figures_dir(ROOT))}")


def cached_seeds(name):
    """The seeds of profile ``name`` that have a stage cache."""
    base = ROOT / "build" / name
    return [0] + sorted(int(p.parent.name[4:]) for p in base.glob("seed*/cache") if p.parent.name[4:].isdigit())


def check_environment():
    """Exit with a one-line message if ``$KMPC_PROFILE`` or ``$KMPC_SEED`` is set to a value no profile has."""
    try:
        get_profile()
    except ValueError as err:
        raise SystemExit(f"python -m kmpc: {err}") from None


def parser():
    ap = argparse.ArgumentParser(prog="python -m kmpc", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    profiles = sorted(PROFILES)
    r = sub.add_parser("reproduce", help="run every notebook with a profile, write figures/ and results.json")
    r.add_argument("--profile", choices=profiles, help=f"default ${ENV_VAR}, else paper")
    r.add_argument("--only", nargs="+", metavar="NN",
                   help="run only these notebooks (e.g. 05 06), adding to the committed results")
    r.add_argument("--seeds", type=int, default=1, help="number of independent seeds to run (default 1)")
    r.add_argument("--first-seed", type=int, default=0,
                   help="first seed (default 0); seeds k >= 1 write to figures/seeds/")
    r.add_argument("--fresh", action="store_true", help="clear the profile's stage cache first (recompute every stage)")
    r.add_argument("--scheduler", metavar="ADDRESS",
                   help="a Dask scheduler (tcp://HOST:8786): the closed-loop runs go to that cluster (default: 2 local processes)")
    sub.add_parser("report",
                   help="write figures/REPORT.md and README's headline table from the committed results of every seed")
    b = sub.add_parser("bench", help="NMPC solve times: paper-style formulation against ours")
    b.add_argument("--system", default="pendulum")
    b.add_argument("--steps", type=int, default=200)
    b.add_argument("--profile", choices=profiles, help=f"default ${ENV_VAR}, else quick")
    v = sub.add_parser("sensitivity", help="the paper's claims under named variants of our choices (prediction; --closed-loop)")
    v.add_argument("--variants", nargs="+", default=["headline"], metavar="NAME",
                   help="variants of kmpc.sensitivity.VARIANTS (default: headline); 'all': every one that changes the "
                        "trained models (with --closed-loop: every one)")
    v.add_argument("--seeds", type=int, default=3, help="number of seeds (default 3)")
    v.add_argument("--first-seed", type=int, default=0, help="first seed (default 0)")
    v.add_argument("--closed-loop", action="store_true",
                   help="the closed-loop claims (F3, F4) instead: every controller's closed-loop study under the variant")
    v.add_argument("--systems", nargs="+", default=["pendulum", "quadrotor"], choices=["pendulum", "quadrotor"],
                   help="with --closed-loop: the case studies (default both)")
    v.add_argument("--scheduler", metavar="ADDRESS", help="a Dask scheduler (tcp://HOST:8786); default 2 local processes")
    sub.add_parser("assign", help="write the student copies of the exercises (exercises/student/); see kmpc.course")
    sub.add_parser("grade", help="grade a folder of submitted exercise notebooks: python -m kmpc grade FOLDER")
    c = sub.add_parser("clean",
                       help="remove stage-cache entries whose inputs (code, parameters, profile, seed) changed")
    c.add_argument("--profile", choices=profiles, help=f"default ${ENV_VAR}, else paper")
    c.add_argument("--all-seeds", action="store_true", help=f"every seed with a cache (default: ${SEED_VAR}, else 0)")
    c.add_argument("--dry-run", action="store_true", help="list what would be removed, remove nothing")
    return ap


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] in (["assign"], ["grade"]):  # the course's commands: kmpc.course
        from .course import main as course_main
        return course_main(argv)
    args = parser().parse_args(argv)
    check_environment()
    if args.cmd == "reproduce":
        reproduce(args)
    elif args.cmd == "report":
        report(args)
    elif args.cmd == "clean":
        clean(args)
    elif args.cmd == "sensitivity":
        sensitivity(args)
    else:
        if args.profile:
            os.environ[ENV_VAR] = args.profile
        from .bench import main as bench_main
        bench_main(args)


if __name__ == "__main__":
    sys.exit(main())
