"""The quadrotor's parameters (Sec. 5.2 and the Appendix): one :class:`kmpc.params.CaseStudy`. Values the paper
leaves open are marked CHOICE and explained in one line."""
from __future__ import annotations

import numpy as np

from ...params import CaseStudy, DataConfig, MpcConfig, TrainConfig, WeightConfig

QUADROTOR = CaseStudy(
    name="quadrotor",
    # Sec. 5.2 (Mellinger and Kumar 2011): a Crazyflie-like vehicle
    plant=dict(
        m=0.03, inertia=(1.43e-5, 1.43e-5, 2.89e-5), arm=0.046, g=9.81,
        thrust_max=0.575,             # Appendix: 0 <= eta <= 0.575 N (= 4 k_t w_max^2)
        moment_max=(0.0066, 0.0066, 0.0017),  # CHOICE: roll/pitch = arm * thrust_max / 4; yaw a quarter of it
        drag_k1=0.01, drag_k2=0.01,   # CHOICE: unknown force F_d = -(k1 v + k2 |v| v) [N], true plant only
        drag_eps=1e-3,                # CHOICE: |v| as sqrt(|v|^2 + eps^2), smooth at v = 0 for the MPC's derivatives
    ),
    task=dict(
        dt=0.005,                     # Appendix: 4000 samples over 20 s (200 Hz)
        mpc_dt=0.05,                  # CHOICE: not given; 0.05 s as in the authors' related work (horizon 1 s)
        radius=(0.5, 1.5), speed=(0.5, 1.5),  # CHOICE: circle radius [m] and speed [m/s] drawn uniformly
        init_pos_max=0.2, init_vel_max=0.2,   # CHOICE: initial offset from the circle's start, uniform
    ),
    data=DataConfig(duration=20.0, samples=4000, train_fraction=0.75),
    training=TrainConfig(
        widths=(8, 16, 24, 32, 40), epochs=1000, lr=2e-2, weight_decay=1e-9, batch_size=128,
        # CHOICE: floors of the spread that standardises the KNODE inputs [r, v, q, w, eta, tau], at the
        # scale of a manoeuvre (a fifth of the thrust range, a tenth of the moment range)
        # why: docs/decisions/2026-12-13-input-std-floors.md
        input_std_floor=tuple([0.5] * 3 + [0.5] * 3 + [0.1] * 4 + [0.5] * 3 + [0.1, 1e-3, 1e-3, 2.5e-4]),
    ),
    weights=WeightConfig(lr=3e-2, weight_decay=1e-9, epochs=1500),
    mpc=MpcConfig(
        N=20, Q=np.diag([0.05] * 6 + [0.1] * 7), R=np.diag([0.001] * 4), rho=1.1, gamma=0.5,
        terminal_penalty=1e3,
        solver="hpipm",               # CHOICE (why: docs/decisions/2026-12-15-hpipm-in-steady-tracking.md)
    ),
)
