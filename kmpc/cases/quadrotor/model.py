"""The quadrotor's dynamics (Sec. 5.2), written once for numpy, torch and CasADi
(:class:`kmpc.cases.system.System`)."""
from __future__ import annotations

import numpy as np

from ..system import System
from . import task
from .params import QUADROTOR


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
        config = QUADROTOR if config is None else config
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
        return task.sample_task(self, rng, duration, closed_loop)

    def tracking_error(self, x, x_ref):
        return task.tracking_error(x, x_ref)
