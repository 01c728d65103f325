"""Nonlinear MPC with a (learned) prediction model, in error coordinates about a reference.

The problem (paper eq. ``ftocp_knode_ensemble``, written for tracking) is defined once, in
:mod:`kmpc.nmpc.reference`. Two formulations of it, with one interface (:class:`Nmpc`, in
:mod:`kmpc.nmpc.base`):

:class:`ReferenceNmpc`  the paper-style formulation, read as the equation: CasADi Opti, MX, weights
                        inlined as constants, IPOPT with the exact Hessian.
:class:`CompiledNmpc`   a full-step SQP (:mod:`kmpc.nmpc.sqp`) on the structured QP of
                        :mod:`kmpc.nmpc.qp`, its data generated as C by CasADi from one RK4 step with
                        its derivatives (:mod:`kmpc.nmpc.derivatives`) and compiled with gcc
                        (:mod:`kmpc.nmpc.codegen`, the MLP kernels in ``kmpc/native/mlp.c``).

:func:`make_nmpc` picks one by name (``'opti'`` or ``'fast'``).
"""
from .base import Nmpc, PredictionModel, SolveInfo, make_nmpc
from .codegen import compiled, mlp_kernels
from .derivatives import stage_derivatives, step_function
from .reference import ReferenceNmpc
from .sqp import CompiledNmpc

__all__ = ["PredictionModel", "SolveInfo", "Nmpc", "ReferenceNmpc", "CompiledNmpc", "make_nmpc",
           "stage_derivatives", "step_function", "mlp_kernels", "compiled"]
