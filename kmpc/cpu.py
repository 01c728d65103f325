"""The CPU numbers are computed on, and how the study holds every machine to one instruction set.

Float results agree across CPUs only to rounding, and the training amplifies rounding (the report's 'How much is
chaos'), so the study fixes the code paths that depend on the CPU: torch's kernels, MKL and OpenBLAS through their
environment variables (:func:`pin_numeric_paths`, set when kmpc is imported), and the compiled C (the NMPC, the
true plant) through gcc's target (:data:`TARGET`). The study was made on AMD Zen 2 machines (AVX2): with these, a
seed's numbers are the same on any x86-64 CPU with AVX2 (x86-64-v3). A CPU without it computes with its own.
"""
from __future__ import annotations

import os
import platform

# the variables that hold torch's kernels, MKL and OpenBLAS to one instruction set, and their values where the CPU
# has AVX2. Measured on a CPU with AVX-512, seed 0's quadrotor ensemble and weights: bitwise the study's (made on
# Zen 2) with MKL's instructions limited to AVX2, not with MKL's reproducible mode MKL_CBWR=AVX2 (another code path)
NUMERIC_PATHS = {"ATEN_CPU_CAPABILITY": "avx2", "MKL_ENABLE_INSTRUCTIONS": "AVX2", "OPENBLAS_CORETYPE": "Haswell"}
X86_64_V3 = {"avx2", "fma", "bmi1", "bmi2", "movbe", "f16c", "abm"}  # abm: lzcnt


def cpu_info():
    """``(model name, set of flags)`` of this CPU as Linux reports them (the platform's name and no flags elsewhere)."""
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
    return cpu, flags


def _target(flags):
    """gcc's target for compiled code: x86-64-v3 tuned as the study's machines (Zen 2) where the CPU has it, else
    the CPU's own. Measured: seed 0's quadrotor test set on a CPU with AVX-512 was bitwise the study's (made on Zen 2
    with ``-march=native``) in 30 of 30 runs with these flags, in 3 of 30 with ``-march=native`` or x86-64-v3 alone
    (gcc's tuning decides how loops are vectorised, and with ``-ffast-math`` so the rounding)."""
    return ("-march=x86-64-v3", "-mtune=znver2") if X86_64_V3 <= flags else ("-march=native",)


TARGET = _target(cpu_info()[1])


def pin_numeric_paths():
    """Set :data:`NUMERIC_PATHS` in this process's environment (kept where already set, left unset on a CPU without
    AVX2), so that it and every kernel and worker it starts compute with the instruction set the study was made
    with. Returns what is set."""
    if "avx2" in cpu_info()[1]:
        for k, v in NUMERIC_PATHS.items():
            os.environ.setdefault(k, v)
    return {k: os.environ[k] for k in NUMERIC_PATHS if os.environ.get(k)}


def machine():
    """What a result records of the machine: the CPU's model, its vector extensions, the pinned numeric paths and
    the target of the compiled code."""
    cpu, flags = cpu_info()
    out = dict(cpu=cpu, simd=[x for x in ("avx2", "fma", "avx512f") if x in flags], cores=os.cpu_count())
    pinned = {k: os.environ[k] for k in NUMERIC_PATHS if os.environ.get(k)}
    if pinned:
        out["pinned"] = pinned
    out["compiled_for"] = " ".join(TARGET)
    return out
