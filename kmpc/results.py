"""``results.json``: every reported number, with the profile, seeds and package versions."""
from __future__ import annotations

import json
import os
import platform

from .profiles import get_profile


def versions():
    import casadi, control, numpy, scipy, torch, torchdiffeq  # noqa: E401
    return {m.__name__: m.__version__ for m in (casadi, control, numpy, scipy, torch, torchdiffeq)} | {
        "python": platform.python_version()}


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


def write_atomic(path, text):
    """Write ``text`` to ``path`` through a temporary file and a rename: an interrupted write leaves the
    old file whole."""
    tmp = path.with_name(f"{path.name}.tmp{os.getpid()}")
    tmp.write_text(text)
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
    data = load(prof)
    data["profile"], data["seed"], data["versions"] = prof.name, prof.seed, versions()
    data[section] = clean(values)
    write_atomic(path, json.dumps(data, indent=1, sort_keys=True))
