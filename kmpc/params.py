"""What a case study's parameters are: the settings every case study fills in, with the paper's section beside each.

Each case study is one :class:`CaseStudy`: the plant's physics, the task (references and initial
states), and the settings of the stages that use them (data, training, weights, MPC), so that a
stage's cache key can name exactly the settings it reads. Each case's values are in its folder,
``kmpc/cases/<name>/params.py`` (the paper's two: ``pendulum/``, ``quadrotor/``), and a
:class:`kmpc.cases.system.System` carries its case study as ``system.config``. Defaults the paper leaves open are
marked CHOICE and explained in one line.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class DataConfig:
    """Training data collected under nominal MPC (Appendix, "Training of KNODE Ensemble")."""
    duration: float               # seconds of data
    samples: int                  # samples in that time
    train_fraction: float         # the rest is the hold-out set of the weight problem
    runs: int = 1                 # CHOICE: the samples come from this many runs (random tasks), split evenly
    state_noise: float = 0.0      # standard deviation of noise on the measured states (0: exact)
    # a dither on the inputs while the data is taken (kmpc.simulation.closed_loop), a fraction of half the input
    # range: data that excites the inputs over the range a closed loop uses (a variant; 0: the paper's data)
    input_dither: float = field(default=0.0, metadata={"keyed_when_set": True})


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
                                   # True: each model keeps its best epoch (a variant, kmpc.study.sensitivity.variants)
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
