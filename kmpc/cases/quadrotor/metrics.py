"""What the quadrotor's closed loops are judged by (F4): the position and velocity MSE of each run, the
sensitivity study's closed-loop numbers, and the size of its plant-model mismatch (the unknown drag against the
headline's)."""
from __future__ import annotations

from ... import metrics


def position_mse(system, run):
    """One run's position MSE [m^2] (:func:`kmpc.metrics.part_mse`)."""
    return metrics.part_mse(system, run, "position")


def velocity_mse(system, run):
    """One run's velocity MSE [m^2/s^2] (:func:`kmpc.metrics.part_mse`)."""
    return metrics.part_mse(system, run, "velocity")


def closed_loop_measures(system, runs, singles):
    """F4's numbers of the sensitivity study from ``runs`` (``{controller: [run, ...]}``): ``(measured, numbers)``,
    the position and velocity MSE per controller by the prefix of their room keys, and each ensemble's median
    reduction below the single models ``singles`` (pooled)."""
    pos = metrics.part_mse_runs(system, runs, "position")
    vel = metrics.part_mse_runs(system, runs, "velocity")
    return {"position": pos, "velocity": vel}, metrics.mse_reductions(pos, vel, singles)


# the closed-loop metrics of the mismatch sweep: (what, the prefix of its room keys, Equal's and Different's
# reduction below the singles), keys of closed_loop_measures' numbers
MISMATCH_METRICS = tuple((f"{part} MSE", part, f"{part}_reduction_equal_pct", f"{part}_reduction_different_pct")
                         for part in ("position", "velocity"))


def mismatch_level(plant, headline):
    """``(size, label)`` of the plant-model mismatch of the plant parameters ``plant``: the unknown drag against
    that of the headline's case study ``headline``."""
    scale = plant["drag_k1"] / headline.plant["drag_k1"]
    return scale, f"drag x{scale:g}"
