"""What the checks of several exercises share: the pendulum, the nominal model's reference terminal
ingredients (E1, E4, E5), and a comparison of arrays."""
import functools

import numpy as np

E1_THETA = 0.5          # rad: the equilibrium of E1, E4 and E5


def close(a, b, rtol=0.0, atol=1e-9):
    """``a`` and ``b`` have one shape and agree within ``atol + rtol |b|``."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=rtol, atol=atol))


@functools.lru_cache(maxsize=None)
def pendulum():
    from kmpc.systems import make_system
    return make_system("pendulum")


@functools.lru_cache(maxsize=None)
def nominal_reference(theta=E1_THETA):
    """The nominal model's equilibrium at ``theta``, its Jacobians and terminal ingredients."""
    import casadi as ca

    from kmpc.nmpc import PredictionModel
    from kmpc.stability import linearise, model_equilibrium, terminal_ingredients

    p = pendulum()
    c = p.config.mpc
    model = PredictionModel("nominal", "nominal")
    x_eq, u_eq = model_equilibrium(p, model, np.array([theta, 0.0]))
    A, B = linearise(p, model, x_eq, u_eq)
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    J = ca.Function("J", [x, u], [ca.jacobian(p.f(x, u), x), ca.jacobian(p.f(x, u), u)])
    Ac, Bc = (np.array(m) for m in J(x_eq, u_eq))
    return dict(model=model, x_eq=x_eq, u_eq=u_eq, A=A, B=B, Ac=Ac, Bc=Bc,
                ing=terminal_ingredients(A, B, c.Q, c.R, c.rho), Q=c.Q, R=c.R, rho=c.rho)
