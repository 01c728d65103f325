"""``results.json``: every reported number, with the profile, seeds, package versions and machine."""
from __future__ import annotations

import json
import os
import platform

from .profiles import get_profile


def versions():
    import casadi, control, numpy, scipy, torch, torchdiffeq  # noqa: E401
    return {m.__name__: m.__version__ for m in (casadi, control, numpy, scipy, torch, torchdiffeq)} | {
        "python": platform.python_version()}


def machine():
    """The CPU the numbers were computed on: its model and the vector extensions BLAS and the compiled kernels may
    use. Float results agree across CPUs only to rounding, and the training amplifies rounding (the report's
    'How much is chaos'), so two machines give two samples of the same seed."""
    cpu, flags = platform.processor() or platform.machine(), set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name":
                    cpu = value.strip()
                elif key.strip() == "flags":
                    flags = set(value.split())
                    break
    except OSError:
        pass
    out = dict(cpu=cpu, simd=[x for x in ("avx2", "fma", "avx512f") if x in flags], cores=os.cpu_count())
    pinned = {k: os.environ[k] for k in NUMERIC_PATHS if os.environ.get(k)}
    if pinned:  # the numeric libraries held to one instruction set, whatever this CPU has
        out["pinned"] = pinned
    return out


# the variables that hold torch's kernels, MKL and OpenBLAS to one instruction set, and the values the study's
# commands set where the CPU has AVX2 (the study was made on AVX2 machines: on a CPU with AVX-512, the pendulum's
# numbers are then bitwise an AVX2 machine's; the quadrotor's compiled NMPC still follows the CPU)
NUMERIC_PATHS = {"ATEN_CPU_CAPABILITY": "avx2", "MKL_CBWR": "AVX2", "OPENBLAS_CORETYPE": "Haswell"}


def pin_numeric_paths():
    """Set :data:`NUMERIC_PATHS` in this process's environment (before torch or numpy load; kept where already
    set, and left unset on a CPU without AVX2), so that it and every kernel and worker it starts compute with
    the instruction set the study was made with. Returns what is set."""
    if "avx2" in machine()["simd"]:
        for k, v in NUMERIC_PATHS.items():
            os.environ.setdefault(k, v)
    return {k: os.environ[k] for k in NUMERIC_PATHS if os.environ.get(k)}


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
    data["profile"], data["seed"], data["versions"], data["machine"] = prof.name, prof.seed, versions(), machine()
    data[section] = clean(values)
    write_atomic(path, json.dumps(data, indent=1, sort_keys=True))
