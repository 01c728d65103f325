"""The cart-pole, a case study outside the paper: the template for your own system (notebook 09).

model.py         the dynamics (a :class:`kmpc.cases.system.System`: one definition for numpy, torch and CasADi)
params.py        every parameter (a :class:`kmpc.params.CaseStudy`: plant, task, data, training, weights, MPC)
task.py          the reference and initial states, the tracking error and the run's metric
sizes.py         the sizes of its quick runs (a :class:`kmpc.profiles.Profile`, whatever ``KMPC_PROFILE`` says)
bench_states.py  states and inputs at which to time and compare its plant and controller

:data:`CASE` is its entry in :data:`kmpc.cases.CASES`.
"""
from ..case import Case
from . import bench_states, task
from .model import CartPole
from .params import CARTPOLE
from .sizes import SIZES

CASE = Case(name="cartpole", system=CartPole, config=CARTPOLE, paper=False, sizes=SIZES,
            metrics={"position MSE [m^2]": task.position_mse}, claims=(), variants=(),
            bench_calls=bench_states.random_calls, plant_samples=bench_states.PLANT_SAMPLES,
            notebooks=("09_your_own_system.ipynb",))

__all__ = ["CASE", "CARTPOLE", "CartPole", "SIZES"]
