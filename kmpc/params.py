"""Every paper parameter, in one place, with the paper's section beside it.

Each case study is one :class:`CaseStudy`: the plant's physics, the task (references and initial
states), and the settings of the stages that use them (data, training, weights, MPC), so that a
stage's cache key can name exactly the settings it reads. A :class:`kmpc.systems.System` carries
its case study as ``system.config``. Values the paper leaves open are marked CHOICE and explained
in one line.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DataConfig:
    """Training data collected under nominal MPC (Appendix, "Training of KNODE Ensemble")."""
    duration: float               # seconds of data
    samples: int                  # samples in that time
    train_fraction: float         # the rest is the hold-out set of the weight problem
    runs: int = 1                 # CHOICE: the samples come from this many runs (random tasks), split evenly
    state_noise: float = 0.0      # standard deviation of noise on the measured states (0: exact)


@dataclass(frozen=True)
class TrainConfig:
    """KNODE ensemble training with Adam on the one-step loss (Appendix)."""
    widths: tuple                 # hidden units of the L models
    epochs: int
    lr: float
    weight_decay: float
    batch_size: int               # CHOICE: not given; mini-batches, shuffled per epoch
    input_std_floor: object = 1e-3  # CHOICE: smallest spread that standardises the inputs [x, u]
    standardise_inputs: bool = True   # CHOICE: the MLP sees (z - mean) / spread (the paper does not say)
    keep_best_epoch: bool = False  # the paper's text: "trained for 500 epochs", so each model keeps its last epoch;
                                   # True: each model keeps its best epoch (a variant, kmpc.study.variants)
    full_batch: bool = False      # True: one Adam step per epoch on all samples
    bootstrap: bool = False       # True: each model trains on its own resample of the data (deep ensembles)


@dataclass(frozen=True)
class WeightConfig:
    """The ensemble weights of "Different": Adam on the hold-out problem (paper eq. ``nnls``)."""
    lr: float
    weight_decay: float
    epochs: int
    method: str = "adam"          # 'adam' (the paper) or 'exact' (the KKT solution of the same problem)
    normalise: bool = False       # True: errors divided by each state's spread in the hold-out set


@dataclass(frozen=True)
class MpcConfig:
    """The NMPC (Appendix, "Controller Parameters") and how it is solved."""
    N: int                        # horizon [MPC steps]
    Q: np.ndarray
    R: np.ndarray
    rho: float                    # Proposition 1: rho > 1
    gamma: float                  # terminal set X_f = {e : e'Pe <= gamma}
    terminal_penalty: float       # CHOICE: exact-penalty weight on the terminal-set slack
    # how the compiled NMPC solves it (kmpc.nmpc.CompiledNmpc); the reference solves with IPOPT to 1e-12
    solver: str = "qrqp"          # CHOICE (measured): the QP solver of the SQP, 'qrqp' or 'hpipm' (qrqp its retry)
    hessian: str = "exact"        # CHOICE (measured): 'exact' (1-2 iterations a step) or 'gauss-newton' (4-6)
    tol: float = 1e-10            # the SQP step, scaled by the input range, at convergence
    predicted_tol: float = 1e-8   # or the next step, predicted from quadratic convergence (exact Hessian; CompiledNmpc)
    max_iter: int = 10            # CHOICE: the SQP iteration budget per step (a step over it is a counted failure)
    rti: bool = False             # True: one SQP iteration per sample (real-time iteration, another controller)
    time_budget: float | None = None  # seconds of wall time per solve (None: iteration budgets only, deterministic)


@dataclass(frozen=True)
class CaseStudy:
    """One case study: physics, task and the settings of every stage."""
    name: str
    plant: dict                   # physical parameters (nominal and true)
    task: dict                    # references, initial states, sampling
    data: DataConfig
    training: TrainConfig
    weights: WeightConfig
    mpc: MpcConfig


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
