"""Dynamics models: one definition serves numpy (simulation), torch (training) and CasADi (MPC).

A system writes its continuous-time dynamics once, as a function of the lists of state and
input components and a math module ``xp`` (``numpy``, ``torch`` or ``casadi``: all three provide
``sin``, ``cos`` and ``sqrt``). :meth:`System.f` unpacks the argument, picks ``xp`` from its type
and stacks the result, so ``f(x, u)`` works on a numpy array ``(..., nx)``, a torch tensor
``(..., nx)`` or a CasADi column ``(nx, 1)``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import torch

from . import params as P
from .params import CaseStudy


def _backend(x):
    if isinstance(x, torch.Tensor):
        return torch
    if isinstance(x, (ca.SX, ca.MX, ca.DM)):
        return ca
    return np


def rk4(f, x, u, h):
    """One explicit RK4 step of ``xdot = f(x, u)`` with ``u`` held over the step (ZOH)."""
    k1 = f(x, u)
    k2 = f(x + h / 2 * k1, u)
    k3 = f(x + h / 2 * k2, u)
    k4 = f(x + h * k3, u)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


@dataclass
class System:
    """Shared interface of the case studies (pendulum, quadrotor).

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


class Pendulum(System):
    """Inverted pendulum, Sec. 5.1: ``theta_ddot = 3 g sin(theta)/(2 l) + 3 tau/(m l^2)``, theta = 0 upright."""

    def __init__(self, config=None):
        config = P.PENDULUM if config is None else config
        c, torque_max = config.plant, config.plant["torque_max"]
        super().__init__(
            name="pendulum", nx=2, nu=1, dt=config.task["dt"], config=config,
            state_names=("theta [rad]", "theta_dot [rad/s]"), input_names=("tau [N m]",),
            parts=dict(angle=slice(0, 1), rate=slice(1, 2)),
            u_min=np.array([-torque_max]), u_max=np.array([torque_max]),
            nominal=dict(g=c["g"], l=c["l"], m=c["m_nominal"]),
            true=dict(g=c["g"], l=c["l"], m=c["m_true"]),
        )

    def components(self, xs, us, p, xp):
        theta, omega = xs
        (tau,) = us
        g, l, m = p["g"], p["l"], p["m"]
        return [omega, 3 * g * xp.sin(theta) / (2 * l) + 3 * tau / (m * l ** 2)]

    def sample_task(self, rng, duration, closed_loop=False):
        """Random initial state; step angle commands, a new level from U[-ref_max, ref_max] every
        ``step_period`` s (``cl_step_period`` for the closed-loop study)."""
        c = self.config.task
        step_period = c["cl_step_period"] if closed_loop else c["step_period"]
        x0 = rng.uniform(-1, 1, 2) * np.asarray(c["init_max"])
        k_total = int(round(duration / self.dt))
        per = int(round(step_period / self.dt))
        n_steps = -(-(k_total + 1) // per)
        levels = rng.uniform(-c["ref_max"], c["ref_max"], n_steps)
        theta_ref = np.repeat(levels, per)[: k_total + 1]
        return x0, np.stack([theta_ref, np.zeros_like(theta_ref)], axis=1)

    def tracking_error(self, x, x_ref):
        return x[..., 0] - x_ref[..., 0]


def quat_multiply(p, q):
    """Hamilton product of scalar-first quaternions given as 4-lists of components."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return [pw * qw - px * qx - py * qy - pz * qz, pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx, pw * qz + px * qy - py * qx + pz * qw]


class Quadrotor(System):
    """Rigid-body quadrotor, Sec. 5.2 (Mellinger and Kumar 2011); z up, world frame W, body frame B.

    State ``x = [r (3), v (3), q (4), w (3)]``: position and velocity in W, attitude ``q = (q_w, q_x,
    q_y, q_z)`` (scalar first, Hamilton, rotating B to W), body rates ``w`` in B. Input ``u = [eta,
    tau (3)]``: total thrust along body z [N] and body moments [N m].
    ``m r'' = -m g e_z + R(q) eta e_z + F_d(v)``, ``q' = q (x) (0, w) / 2``, ``I w' = tau - w x I w``.
    ``F_d = -(k1 v + k2 |v| v)`` acts on the true plant only (the unknown disturbance).
    """

    def __init__(self, config=None):
        config = P.QUADROTOR if config is None else config
        c, t = config.plant, config.task
        common = dict(m=c["m"], g=c["g"], Ixx=c["inertia"][0], Iyy=c["inertia"][1], Izz=c["inertia"][2])
        super().__init__(
            name="quadrotor", nx=13, nu=4, dt=t["dt"], mpc_dt=t["mpc_dt"], reference_is_equilibrium=False,
            config=config,
            state_names=("x [m]", "y [m]", "z [m]", "vx [m/s]", "vy [m/s]", "vz [m/s]", "qw", "qx", "qy", "qz",
                         "wx [rad/s]", "wy [rad/s]", "wz [rad/s]"),
            input_names=("thrust [N]", "tau_x [N m]", "tau_y [N m]", "tau_z [N m]"),
            u_min=np.array([0.0, *(-np.array(c["moment_max"]))]), u_max=np.array([c["thrust_max"], *c["moment_max"]]),
            nominal=dict(common, k1=0.0, k2=0.0, eps=c["drag_eps"]),
            true=dict(common, k1=c["drag_k1"], k2=c["drag_k2"], eps=c["drag_eps"]),
            parts=dict(position=slice(0, 3), velocity=slice(3, 6), quaternion=slice(6, 10), rates=slice(10, 13)),
            chart=tuple(i for i in range(13) if i != 6),  # drop q_w: |q| = 1 fixes it to first order
        )

    def components(self, xs, us, p, xp):
        rx, ry, rz, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz = xs
        eta, tx, ty, tz = us
        m, Ixx, Iyy, Izz = p["m"], p["Ixx"], p["Iyy"], p["Izz"]
        # third column of R(q), written homogeneously so that it is exact for unit q
        r13 = 2 * (qx * qz + qw * qy)
        r23 = 2 * (qy * qz - qw * qx)
        r33 = qw * qw - qx * qx - qy * qy + qz * qz
        if p["k1"] or p["k2"]:
            speed = xp.sqrt(vx * vx + vy * vy + vz * vz + p["eps"] ** 2)
            drag = [-(p["k1"] + p["k2"] * speed) * v for v in (vx, vy, vz)]
        else:  # no drag (the nominal model): the same values, without the work (a third of the torch ops)
            drag = [0.0, 0.0, 0.0]
        ax = (r13 * eta + drag[0]) / m
        ay = (r23 * eta + drag[1]) / m
        az = (r33 * eta + drag[2]) / m - p["g"]
        dq = [0.5 * c for c in quat_multiply([qw, qx, qy, qz], [0 * wx, wx, wy, wz])]
        dwx = (tx - (Izz - Iyy) * wy * wz) / Ixx
        dwy = (ty - (Ixx - Izz) * wz * wx) / Iyy
        dwz = (tz - (Iyy - Ixx) * wx * wy) / Izz
        return [vx, vy, vz, ax, ay, az, *dq, dwx, dwy, dwz]

    def manifold(self, x):
        """The unit quaternion: ``|q|^2 - 1 = 0``."""
        qw, qx, qy, qz = (x[i] for i in range(*self.parts["quaternion"].indices(self.nx)))
        return [qw ** 2 + qx ** 2 + qy ** 2 + qz ** 2 - 1]

    def project(self, x):
        """Keep the quaternion on the unit sphere (applied after every plant step); x ``(..., 13)``."""
        x = np.array(x, float)
        q = self.part(x, "quaternion")
        q /= np.linalg.norm(q, axis=-1, keepdims=True)
        return x

    def hover_state(self, position=(0.0, 0.0, 0.0)):
        return np.r_[position, np.zeros(3), 1.0, 0.0, 0.0, 0.0, np.zeros(3)]

    def linearisation_state(self, x_ref):
        """Terminal ingredients at hover at the origin (the circles' centre), for every reference point."""
        return self.hover_state()

    def sample_task(self, rng, duration, closed_loop=False):
        """A circle in the plane z = 0 about the origin (random radius, speed, phase and direction),
        position and velocity commands over time; the initial state is hover near the circle's start,
        offset and moving at random."""
        c = self.config.task
        R, speed = rng.uniform(*c["radius"]), rng.uniform(*c["speed"])
        phase, w = rng.uniform(0, 2 * np.pi), rng.choice([-1.0, 1.0]) * speed / R
        ang = phase + w * np.arange(int(round(duration / self.dt)) + 1) * self.dt
        x_ref = np.zeros((len(ang), 13))
        x_ref[:, 0], x_ref[:, 1] = R * np.cos(ang), R * np.sin(ang)
        x_ref[:, 3], x_ref[:, 4] = -R * w * np.sin(ang), R * w * np.cos(ang)
        x_ref[:, 6] = 1.0
        x0 = self.hover_state(x_ref[0, :3] + rng.uniform(-1, 1, 3) * c["init_pos_max"])
        self.part(x0, "velocity")[:] = rng.uniform(-1, 1, 3) * c["init_vel_max"]
        return x0, x_ref

    def tracking_error(self, x, x_ref):
        """Position error norm [m]."""
        return np.linalg.norm(x[..., :3] - x_ref[..., :3], axis=-1)


SYSTEMS = {"pendulum": Pendulum, "quadrotor": Quadrotor}


def make_system(name: str, config: CaseStudy | None = None) -> System:
    """The case study called ``name`` (``'pendulum'`` or ``'quadrotor'``), with the paper's parameters
    (``kmpc.params``) or ``config``, e.g. ``dataclasses.replace(params.PENDULUM, ...)`` for a variant."""
    if name not in SYSTEMS:
        raise ValueError(f"unknown system {name!r}: choose one of {sorted(SYSTEMS)}")
    return SYSTEMS[name]() if config is None else SYSTEMS[name](config)
