"""The cart-pole's parameters: one :class:`kmpc.params.CaseStudy`, as the paper's two are written.

Not a case of the paper: every value here is a choice, made so that the whole method runs in minutes (a short
data run, small networks) and the friction the nominal model lacks is large enough to see.
"""
from __future__ import annotations

import numpy as np

from ...params import CaseStudy, DataConfig, MpcConfig, TrainConfig, WeightConfig

CARTPOLE = CaseStudy(
    name="cartpole",
    plant=dict(
        M=0.5, m=0.2, l=0.3, g=9.81,  # cart [kg], pole [kg], pole half-length [m] (a uniform rod), gravity [m/s^2]
        force_max=10.0,               # |F| <= 10 N on the cart
        b_c=1.0,                      # viscous friction of the cart [N s/m]     (true plant only)
        mu_c=0.3,                     # Coulomb friction of the cart [N]         (true plant only)
        v_c=0.2,                      # its smoothing speed [m/s]: tanh(p_dot / v_c), smooth for the MPC's derivatives
        b_p=0.01,                     # viscous friction at the pivot [N m s/rad] (true plant only)
    ),
    task=dict(
        dt=0.02, mpc_dt=0.02,         # 50 Hz samples, and the MPC acts at each
        amplitude=(0.15, 0.3),        # the cart's swing about the track's centre: amplitude [m] and period [s],
        period=(3.5, 5.0),            # drawn uniformly
        init_pos_max=0.02,            # the start: at rest, up to this far from the reference [m], the pole tilted
        init_angle_max=0.05,          # up to this far from upright [rad]
    ),
    data=DataConfig(duration=24.0, samples=1200, train_fraction=0.75, runs=4),  # 4 runs of 6 s: 3 train, 1 hold-out
    training=TrainConfig(widths=(16, 24, 32), epochs=150, lr=1e-2, weight_decay=1e-8, batch_size=64),
    weights=WeightConfig(lr=3e-2, weight_decay=1e-9, epochs=400),
    # N = 25: a 0.5 s horizon. R = 1/16, a power of two: K'RK is then symmetric to the bit, which python-control's
    # dlyap demands of its right-hand side (to machine epsilon, absolutely) in kmpc.stability.terminal_ingredients.
    # gamma = 0.01: Theorem 1's conditions held on samples of X_f for the ensembles up to gamma 0.03-0.4 (seeds 0-5)
    mpc=MpcConfig(N=25, Q=np.diag([10.0, 5.0, 1.0, 0.5]), R=np.diag([0.0625]), rho=1.1, gamma=0.01,
                  terminal_penalty=1e3),
)
