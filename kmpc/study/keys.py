"""The stages' keys, without the stages: what each stage's cache key is made of (:data:`STAGES`), and the keys
(:func:`stage_key`, :func:`provenance`, :func:`cache_path`).

Kept apart from :mod:`kmpc.study.stages` so that a command that only names stages (``reproduce`` deciding which
seeds this code made, ``clean``, ``verify`` finding which stages changed) loads neither torch nor python-control
nor CasADi: it reads the stages' code as text (:mod:`kmpc.study.code_keys`), the settings as values.
:mod:`kmpc.study.stages` re-exports the names its users reach through it.
"""
from __future__ import annotations

import hashlib
import pathlib
from dataclasses import dataclass, fields, is_dataclass

import numpy as np

from ..cases import STAGE_CODE as CASES_CODE
from . import code_keys

STAGE = dict(data=1, test=2, closed_loop=3, train=4)
PACKAGE = pathlib.Path(__file__).resolve().parent.parent
STAGES_MODULE = PACKAGE / "study" / "stages.py"  # whose functions the stages run (StageSpec.functions)
# what a closed loop runs (CASES_CODE: the paper cases' models and tasks; native: the C and its gcc build; cpu: the
# target the NMPC and the plant are compiled for)
SIMULATION_CODE = ("systems", *CASES_CODE, "plant", "native", "simulation", "nmpc", "stability", "casadi_bridge", "cpu")


@dataclass(frozen=True)
class StageSpec:
    """What a cached stage depends on (besides the profile's name and seed)."""
    modules: tuple        # kmpc modules or sub-packages whose source it runs
    functions: tuple      # functions of kmpc.study.stages it runs
    config: tuple         # fields of system.config it reads
    sizes: tuple          # Profile fields it reads
    upstream: tuple = ()  # stages whose results it reads
    recorded: bool = True  # named in a result's provenance (:func:`provenance`)


STAGES = {
    "data": StageSpec(SIMULATION_CODE, ("training_data", "rng"), ("plant", "task", "data", "mpc"),
                      ("data_duration_scale",)),
    # cpu: the numeric libraries' instruction set, which the training's and the weights' rounding follows
    "ensemble": StageSpec(("systems", *CASES_CODE, "knode", "cpu"), ("trained_ensemble", "scaled"), ("training",),
                          ("epoch_scale",), ("data",)),
    "weights": StageSpec(("ensemble", "knode", "cpu"), ("ensemble_weights", "holdout_predictions", "scaled"),
                         ("weights",), ("epoch_scale",), ("ensemble", "data")),
    "test": StageSpec(SIMULATION_CODE, ("test_trajectories", "rng"), ("plant", "task", "mpc"),
                      ("n_test", "test_duration")),
    "closed_loop": StageSpec(SIMULATION_CODE + ("knode",),
                             ("closed_loop_runs", "prediction_models", "_worker", "_compile"),
                             ("plant", "task", "mpc"), ("n_closed_loop", "closed_loop_duration"),
                             ("ensemble", "weights")),
    # not in a result's provenance: the published seeds' provenance predates it, and seeds are pooled (the report)
    # and sensitivity entries matched by their whole provenance; verify finds its code by the results' code_digests
    "prediction": StageSpec(("systems", *CASES_CODE, "metrics", "nmpc/base", "casadi_bridge", "knode", "cpu"),
                            ("prediction_study", "_prediction_mse", "prediction_models"), ("plant", "task", "mpc"), (),
                            ("ensemble", "weights", "test"), recorded=False),
}

RECORDED = tuple(st for st, spec in STAGES.items() if spec.recorded)  # the stages a result's provenance names
def _canon(v):
    """A deterministic, exact text form of parameters (dicts sorted, arrays as nested lists)."""
    if is_dataclass(v):  # a field marked "keyed_when_set" (added after studies were made) keys only when not default
        return (type(v).__name__, tuple((f.name, _canon(getattr(v, f.name))) for f in fields(v) if not (
            f.metadata.get("keyed_when_set") and getattr(v, f.name) == f.default)))
    if isinstance(v, dict):
        return tuple(sorted((str(k), _canon(x)) for k, x in v.items()))
    if isinstance(v, (list, tuple)):
        return tuple(_canon(x) for x in v)
    if isinstance(v, np.ndarray):
        return ("array", v.shape, _canon(v.tolist()))
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return v


def _source_files(name):
    """The files of the kmpc module ``name`` (``kmpc/<name>.py``, ``nmpc/base``: a module of a sub-package) or of the
    sub-package ``name`` (every file under ``kmpc/<name>/``, sources and kernels alike), in sorted order."""
    folder = PACKAGE / name
    if not folder.is_dir():
        return [PACKAGE / f"{name}.py"]
    return sorted(p for p in folder.rglob("*") if p.is_file() and "__pycache__" not in p.parts)


_LOADED = {}  # each stage's code digest as loaded (at import, this module's end): a long run keys what it runs


def _source_digest(spec, now=False):
    """The digest by meaning (:func:`kmpc.study.code_keys.digest`) of ``spec``'s code as loaded, or ``now`` on disk."""
    if not now and spec in _LOADED:
        return _LOADED[spec]
    functions = code_keys.function_meanings(STAGES_MODULE)
    d = code_keys.digest([p for m in spec.modules for p in _source_files(m)], PACKAGE,
                         [functions.get(f) for f in spec.functions])
    if not now:
        _LOADED[spec] = d
    return d


def code_digest(stage, profile_name="paper"):
    """The digest ``stage``'s keys are made of: the oldest digest its code (as loaded) was shown to compute the same
    as on ``profile_name``'s study (:func:`kmpc.study.code_keys.canonical`), its own if none."""
    return code_keys.canonical(stage, _source_digest(STAGES[stage]), code_keys.equivalences(profile_name))


def code_changed():
    """The stages whose code on disk differs from the code this process loaded: an edit since it started. A run
    that finds any stores nothing more (its records would name code it did not run)."""
    return [name for name, spec in STAGES.items() if _source_digest(spec, now=True) != _source_digest(spec)]


def code_key(stage, digest, upstream):
    """A stage's code key: its code's ``digest`` and its upstream stages' code keys (``stage_key(..., "code")``)."""
    return hashlib.sha256(repr((stage, digest, tuple(upstream))).encode()).hexdigest()[:20]


def stage_key(system, stage, profile, part="key"):
    """The cache key of ``stage`` for ``system`` (its name and its config) under ``profile``.

    ``part="setup"``: the same without the seed (the code, the parameters and the profile's sizes: seeds
    with equal setups may be pooled); ``part="code"``: the stage's code alone, its upstream's included
    (variants of one code differ in their setup only)."""
    if part not in ("key", "setup", "code"):
        raise ValueError(f"part must be 'key', 'setup' or 'code', got {part!r}")
    spec = STAGES[stage]
    upstream = tuple(stage_key(system, u, profile, part) for u in spec.upstream)
    if part == "code":
        return code_key(stage, code_digest(stage, profile.name), upstream)
    sizes = [(name, profile.size(name, system.name)) for name in spec.sizes]
    text = repr((stage, system.name, profile.name, profile.seed if part == "key" else None, tuple(sizes),
                 tuple((c, _canon(getattr(system.config, c))) for c in spec.config),
                 code_digest(stage, profile.name), upstream))
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def provenance(system, profile, stages=None):
    """``{stage: {"key", "setup", "code"}}`` of ``system``'s ``stages`` (default all that are ``recorded``) under
    ``profile``: what a stored result records of the stages that made it (:func:`stage_key`)."""
    return {st: {part: stage_key(system, st, profile, part) for part in ("key", "setup", "code")}
            for st in (RECORDED if stages is None else stages)}


def cache_path(system, stage, profile, extra=()):
    """Where :func:`_cached` keeps ``stage`` of ``system`` under ``profile`` (``extra``: see there)."""
    key = stage_key(system, stage, profile)
    if extra:
        key += "." + hashlib.sha256(repr(_canon(extra)).encode()).hexdigest()[:8]
    return profile.cache_dir / f"{system.name}_{stage}.{key}.pkl"




for _spec in STAGES.values():  # the code as loaded (see _LOADED)
    _source_digest(_spec)
