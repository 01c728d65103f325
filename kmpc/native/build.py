"""gcc builds of kmpc's C: each shared library compiled once, cached in ``build/casadi/`` under a digest of every
source it is compiled from and of the flags.

The C files beside this module are :data:`RK45_C` (the true plant, :mod:`kmpc.plant`) and :data:`MLP_C` (the MLP
kernels, :mod:`kmpc.nmpc.codegen`); both flag sets end with the CPU target (:data:`kmpc.cpu.TARGET`), so that every
machine with the study's instruction set compiles the same code.
"""
from __future__ import annotations

import hashlib
import os
import pathlib
import shutil
import subprocess
import tempfile

from ..cpu import TARGET

NATIVE = pathlib.Path(__file__).resolve().parent
RK45_C = NATIVE / "rk45.c"
MLP_C = NATIVE / "mlp.c"
NMPC_FLAGS = ("-fPIC", "-shared", "-O3", "-ffast-math") + TARGET  # the compiled NMPC: CasADi's C and mlp.c
# the true plant: plain IEEE arithmetic like numpy's, no -ffast-math, and no multiply-add fused unless rk45.c asks
PLANT_FLAGS = ("-fPIC", "-shared", "-O3", "-ffp-contract=off") + TARGET


def compile_c(stem, sources, what, flags=NMPC_FLAGS):
    """The path of a shared library ``<stem>_<digest>.so`` in ``build/casadi/`` compiled from
    ``sources``, ``[(relative path, bytes)]`` (the ``.c`` files compiled, each header found next to its
    file), by gcc with ``flags``, its digest taken over every path, every text and the flags."""
    from ..profiles import ROOT

    folder = ROOT / "build" / "casadi"
    content = b"".join(path.encode() + b"\0" + text for path, text in sources)
    digest = hashlib.sha256(content + " ".join(flags).encode()).hexdigest()[:20]
    lib = folder / f"{stem}_{digest}.so"
    if lib.exists():
        return str(lib)
    if shutil.which("gcc") is None:
        raise RuntimeError("gcc not found: the fast NMPC compiles its model with gcc. Install it "
                           "(Debian: apt-get install gcc) or use the reference formulation, method='opti'.")
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        for path, text in sources:
            (pathlib.Path(tmp) / path).parent.mkdir(parents=True, exist_ok=True)
            (pathlib.Path(tmp) / path).write_bytes(text)
        c_files = [str(pathlib.Path(tmp) / path) for path, _ in sources if path.endswith(".c")]
        out = pathlib.Path(tmp) / "lib.so"
        res = subprocess.run(["gcc", *flags, *c_files, "-o", str(out), "-lm"], capture_output=True, text=True)
        if res.returncode != 0:
            raise RuntimeError(f"gcc failed to compile the MPC ({what}):\n{res.stderr[-2000:]}")
        os.replace(out, lib)
    return str(lib)
