"""Every case study behind one interface: the registry :data:`CASES`, ``name -> Case``.

A case study is a folder, ``kmpc/cases/<name>/``; :func:`case` and :func:`make_case` find it by name. The paper's
two are registered by reference: their classes and parameters are :mod:`kmpc.systems` and :mod:`kmpc.params`,
their sizes the profiles' (:mod:`kmpc.profiles`), and their metrics, claims, variants and bench states still live
in the study's modules (``kmpc/study/``). :data:`kmpc.systems.SYSTEMS`, which the paper's study iterates over,
keeps exactly those two; a case outside the paper runs through :func:`make_case` and the package's functions
(notebook 09), not through the study's commands.

How to add a case (``kmpc/cases/cartpole/`` is the template; notebook ``09_your_own_system`` walks it):

1. Copy the folder to ``kmpc/cases/<name>/`` and change its files:

   ``model.py``         a :class:`kmpc.systems.System` subclass: ``components(xs, us, p, xp)``, the dynamics once
                        for numpy, torch and CasADi (``xp.sin``, ``xp.cos``, ``xp.tanh``, ``xp.sqrt``), the nominal
                        and true parameters, bounds, names and parts of the state;
   ``params.py``        its :class:`kmpc.params.CaseStudy`: plant, task, data, training, weights, MPC;
   ``task.py``          ``sample_task`` (initial state and reference), ``tracking_error`` and the run's metric;
   ``sizes.py``         a :class:`kmpc.profiles.Profile` with the sizes of its runs (its outputs: ``build/<name>/``);
   ``bench_states.py``  the plant calls at which to time and compare its plant and controller;
   ``__init__.py``      ``CASE``, the :class:`Case` that collects them.

2. Register it with one line in :data:`CASES` below: ``"<name>": <name>.CASE`` (and its import).

3. ``tests/test_cases.py`` iterates over :data:`CASES`: it checks the new case's three back ends and bad input
   with the others; copy notebook 09 for its story.
"""
from __future__ import annotations

from . import cartpole
from ..params import CaseStudy
from .case import Case


def _paper_cases():
    from .. import params
    from ..systems import SYSTEMS
    configs = {"pendulum": params.PENDULUM, "quadrotor": params.QUADROTOR}
    notebooks = {"pendulum": ("01_pendulum_model_and_data.ipynb", "02_knode_ensemble_and_weights.ipynb",
                              "03_stability_terminal_ingredients.ipynb", "04_closed_loop_pendulum.ipynb"),
                 "quadrotor": ("05_quadrotor_model_and_ensemble.ipynb", "06_quadrotor_closed_loop.ipynb")}
    return {name: Case(name=name, system=cls, config=configs[name], paper=True, notebooks=notebooks[name])
            for name, cls in SYSTEMS.items()}


CASES = {
    **_paper_cases(),          # pendulum, quadrotor: the paper's (kmpc.systems.SYSTEMS)
    "cartpole": cartpole.CASE,  # outside the paper: the template (notebook 09)
}


def case(name: str) -> Case:
    """The registered case study ``name`` (one of :data:`CASES`)."""
    if not isinstance(name, str) or name not in CASES:
        raise ValueError(f"unknown case study {name!r}: choose one of {sorted(CASES)}")
    return CASES[name]


def make_case(name: str, config: CaseStudy | None = None):
    """The :class:`kmpc.systems.System` of the case study ``name``, with its parameters or ``config``; for the
    paper's two the same as :func:`kmpc.systems.make_system`."""
    return case(name).make(config)


__all__ = ["Case", "CASES", "case", "make_case"]
