"""Every case study behind one interface: the registry :data:`CASES`, ``name -> Case``.

A case study is a folder, ``kmpc/cases/<name>/``: its model and parameters, task, metrics, the paper's claims
and the sensitivity variants that concern it, and its bench states, behind the one :class:`Case`; :func:`case`
and :func:`make_case` find it by name. The study's code asks the case (``case(name).plant_samples``,
``.closed_loop_measures``, ...), never the system's name. The paper's two, ``pendulum/`` and ``quadrotor/``, run
with the active profile's sizes (:mod:`kmpc.profiles`); :data:`kmpc.systems.SYSTEMS`, which the paper's study
iterates over, holds exactly them. A case outside the paper runs through :func:`make_case` and the package's
functions (notebook 09), not through the study's commands.

How to add a case (``kmpc/cases/cartpole/`` is the template; notebook ``09_your_own_system`` walks it):

1. Copy the folder to ``kmpc/cases/<name>/`` and change its files:

   ``model.py``         a :class:`kmpc.cases.system.System` subclass: ``components(xs, us, p, xp)``, the dynamics once
                        for numpy, torch and CasADi (``xp.sin``, ``xp.cos``, ``xp.tanh``, ``xp.sqrt``), the nominal
                        and true parameters, bounds, names and parts of the state;
   ``params.py``        its :class:`kmpc.params.CaseStudy`: plant, task, data, training, weights, MPC;
   ``task.py``          ``sample_task`` (initial state and reference), ``tracking_error`` and the run's metric;
   ``sizes.py``         a :class:`kmpc.profiles.Profile` with the sizes of its runs (its outputs: ``build/<name>/``);
   ``bench_states.py``  the plant calls at which to time and compare its plant and controller;
   ``__init__.py``      ``CASE``, the :class:`Case` that collects them.

   A case of the paper's study (``paper=True``; ``pendulum/`` and ``quadrotor/``) has no ``sizes.py`` (it runs
   with the active profile) and a ``metrics.py`` for what the study asks of it besides: its closed loops' measures
   for the sensitivity study, its mismatch sweep; its model and task are digested into the stage keys
   (:data:`STAGE_CODE`).

2. Register it with one line in :data:`CASES` below: ``"<name>": <name>.CASE`` (and its import).

3. ``tests/test_cases.py`` iterates over :data:`CASES`: it checks the new case's three back ends and bad input
   with the others; copy notebook 09 for its story.
"""
from __future__ import annotations

from . import cartpole, pendulum, quadrotor
from ..params import CaseStudy
from .case import Case

CASES = {
    "pendulum": pendulum.CASE,   # the paper's (kmpc.systems.SYSTEMS), in its order
    "quadrotor": quadrotor.CASE,
    "cartpole": cartpole.CASE,   # outside the paper: the template (notebook 09)
}

# what the paper's stages run of this package (kmpc.study.stages digests it into their code keys, by these names):
# the interface (Case, System) and each paper case's model and task. Not its params.py: parameters enter a key by
# value (system.config), so that a parameter moves only the stages that read it; not the registry nor a case's
# __init__.py, which name what a case holds (its claims, variants, notebooks: registering a case or a variant moves
# no key); nor what only reports and benches read.
STAGE_CODE = ("cases/case", "cases/system",
              *(f"cases/{name}/{part}" for name, c in CASES.items() if c.paper for part in ("model", "task")))


def case(name: str) -> Case:
    """The registered case study ``name`` (one of :data:`CASES`)."""
    if not isinstance(name, str) or name not in CASES:
        raise ValueError(f"unknown case study {name!r}: choose one of {sorted(CASES)}")
    return CASES[name]


def make_case(name: str, config: CaseStudy | None = None):
    """The :class:`kmpc.cases.system.System` of the case study ``name``, with its parameters or ``config``; for the
    paper's two the same as :func:`kmpc.systems.make_system`."""
    return case(name).make(config)


__all__ = ["Case", "CASES", "STAGE_CODE", "case", "make_case"]
