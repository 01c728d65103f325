"""``python -m kmpc bench``: speed, measured before and after a change, in one run. ``--part nmpc`` (here):
per-step NMPC solve time of the paper-style formulation against ours; ``--part plant``, ``--part training`` and
``--part prediction``, ``--part theorem1`` (:mod:`kmpc.study.bench_pipeline`): the compiled true plant against scipy's,
the training step, and the prediction study and notebook 03's Theorem 1 check in one process against two.

Both solve the same problem at the same sequence of states (taken from a closed loop driven by
the reference formulation); each warm-starts from its own previous solution. Each formulation goes
through the whole sequence in a pass of its own, as it would on a controller: interleaved, every
solve would start with caches that the others' solves had filled (measured: the solve after
IPOPT's took 25-30 % longer). Times are only compared with each other (the machine is shared),
never asserted in tests.
"""
from __future__ import annotations

import json
import os
import time

import numpy as np

from ..profiles import ENV_VAR, PROFILES, STUDY_VAR, get_profile
from ..results import clean, versions, write_atomic
from ..simulation import controller, plant_hold, reference_window
from ..systems import SYSTEMS, make_system
from . import bench_pipeline, stages

REFERENCE = "Opti/MX/IPOPT (reference)"


def run(system_name="pendulum", steps=200, profile=None):
    """``{formulation: solve-time statistics [ms], largest input difference to the reference, failures}``."""
    system = make_system(system_name)
    model = stages.prediction_models(system, profile)["EnKNODE Different"]
    # the reference: the paper-style formulation, exact Hessian, solved tightly; then ours and the real-time iteration beside it
    variants = {REFERENCE: dict(method="opti"),
                f"compiled SQP, exact Hessian, {system.config.mpc.solver} (ours)": dict(),
                "ours, the MPC period as wall-time budget": dict(time_budget=system.mpc_dt),
                "real-time iteration (another controller)": dict(rti=True)}
    ctrls, build = {}, {}
    for name, kw in variants.items():
        t0 = time.perf_counter()
        kw = dict(kw)
        ctrls[name] = controller(system, model, kw.pop("method", "fast"), **kw)
        build[name] = time.perf_counter() - t0
    reference, N, every = ctrls[REFERENCE], ctrls[REFERENCE].N, system.control_every
    x0, x_ref = system.sample_task(np.random.default_rng([0, 99]), (steps + N) * system.mpc_dt)
    X = [x0]
    U = {n: [] for n in variants}
    windows = [reference_window(x_ref, k * every, N, every) for k in range(steps)]
    for k in range(steps):  # the reference's closed loop gives the states
        U[REFERENCE].append(reference(X[-1], windows[k])[0])
        X.append(plant_hold(system, X[-1], U[REFERENCE][-1], every)[-1])
    for n, ctl in ctrls.items():  # then each of the others, in a pass of its own through the same states
        if n != REFERENCE:
            U[n] = [ctl(X[k], windows[k])[0] for k in range(steps)]
    u_ref = np.array(U[REFERENCE])
    scale = np.maximum(np.abs(u_ref), 1e-3 * system.u_max)
    out = {}
    for n, ctl in ctrls.items():
        st = ctl.nmpc.stats
        rel = np.max(np.abs(np.array(U[n]) - u_ref) / scale, axis=1)
        t = 1e3 * np.array(st["times"])
        out[n] = dict(median_ms=float(np.median(t)), p90_ms=float(np.percentile(t, 90)),
                      p99_ms=float(np.percentile(t, 99)), worst_ms=float(t.max()),
                      over_period=int(np.sum(t > 1e3 * system.mpc_dt)),
                      max_rel_diff=float(rel.max()), steps_over_1e5=int(np.sum(rel > 1e-5)),
                      failures=st["failures"], retries=st["retries"], build_s=build[n])
    return out


def add_parser(subparsers):
    b = subparsers.add_parser("bench", help="speed, measured before and after: NMPC solve times (paper-style "
                              "formulation against ours), the compiled true plant, the training step")
    b.add_argument("--part", default="nmpc", choices=("nmpc", "plant", "training", "prediction", "theorem1"),
                   help="nmpc (default): NMPC solve times; plant: compiled RK45 against scipy's; training: "
                        "the written-out RK4 step against odeint's, and an epoch of train; prediction: the "
                        "prediction study in one process against two; theorem1: notebook 03's Theorem 1 "
                        "check in one process against two")
    b.add_argument("--system", default="pendulum", choices=sorted(SYSTEMS), help="(nmpc) the system")
    b.add_argument("--steps", type=int, help="nmpc: MPC steps (200); plant: random calls per system "
                   f"({bench_pipeline.PLANT_CALLS}); training: timed Adam steps ({bench_pipeline.TRAINING_STEPS})")
    b.add_argument("--epochs", type=int, default=bench_pipeline.TRAINING_EPOCHS, help="(training) epochs timed")
    b.add_argument("--profile", choices=sorted(PROFILES), help=f"default ${ENV_VAR}, else quick")
    b.add_argument("--next", action="store_true", help="(nmpc) write into the next study (figures/next/; see "
                                                        "reproduce --next)")
    b.set_defaults(main=main)


def main(args):
    if args.part != "nmpc":
        return bench_pipeline.main(args)
    steps = 200 if args.steps is None else args.steps
    if args.next:
        os.environ[STUDY_VAR] = "next"
    prof = get_profile(args.profile)
    out = run(args.system, steps, prof)
    ref = out[REFERENCE]["median_ms"]
    print(f"{args.system}: ensemble NMPC (EnKNODE Different), {steps} MPC steps, same state sequence, one run")
    print(f"{'formulation':44s} {'median ms':>10s} {'p90 ms':>8s} {'p99 ms':>8s} {'worst ms':>9s} {'speed-up':>9s} "
          f"{'max rel du':>11s} {'>1e-5':>6s} {'fails':>6s} {'>period':>8s}")
    for n, r in out.items():
        print(f"{n:44s} {r['median_ms']:10.2f} {r['p90_ms']:8.2f} {r['p99_ms']:8.2f} {r['worst_ms']:9.2f} "
              f"{ref / r['median_ms']:8.1f}x {r['max_rel_diff']:11.2e} {r['steps_over_1e5']:6d} {r['failures']:6d} "
              f"{r['over_period']:8d}")
    path = prof.out_dir / f"bench_{args.system}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, json.dumps(clean(dict(steps=steps, versions=versions(), results=out)), indent=1))
    print(f"written to {path}")
