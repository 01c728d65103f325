"""Bad input gets a message that says what was wrong and what to do (README, "When something is wrong")."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kmpc.native import build
from kmpc.nmpc import CompiledNmpc, PredictionModel
from kmpc.simulation import TrackingController
from kmpc.systems import make_system

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("system_name", ["pendulum", "quadrotor"])
def test_wrong_shapes_and_nan_states(system_name):
    s = make_system(system_name)
    with pytest.raises(ValueError, match=f"last dimension {s.nx}"):
        s.f(np.zeros(s.nx + 1), np.zeros(s.nu))
    ctl = TrackingController(s, PredictionModel("nominal", "nominal"))
    N = ctl.nmpc.N
    x = s.hover_state() if system_name == "quadrotor" else np.zeros(2)
    x[0] = np.nan
    with pytest.raises(ValueError, match="not finite"):
        ctl.nmpc.solve(x, np.zeros((N + 1, s.nx)), np.zeros((N, s.nu)), np.eye(s.nx))
    with pytest.raises(ValueError, match="solve expects"):
        ctl.nmpc.solve(np.zeros(s.nx), np.zeros((N, s.nx)), np.zeros((N, s.nu)), np.eye(s.nx))


def test_unknown_system_profile_and_negative_seed(monkeypatch):
    from kmpc.profiles import get_profile
    with pytest.raises(ValueError, match="unknown system 'segway'"):
        make_system("segway")
    with pytest.raises(ValueError, match="KMPC_PROFILE must be one of"):
        get_profile("fast")
    with pytest.raises(ValueError, match="non-negative integer"):
        get_profile("quick", -1)


def test_a_state_the_terminal_set_cannot_be_reached_from_is_solved_and_reported(pendulum):
    """With the soft terminal set every state has a plan: far from the command, the slack says how far
    outside X_f the plan ends (the state is outside the hard problem's feasible set X_0)."""
    ctl = TrackingController(pendulum, PredictionModel("nominal", "nominal"))
    u, info = ctl(np.array([0.6, 4.0]), np.tile([-0.6, 0.0], (ctl.nmpc.N + 1, 1)))
    assert info.success and info.slack > 1e-3 and abs(u[0]) == pytest.approx(8.0)


def test_gcc_missing_is_a_clear_error(pendulum, monkeypatch):
    rng = np.random.default_rng(123)  # weights no other test uses, so nothing is compiled yet
    W = (rng.normal(size=(3, 3)), rng.normal(size=3), 1e-3 * rng.normal(size=(2, 3)), np.zeros(2))
    monkeypatch.setattr(build.shutil, "which", lambda name: None)
    with pytest.raises(RuntimeError, match="gcc not found.*method='opti'"):
        CompiledNmpc(pendulum, PredictionModel("fresh", "nominal", W))


def test_a_notebook_run_from_another_directory_finds_the_repository(tmp_path):
    code = "from kmpc.profiles import get_profile; print(get_profile('paper').out_dir)"
    env = {k: v for k, v in os.environ.items() if k not in ("KMPC_PROFILE", "KMPC_SEED")}
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert Path(out.stdout.strip()) == ROOT / "figures"


def test_an_unknown_command_lists_every_command_and_a_known_one_loads_only_its_own_module(tmp_path):
    from kmpc.__main__ import COMMANDS
    env = {k: v for k, v in os.environ.items() if k not in ("KMPC_PROFILE", "KMPC_SEED")}
    run = lambda *args: subprocess.run([sys.executable, *args], cwd=tmp_path, env=env, capture_output=True, text=True)
    out = run("-m", "kmpc", "bogus")
    assert out.returncode == 2 and all(name in out.stderr for name in COMMANDS), out.stderr
    out = run("-m", "kmpc", "--help")
    assert out.returncode == 0 and all(name in out.stdout for name in COMMANDS), out.stdout
    # the course's commands (a class of forty runs them) start without the numerical packages
    heavy = "import sys; print(sorted(m for m in ('torch', 'casadi', 'control') if m in sys.modules))"
    for argv in (["grade", "submissions"], ["assign"]):
        out = run("-c", f"from kmpc.__main__ import parser; parser({argv!r}).parse_args({argv!r}); {heavy}")
        assert out.returncode == 0 and out.stdout.strip() == "[]", (argv, out.stdout, out.stderr)


def test_bad_mpc_settings(pendulum):
    from dataclasses import replace
    nominal = PredictionModel("nominal", "nominal")
    with pytest.raises(ValueError, match="rho must be greater than 1"):
        TrackingController(pendulum, nominal, replace(pendulum.config.mpc, rho=0.9)).ingredients(np.zeros(2))
    with pytest.raises(ValueError, match="gamma must be positive"):
        from kmpc.stability import check_conditions, linearise, model_equilibrium, terminal_ingredients
        x_eq, u_eq = model_equilibrium(pendulum, nominal, np.zeros(2))
        c = pendulum.config.mpc
        ing = terminal_ingredients(*linearise(pendulum, nominal, x_eq, u_eq), c.Q, c.R, c.rho)
        check_conditions(pendulum, nominal, x_eq, u_eq, ing, 0.0)


def test_a_profile_without_closed_loop_seconds_for_a_case_says_so():
    from dataclasses import replace as _replace
    from kmpc.profiles import get_profile
    prof = _replace(get_profile("quick"), closed_loop_duration={"pendulum": 2.0})
    assert prof.closed_loop_seconds("pendulum") == 2.0 and prof.size("closed_loop_duration", "quadrotor") is None
    with pytest.raises(ValueError, match="no closed-loop seconds for 'quadrotor'"):
        prof.closed_loop_seconds("quadrotor")
