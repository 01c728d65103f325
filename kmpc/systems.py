"""The paper's case studies by name (:func:`make_system`, :data:`SYSTEMS`), and the integrator the models share
(:func:`rk4`).

Each case study is a folder, ``kmpc/cases/<name>/`` (:mod:`kmpc.cases`): its model, a :class:`System` whose
dynamics are written once for numpy (simulation), torch (training) and CasADi (MPC), its parameters, task,
metrics and the rest. The paper's study iterates over :data:`SYSTEMS`, the paper's two, pendulum and quadrotor;
``make_system(name)`` builds one with its parameters, ``make_system(name, config)`` with another config (a variant).
"""
from __future__ import annotations

from .cases import CASES, case
from .cases.system import System
from .params import CaseStudy

__all__ = ["SYSTEMS", "System", "make_system", "rk4"]


def rk4(f, x, u, h):
    """One explicit RK4 step of ``xdot = f(x, u)`` with ``u`` held over the step (ZOH)."""
    k1 = f(x, u)
    k2 = f(x + h / 2 * k1, u)
    k3 = f(x + h / 2 * k2, u)
    k4 = f(x + h * k3, u)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


# the paper's case studies, name -> System subclass, in the registry's order (pendulum, quadrotor)
SYSTEMS = {name: c.system for name, c in CASES.items() if c.paper}


def make_system(name: str, config: CaseStudy | None = None) -> System:
    """The paper's case study called ``name`` (one of :data:`SYSTEMS`: ``'pendulum'`` or ``'quadrotor'``), with its
    parameters (``kmpc/cases/<name>/params.py``) or ``config``, e.g. ``dataclasses.replace(make_system(name).config,
    ...)`` for a variant."""
    if name not in SYSTEMS:
        raise ValueError(f"unknown system {name!r}: choose one of {sorted(SYSTEMS)}")
    return case(name).make(config)
