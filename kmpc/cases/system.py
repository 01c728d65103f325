"""The interface every case study's model implements (:class:`System`): one definition of the dynamics serves
numpy (simulation), torch (training) and CasADi (MPC).

A system writes its continuous-time dynamics once, as a function of the lists of state and
input components and a math module ``xp`` (``numpy``, ``torch`` or ``casadi``: all three provide
``sin``, ``cos`` and ``sqrt``). :meth:`System.f` unpacks the argument, picks ``xp`` from its type
and stacks the result, so ``f(x, u)`` works on a numpy array ``(..., nx)``, a torch tensor
``(..., nx)`` or a CasADi column ``(nx, 1)``. Each case folder (``kmpc/cases/<name>/model.py``) subclasses it;
:mod:`kmpc.systems` builds them by name.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, field

import numpy as np

from ..params import CaseStudy


def _backend(x):
    """The math module of ``x``: torch or CasADi (imported wherever a value of theirs exists), else numpy. Neither
    is imported here, so that naming a case study (its config, its stage keys) loads neither."""
    torch = sys.modules.get("torch")
    if torch is not None and isinstance(x, torch.Tensor):
        return torch
    ca = sys.modules.get("casadi")
    if ca is not None and isinstance(x, (ca.SX, ca.MX, ca.DM)):
        return ca
    return np



@dataclass
class System:
    """Shared interface of the case studies (kmpc/cases/<name>/model.py).

    Subclasses define ``components(xs, us, p, xp) -> list`` (the continuous dynamics),
    the bounds, the reference generator and the initial-state sampler.
    """

    name: str = ""
    nx: int = 0
    nu: int = 0
    dt: float = 0.01
    state_names: tuple = ()
    input_names: tuple = ()
    u_min: np.ndarray = field(default_factory=lambda: np.zeros(0))
    u_max: np.ndarray = field(default_factory=lambda: np.zeros(0))
    nominal: dict = field(default_factory=dict)   # parameters of the nominal model f_c_hat
    true: dict = field(default_factory=dict)      # parameters of the true plant f_c
    mpc_dt: float | None = None                   # MPC prediction step (default: dt); a multiple of dt
    reference_is_equilibrium: bool = True         # step commands (pendulum) vs moving references (quadrotor)
    chart: tuple | None = None                    # state indices of the error chart for LQR/Lyapunov (default: all)
    config: CaseStudy | None = None               # the case study's parameters and stage settings (kmpc.params)
    parts: dict = field(default_factory=dict)     # named parts of the state: name -> slice of x

    def __post_init__(self):
        self.mpc_dt = self.dt if self.mpc_dt is None else self.mpc_dt
        self.chart = tuple(range(self.nx)) if self.chart is None else tuple(self.chart)

    def part(self, x, name):
        """The named part of states ``x (..., nx)``, e.g. ``quad.part(x, "quaternion")`` (a view)."""
        if name not in self.parts:
            raise ValueError(f"{self.name} has no state part {name!r}: choose one of {list(self.parts)}")
        return x[..., self.parts[name]]

    @property
    def control_every(self):
        """Plant samples per MPC step (the input is held over them)."""
        return int(round(self.mpc_dt / self.dt))

    # ----- the one definition, evaluated on any backend -----
    def components(self, xs, us, p, xp):  # pragma: no cover - abstract
        raise NotImplementedError

    def f(self, x, u, which="nominal"):
        """Continuous dynamics ``xdot``; ``which`` is ``'nominal'``, ``'true'`` or a parameter dict."""
        p = self._params(which)
        xp = _backend(x)
        ca, torch = sys.modules.get("casadi"), sys.modules.get("torch")
        if xp is ca:
            x = ca.vec(x) if not isinstance(x, ca.DM) else x
            xs = [x[i] for i in range(self.nx)]
            us = [u[i] for i in range(self.nu)]
            return ca.vertcat(*self.components(xs, us, p, ca))
        self.check_shapes(x, u)
        if xp is torch:  # one unbind: its gradient is one stack, where 13 index ops would add 13 zero-padded ones
            xs, us = list(x.unbind(-1)), list(u.unbind(-1))
        else:
            xs, us = [x[..., i] for i in range(self.nx)], [u[..., i] for i in range(self.nu)]
        out = self.components(xs, us, p, xp)
        if xp is torch:
            out = torch.broadcast_tensors(*[torch.as_tensor(o, dtype=x.dtype) for o in out])
            return torch.stack(out, dim=-1)
        return np.stack(np.broadcast_arrays(*out), axis=-1)

    def _params(self, which):
        if isinstance(which, dict):
            return which
        if which == "nominal":
            return self.nominal
        if which == "true":
            return self.true
        raise ValueError(f"unknown model {which!r}: use 'nominal', 'true' or a parameter dict")

    def check_shapes(self, x, u):
        if x.shape[-1] != self.nx or u.shape[-1] != self.nu:
            raise ValueError(
                f"{self.name}: expected x with last dimension {self.nx} and u with last dimension "
                f"{self.nu}, got shapes {tuple(x.shape)} and {tuple(u.shape)}")

    def linearisation_state(self, x_ref):
        """The equilibrium about which terminal ingredients are computed for reference ``x_ref``."""
        return x_ref

    def manifold(self, x):
        """Equality constraints ``c(x) = 0`` that define the state manifold (default: none)."""
        return []

    def project(self, x):
        """Map states ``(..., nx)`` back onto the state manifold (identity unless overridden)."""
        return x

    # ----- task-specific pieces, overridden -----
    def sample_task(self, rng, duration, closed_loop=False):  # pragma: no cover - abstract
        """A random test case: ``(x0 (nx,), x_ref (K+1, nx))``, the reference sampled at ``dt``;
        ``closed_loop=True`` for the closed-loop study's (possibly different) command schedule."""
        raise NotImplementedError

    def tracking_error(self, x, x_ref):
        """The error the paper plots (pendulum: angle; quadrotor: position)."""
        raise NotImplementedError
