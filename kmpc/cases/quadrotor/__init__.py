"""The quadrotor, the paper's second case study (Sec. 5.2; notebooks 05-06, figures F2 and F4).

model.py         the dynamics (a :class:`kmpc.cases.system.System`: one definition for numpy, torch and CasADi)
params.py        every parameter (a :class:`kmpc.params.CaseStudy`: plant, task, data, training, weights, MPC)
task.py          the circles and initial states, the tracking error
metrics.py       the position and velocity MSE (F4), the sensitivity study's closed-loop numbers, the mismatch's size
bench_states.py  the plant calls at which ``python -m kmpc bench`` times and compares its plant, states about hover

Its runs use the active profile (:mod:`kmpc.profiles`). :data:`CASE` is its entry in :data:`kmpc.cases.CASES`.
"""
from ..case import Case
from . import bench_states, metrics
from .model import Quadrotor, quat_multiply
from .params import QUADROTOR

CASE = Case(name="quadrotor", system=Quadrotor, config=QUADROTOR, paper=True,
            metrics={"position MSE [m^2]": metrics.position_mse, "velocity MSE [m^2/s^2]": metrics.velocity_mse},
            claims=("F2 stats_quad", "F4 cl_quad"),
            variants=("four-circles", "drag-x3", "drag-x10", "dithered", "drag-x3-dithered", "drag-x10-dithered"),
            bench_calls=bench_states.random_calls, plant_samples=bench_states.PLANT_SAMPLES,
            near_rest=bench_states.near_rest, closed_loop_measures=metrics.closed_loop_measures,
            mismatch_metrics=metrics.MISMATCH_METRICS, mismatch_level=metrics.mismatch_level,
            notebooks=("05_quadrotor_model_and_ensemble.ipynb", "06_quadrotor_closed_loop.ipynb"))

__all__ = ["CASE", "QUADROTOR", "Quadrotor", "quat_multiply"]
