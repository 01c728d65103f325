"""The pendulum's parameters (Sec. 5.1 and the Appendix): one :class:`kmpc.params.CaseStudy`. Values the paper
leaves open are marked CHOICE and explained in one line."""
from __future__ import annotations

import numpy as np

from ...params import CaseStudy, DataConfig, MpcConfig, TrainConfig, WeightConfig

PENDULUM = CaseStudy(
    name="pendulum",
    # Sec. 5.1 and gym Pendulum: g, l; nominal mass 1 kg, true mass 0.55 kg
    plant=dict(g=10.0, l=1.0, m_nominal=1.0, m_true=0.55,
               torque_max=8.0),   # CHOICE: not given; holds theta_ref up to ~1 rad at 0.55 kg with margin
    task=dict(
        dt=0.01,                  # Sec. 5.1: RK45 with sampling time 0.01 s (also the MPC step)
        ref_max=0.8,              # CHOICE: step commands drawn from U[-0.8, 0.8] rad
        step_period=2.0,          # CHOICE: a new step command every 2 s (training data, test trajectories)
        cl_step_period=5.0,       # CHOICE: closed loop (F3): every 5 s, so the slow LQR-like tail (pole 0.969) settles
        init_max=(0.3, 1.0),      # CHOICE: initial state drawn from U[-0.3,0.3] rad x U[-1,1] rad/s
    ),
    data=DataConfig(duration=20.0, samples=2000, train_fraction=0.75),
    training=TrainConfig(widths=(64, 128, 192, 256, 320), epochs=500, lr=2e-2, weight_decay=1e-8, batch_size=128),
    weights=WeightConfig(lr=2e-3, weight_decay=1e-9,
                         epochs=1500),  # CHOICE: not given for the pendulum; the quadrotor's 1500
    mpc=MpcConfig(N=10, Q=np.diag([1.0, 0.1]), R=np.diag([1e-5]), rho=1.1, gamma=0.01,
                  terminal_penalty=1e4),
)

