"""``results.json``: every reported number, with the profile, seeds, package versions and machine."""
from __future__ import annotations

import fcntl
import json
import os
import platform
import threading

from .cpu import machine
from .profiles import get_profile


LIBRARIES = ("casadi", "control", "numpy", "scipy", "torch", "torchdiffeq")


def versions():
    """The versions of the libraries the stages run, as their installed distributions say (without importing them:
    every notebook that records a result calls this, and importing torch and python-control takes seconds)."""
    from importlib.metadata import version
    return {name: version(name) for name in LIBRARIES} | {"python": platform.python_version()}


def clean(v):
    import numpy as np
    if isinstance(v, dict):
        return {str(k): clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [clean(x) for x in v]
    if isinstance(v, np.ndarray):
        return clean(v.tolist())
    if isinstance(v, (np.floating, np.integer, np.bool_)):
        return v.item()
    return v


def write_atomic(path, data):
    """Write ``data`` (text or bytes) to ``path`` through a temporary file of this process and thread and a rename:
    an interrupted write leaves the old file whole, and two writers never share a temporary file."""
    tmp = path.with_name(f"{path.name}.tmp{os.getpid()}.{threading.get_ident()}")
    tmp.write_bytes(data) if isinstance(data, bytes) else tmp.write_text(data)
    os.replace(tmp, path)


def load(profile=None) -> dict:
    """The profile's ``results.json`` (empty when there is none yet)."""
    prof = get_profile() if profile is None else profile
    path = prof.out_dir / "results.json"
    return json.loads(path.read_text()) if path.exists() else {}


def record(section: str, values: dict, profile=None) -> None:
    """Merge ``values`` under ``section`` into the profile's ``results.json``; returns nothing, so that a notebook
    ending in ``record(...)`` stores no machine-specific path in its outputs."""
    prof = get_profile() if profile is None else profile
    path = prof.out_dir / "results.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    # read, merge and write under a lock on the folder (no lock file among the results): two notebooks of one
    # profile run at once (the tests' workers) would otherwise each write back what they read, losing a section
    folder = os.open(path.parent, os.O_RDONLY)
    try:
        fcntl.flock(folder, fcntl.LOCK_EX)
        data = load(prof)
        data["profile"], data["seed"], data["versions"], data["machine"] = prof.name, prof.seed, versions(), machine()
        data[section] = clean(values)
        write_atomic(path, json.dumps(data, indent=1, sort_keys=True))
    finally:
        os.close(folder)


# what differs between two runs of one seed by the clock or the machine alone: left out when results are compared
META_SECTIONS = ("run", "run_partial", "machine", "versions", "provenance", "code_digests", "profile", "seed")
TIMING_LEAVES = ("ratio_of_medians", "over_period_pct")  # besides every leaf named *_ms: solve times


def leaves(d, path=()):
    """``{path: value}`` of every leaf of the nested dicts and lists ``d``."""
    if isinstance(d, dict):
        return {k: v for key, x in d.items() for k, v in leaves(x, path + (str(key),)).items()}
    if isinstance(d, list):
        return {k: v for i, x in enumerate(d) for k, v in leaves(x, path + (str(i),)).items()}
    return {path: d}


def is_timing(path):
    """Whether the leaf at ``path`` is a time measured (a solve time, or a share or ratio of them)."""
    return path[-1].endswith("_ms") or path[-1] in TIMING_LEAVES


def compare_results(committed, new, sections=None):
    """Compare the results ``new`` with ``committed`` leaf by leaf, bitwise, in ``sections`` (default every section
    ``new`` holds), meta data and times aside. Returns ``(n_compared, moved, missing, added)``: the leaves compared,
    those that differ (``[(path, committed, new)]``), those ``committed`` holds and ``new`` lacks, and the sections
    ``new`` holds that ``committed`` lacks."""
    sections = [s for s in (sections if sections is not None else new) if s not in META_SECTIONS]
    old = {k: v for s in sections if s in committed for k, v in leaves(committed[s], (s,)).items() if not is_timing(k)}
    now = {k: v for s in sections if s in new for k, v in leaves(new[s], (s,)).items() if not is_timing(k)}
    moved = [(k, old[k], now[k]) for k in sorted(old) if k in now and old[k] != now[k]]
    missing = sorted(k for k in old if k not in now)
    added = sorted(s for s in sections if s in new and s not in committed)
    return len(old), moved, missing, added


def describe_moved(moved, missing, limit=12):
    """Lines naming the leaves that moved (with their values) and those missing, at most ``limit`` of each."""
    lines = [f"  {'/'.join(k)}: {a!r} -> {b!r}" for k, a, b in moved[:limit]]
    lines += [f"  ... and {len(moved) - limit} more"] if len(moved) > limit else []
    lines += [f"  {'/'.join(k)}: missing" for k in missing[:limit]]
    return lines
