"""The sizes of the cart-pole's runs: small, whatever ``KMPC_PROFILE`` says (the case is a template, outside the
paper's study, and runs in minutes). A :class:`kmpc.profiles.Profile`, so that the package's functions that take
a profile take it; its outputs go to ``build/cartpole/`` (never ``figures/``)."""
from __future__ import annotations

from ...profiles import Profile

SIZES = Profile(
    "cartpole",
    epoch_scale=1.0,                           # the epochs of params.py as they are (already small)
    n_test=3, test_duration=6.0,               # test trajectories under nominal MPC, for the one-step MSE
    n_closed_loop=2,                           # closed-loop runs per controller
    closed_loop_duration={"cartpole": 8.0},    # seconds each
    sample_scale=0.1,                          # samples of X_f for Theorem 1's check: a tenth of the paper's
)
