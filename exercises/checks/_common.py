"""What the checks of several exercises share: the pendulum, the nominal model's reference terminal
ingredients (E1, E4, E5), a comparison of arrays, and the untouched form of each solution region
(for a release's public local check, which says "not started")."""
import functools
import re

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


_DEF = re.compile(r"(?:async\s+)?def\s+(\w+)\s*\(")
_ASSIGNED = re.compile(r"^([A-Za-z_]\w*(?:\s*,\s*[A-Za-z_]\w*)*)\s*(?:[-+*/@]?=)(?!=)")


def solution_regions(exercise):
    """``{name: ((defaults, after), ...)}``: for each solution region of ``exercise``'s source notebook,
    the student copy's default lines (stripped) and the first line after the region (``None`` at the
    end of its function or cell), under the name it defines: the function it sits in, else the names
    its default lines assign. What :func:`kmpc.course.public_check.untouched` recognises as "not started"."""
    import nbformat

    from kmpc.course.assign import BEGIN, DEFAULT, END, SOURCE_DIR

    (path,) = sorted(SOURCE_DIR.glob(f"{exercise}_*.ipynb"))
    out = {}
    for cell in nbformat.read(path, as_version=4).cells:
        if cell.cell_type != "code":
            continue
        lines, function, region = cell.source.splitlines(), None, None
        for i, line in enumerate(lines):
            s = line.strip()
            if line and not line[0].isspace() and not s.startswith("#"):  # a top-level line
                m = _DEF.match(line)
                function = m.group(1) if m else None
            if s.startswith(BEGIN):
                region = []
            elif s.startswith(END):
                following = next((l for l in lines[i + 1:] if l.strip()), None)
                if function is not None and following is not None and not following[0].isspace():
                    following = None  # the function ends with the region
                names = [function] if function else \
                    [n.strip() for d in region if (m := _ASSIGNED.match(d)) for n in m.group(1).split(",")]
                for name in names:
                    out.setdefault(name, []).append((tuple(region), following.strip() if following else None))
                region = None
            elif region is not None and s.startswith(DEFAULT):
                region.append(s[len(DEFAULT):].strip())
    return {name: tuple(regions) for name, regions in out.items()}


def form_of(exercise, form):
    """A check file's ``FORM`` (``{name: (kind, arg)}``) with each name's untouched regions added."""
    regions = solution_regions(exercise)
    return {name: (spec[0], spec[1] if len(spec) > 1 else None, regions.get(name, ()))
            for name, spec in form.items()}
