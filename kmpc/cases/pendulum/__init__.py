"""The inverted pendulum, the paper's first case study (Sec. 5.1; notebooks 01-04, figures F1 and F3).

model.py         the dynamics (a :class:`kmpc.cases.system.System`: one definition for numpy, torch and CasADi)
params.py        every parameter (a :class:`kmpc.params.CaseStudy`: plant, task, data, training, weights, MPC)
task.py          the step commands and initial states, the tracking error
metrics.py       the steady-state error (F3), the sensitivity study's closed-loop numbers, the mismatch's size
bench_states.py  the plant calls at which ``python -m kmpc bench`` times and compares its plant

Its runs use the active profile (:mod:`kmpc.profiles`). :data:`CASE` is its entry in :data:`kmpc.cases.CASES`.
"""
from ..case import Case
from . import bench_states, metrics
from .model import Pendulum
from .params import PENDULUM

CASE = Case(name="pendulum", system=Pendulum, config=PENDULUM, paper=True,
            metrics={"steady-state error [rad]": metrics.steady_state},
            claims=("F1 stats_pen", "F3 cl_plots"), variants=("mass-0.80", "mass-0.40"),
            bench_calls=bench_states.random_calls, plant_samples=bench_states.PLANT_SAMPLES,
            closed_loop_measures=metrics.closed_loop_measures, mismatch_metrics=metrics.MISMATCH_METRICS,
            mismatch_level=metrics.mismatch_level,
            notebooks=("01_pendulum_model_and_data.ipynb", "02_knode_ensemble_and_weights.ipynb",
                       "03_stability_terminal_ingredients.ipynb", "04_closed_loop_pendulum.ipynb"))

__all__ = ["CASE", "PENDULUM", "Pendulum"]
