"""``python -m kmpc clean``: remove the stage-cache entries (:mod:`kmpc.study.stages`, keyed by :mod:`kmpc.study.keys`)
that no current key names: those of code, parameters, profiles or seeds that changed."""
from __future__ import annotations

import shutil

from ..profiles import ENV_VAR, PROFILES, ROOT, SEED_VAR, STUDY_DEFAULT, get_profile, study_profile
from ..systems import SYSTEMS, make_system
from .cluster import held
from .keys import STAGES, stage_key


def current_cache_keys(profile):
    """``{'<system>_<stage>': key}`` that the current code, parameters and profile point to."""
    return {f"{s}_{st}": stage_key(make_system(s), st, profile) for s in SYSTEMS for st in STAGES}


def clean_stale(profile, dry_run=False):
    """Remove (or with ``dry_run`` only list) the files in ``profile``'s cache that no current key names."""
    folder = profile.cache_dir
    if not folder.exists():
        return []
    keep = current_cache_keys(profile)
    # a stage's file (.pkl), the journal of its interrupted run (.partial, kmpc.study.cluster.journal) and the file
    # its makers lock (.lock, kmpc.study.cluster.alone)
    entry = lambda p: p.name.endswith((".pkl", ".lock")) if p.is_file() else p.name.endswith(".partial")
    name_key = lambda p: p.name.split(".")[:2]
    stale = sorted(p for p in folder.iterdir() if entry(p) and keep.get(name_key(p)[0]) != name_key(p)[1]
                   and not (p.name.endswith(".lock") and held(p)))  # a process of other code making it now
    if not dry_run:
        for p in stale:
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
    return stale


def cached_seeds(name):
    """The seeds of profile ``name`` that have a stage cache."""
    base = ROOT / "build" / name
    return [0] + sorted(int(p.parent.name[4:]) for p in base.glob("seed*/cache") if p.parent.name[4:].isdigit())


def add_parser(subparsers):
    c = subparsers.add_parser("clean", help="remove stage-cache entries whose inputs (code, parameters, profile, "
                                            "seed) changed")
    c.add_argument("--profile", choices=sorted(PROFILES), help=f"default ${ENV_VAR}, else {STUDY_DEFAULT}")
    c.add_argument("--all-seeds", action="store_true", help=f"every seed with a cache (default: ${SEED_VAR}, else 0)")
    c.add_argument("--dry-run", action="store_true", help="list what would be removed, remove nothing")
    c.set_defaults(main=main)


def main(args):
    """Remove (or with ``--dry-run`` list) the stage-cache entries whose key no longer matches their inputs."""
    name = study_profile(args.profile).name
    seeds = cached_seeds(name) if args.all_seeds else [get_profile(name).seed]
    removed = [p for seed in seeds for p in clean_stale(get_profile(name, seed), dry_run=args.dry_run)]
    verb = "would remove" if args.dry_run else "removed"
    for p in removed:
        print(f"{verb} {p}")
    print(f"{verb} {len(removed)} stale cache entries ({name}, seeds {', '.join(map(str, seeds))})")
