"""Which seeds were made by this code: a seed's results record the provenance of its stages (:func:`seed_provenance`),
and it counts as made by this code when they equal this checkout's (whole: when the notebooks it ran add up to its
run), and as made here when its stages are in this clone's cache.

Code that computes the same as the code that made a seed keeps its provenance: a stage's keys are made of the oldest
digest its code was shown equivalent to (:mod:`kmpc.study.code_keys`, ``python -m kmpc verify``).
"""
from __future__ import annotations

from ..profiles import ROOT
from ..results import load
from .report import figures_dir, load_results, setup_of


def seed_provenance(prof):
    """``{system: {stage: {"key", "setup", "code"}}}`` (:func:`kmpc.study.keys.provenance`) of every system under
    ``prof``: what a seed's results record of the code, parameters and sizes that made them."""
    from ..systems import SYSTEMS, make_system
    from . import keys  # the keys without the stages' code: no torch, CasADi or python-control loaded
    return {s: keys.provenance(make_system(s), prof) for s in SYSTEMS}


def made_by_this_code(prof):
    """Whether ``prof``'s committed results are a whole run made by the current code and parameters."""
    done = load(prof)
    return "run" in done and done.get("provenance") == seed_provenance(prof)


def made_whole_by_this_code(prof, notebooks):
    """Whether ``prof``'s committed results were made by the current code and parameters, by every notebook of
    ``notebooks`` (names: those the seed runs, :func:`kmpc.study.seeds.seed_notebooks`): in one run, or in partial
    runs (``--only``) that add up to them."""
    done = load(prof)
    if done.get("provenance") != seed_provenance(prof):
        return False
    ran = set(done.get("run", done.get("run_partial", {})).get("notebook_seconds", {}))
    return set(notebooks) <= ran


def other_code_seeds(prof):
    """The seeds of ``prof``'s study (its profile and study), ``prof.seed`` aside, whose committed results were made
    by other code or parameters than this checkout's (their stages' setup differs), or record none."""
    mine = setup_of({"provenance": seed_provenance(prof)})
    return [k for k, d in load_results(figures_dir(ROOT, prof.study)).items() if k != prof.seed and setup_of(d) != mine]


def made_here(prof):
    """Whether ``prof``'s seed was computed in this clone: every stage its provenance names, of every system, is in
    its stage cache. A run that was interrupted resumes after the seeds it made; on a fresh clone the committed seeds
    are reproduced."""
    from ..systems import SYSTEMS, make_system
    from . import keys
    return all(keys.cache_path(make_system(s), st, prof).exists() for s in SYSTEMS for st in keys.RECORDED)
