"""``python -m kmpc reproduce``: execute every notebook in order with a profile, once per seed, each seed into a
staging folder that replaces the committed outputs only when all its notebooks have succeeded.

An interrupt (Ctrl-C, SIGTERM) at any moment ends the run within seconds (:mod:`kmpc.study.runner` runs the
notebooks), and the run exits with the committed outputs unchanged. Publishing copies each file atomically, with the
interrupt held off. A seed the study holds is run and compared with its committed results, and replaces nothing
unless asked (``--replace``).

``--next`` runs the same into the next study (``figures/next/``, the same layout, its notebooks in
``figures/next/notebooks/``), so that a re-run of the whole study on new code is committed seed by seed while the
published study, its notebooks and the README's table stay as they are; ``--promote`` makes it the published one
once it is whole (:func:`promote`).
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import signal
import time
from dataclasses import replace

from ..profiles import ENV_VAR, PROFILES, ROOT, STUDY_DEFAULT, STUDY_VAR, get_profile, study_profile
from ..results import load, record
from .cluster import SCHEDULER_VAR, scheduler_address
from .report import figures_dir, write_report
from .runner import CELL_TIMEOUT, execute_all, kernel_environment, prefetch, recorded_sections
from .provenance import made_by_this_code, made_here, other_code_seeds, seed_provenance
from .seeds import NOTEBOOKS, STOP_SIGNALS, promote, reads_every_seed

STAGING = ROOT / "build" / "staging"


def main(args):
    """Run the notebooks (``args.only``: those numbers) for ``args.seeds`` seeds from ``args.first_seed``,
    publishing each seed's outputs (:func:`run_seed`) and, for the paper profile, the report after each
    (``args.next``: into the next study; ``args.promote``: only :func:`promote`). A seed the study holds is compared
    (:func:`compare_seed`) unless ``args.replace``."""
    if args.promote:
        if args.next or args.only or args.fresh or args.scheduler or args.profile not in (None, "paper"):
            raise SystemExit("--promote takes no other option: it moves the whole next study (figures/next/) into "
                             "figures/ and notebooks/")
        return promote()
    notebooks, name = checked_options(args)
    every_seed = [p for p in notebooks if not reads_every_seed(p)]  # what a seed other than 0 runs
    not_reproduced = []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        prof = get_profile(name, seed)
        mine = notebooks if seed == 0 else every_seed
        if not mine:
            print(f"seed {seed}: nothing to run ({', '.join(p.name for p in notebooks)} read every seed's results "
                  "and run with seed 0)")
            continue
        if skipped(prof, args):
            continue
        refuse_other_code(prof, mine)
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


def checked_options(args):
    """``(notebooks, profile name)`` of the run ``args`` asks for, after checking its options (and setting the
    study and the scheduler the kernels inherit); bad options exit with one line."""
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
    if args.scheduler:  # the kernels inherit it: their closed-loop runs go to that cluster
        os.environ[SCHEDULER_VAR] = args.scheduler
        try:
            scheduler_address()
        except ValueError as err:
            raise SystemExit(f"python -m kmpc: {err}") from None
    return notebooks, study_profile(args.profile).name  # the main job is the paper's


def skipped(prof, args):
    """Whether ``prof``'s seed is skipped: its committed results are a whole run of this code made in this clone
    (a run resumes where they end); says so, or that they are computed here when made elsewhere."""
    if args.only or args.fresh or not made_by_this_code(prof):
        return False
    if made_here(prof):
        print(f"seed {prof.seed}: its committed results were made by this code and these parameters, in this "
              "clone; skipped (--fresh runs it again)")
        return True
    print(f"seed {prof.seed}: its committed results were made by this code and these parameters, elsewhere (none "
          "of its stages is in this clone's cache): computing them here")
    return False


def refuse_other_code(prof, notebooks):
    """Exit before anything runs when ``notebooks`` check the whole study (07's kind) and the study holds seeds made
    by other code than this checkout's: they would fail there after the whole seed."""
    other = other_code_seeds(prof) if prof.name == "paper" and any(reads_every_seed(p) for p in notebooks) else []
    if other:
        raise SystemExit(
            f"seed {prof.seed}: the study in {prof.output_dir(ROOT).relative_to(ROOT)}/ holds seeds made by other code "
            f"than this checkout's (seeds {', '.join(map(str, other))}); notebooks 07 and 08 check the whole study, so "
            "this seed would fail there. Where the change computes the same, python -m kmpc verify shows it and "
            "records it; to reproduce that study, check out the commit that made it (git log -1 -- "
            "figures/results.json); to make this code's study beside it, run reproduce --next (docs/reproduction.md, "
            "'A change to code'). Nothing was changed.")


def held_by_study(prof, notebooks):
    """Whether the study holds ``prof``'s seed as made by some of ``notebooks`` already (a paper seed whose committed
    results record a run of one of them): a run of them then compares, and replaces nothing unless asked."""
    done = load(prof)
    ran = set(done.get("run", {}).get("notebook_seconds", {})) | \
        set(done.get("run_partial", {}).get("notebook_seconds", {}))
    return prof.name == "paper" and bool(ran & {p.name for p in notebooks})


def remake_and_compare(prof, notebooks, partial=False, cell_timeout=CELL_TIMEOUT, root=STAGING):
    """Run ``notebooks`` for ``prof`` in a fresh staging folder under ``root`` and compare the results they record
    with the committed ones (:func:`kmpc.results.compare_results`): ``(staging, (n, moved, missing, added))``."""
    from ..results import compare_results

    staging, _ = stage(prof, partial, root)
    with kernel_environment(prof, staging):
        prefetch(prof, notebooks, staging)
        execute_all(prof, notebooks, staging, cell_timeout)
    new_path = prof.output_dir(staging) / "results.json"
    new = json.loads(new_path.read_text()) if new_path.exists() else {}
    sections = sorted({s for p in notebooks for s in recorded_sections(p)})
    return staging, compare_results(load(prof), new, sections)


def compare_seed(prof, notebooks, partial=False, cell_timeout=CELL_TIMEOUT):
    """Run ``notebooks`` for a seed the study holds, in staging, and compare its results with the committed ones,
    leaf by leaf, bitwise, times aside; print whether it reproduced them and change nothing committed. Returns
    whether every leaf was equal."""
    from ..results import describe_moved

    staging, (n, moved, missing, added) = remake_and_compare(prof, notebooks, partial, cell_timeout)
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
        record("code_digests", code_digests(prof), prof)  # what verify compares a later change with
        stages_seconds = prefetch(prof, notebooks, staging)
        times = execute_all(prof, notebooks, staging, cell_timeout)
        wall = time.time() - t0
        from . import keys  # loaded by seed_provenance above: the code this run started with
        changed = keys.code_changed()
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


def code_digests(prof):
    """``{stage: digest}`` the stage keys of ``prof``'s run are made of (:func:`kmpc.study.keys.code_digest`)."""
    from . import keys
    return {st: keys.code_digest(st, prof.name) for st in keys.STAGES}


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
