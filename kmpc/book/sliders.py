"""Two slider widgets for the notebooks: gamma against Theorem 1's conditions (notebook 03) and the ensemble's
weights against the one-step MSE (notebook 02).

Each is a :class:`SliderFigure`: ipywidgets controls, a caption and the figure, drawn by matplotlib's Agg canvas
(no pyplot state, any backend) into an ``ipywidgets.Image``. Every move redraws from what the notebook computed
before (the callbacks here only evaluate cheap maps). The cell's output carries, beside the live widget, a PNG
of the figure at the default values and a line of text: JupyterLab shows the live widget, a static page (the
book) the picture.
"""
from __future__ import annotations

import base64
import html
import io

import numpy as np

LIVE = "live in JupyterLab (jupyter lab notebooks/, then run the notebook)"


def _figure(size):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _png(fig):
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return buf.getvalue()


class SliderFigure:
    """Controls, a caption and a figure that ``draw(fig, **values) -> caption`` redraws on every move (``draw``
    makes its artists on the first call and only updates them after, which keeps a move cheap).

    ``controls``: ``{name: widget}``; the widget's value is passed to ``draw`` under that name. ``title``: what the
    static picture shows (for its text line). ``.widget`` is the ipywidgets box; ``update(**values)`` moves the
    controls as a user would (one redraw).
    """

    def __init__(self, controls, draw, size, title, layout=None):
        import ipywidgets as w

        self.controls, self._draw, self.title = dict(controls), draw, title
        self.fig = _figure(size)
        self.image = w.Image(format="png", layout=w.Layout(max_width="100%", height="auto"))
        self.caption = w.HTML()
        self.moves = 0
        self._hold = False
        for c in self.controls.values():
            c.observe(self._changed, names="value")
        box = layout or w.HBox(list(self.controls.values()), layout=w.Layout(flex_flow="row wrap"))
        self.widget = _Bundle(self, [box, self.caption, self.image])
        self._redraw()

    def values(self):
        return {k: c.value for k, c in self.controls.items()}

    def _changed(self, change=None):
        if not self._hold:
            self._redraw()

    def _redraw(self):
        text = self._draw(self.fig, **self.values())
        self.png = _png(self.fig)
        self.text = text
        self.caption.value = f"<div class='kmpc-slider-caption'>{html.escape(text)}</div>"
        self.image.value = self.png
        self.moves += 1

    def update(self, **values):
        """Set several controls at once, then redraw once."""
        self._hold = True
        try:
            for k, v in values.items():
                self.controls[k].value = v
        finally:
            self._hold = False
        self._redraw()

    def _ipython_display_(self):
        from IPython.display import display

        print(f"The slider{'s are' if len(self.controls) > 1 else ' is'} {LIVE}. A static page shows the figure "
              f"below: {self.title}.\nThere, {self.text}.")
        display(self.widget)


def _bundle_class():
    import ipywidgets as w

    class Bundle(w.VBox):
        """The widget box whose output also carries the static picture (``image/png``) and a text line."""

        def __init__(self, owner, children):
            super().__init__(children)
            self._owner = owner

        def _repr_mimebundle_(self, **kwargs):
            data = super()._repr_mimebundle_(**kwargs)
            o = self._owner
            data["image/png"] = base64.b64encode(o.png).decode("ascii")
            data["text/plain"] = f"{o.title} ({LIVE}): {o.text}"
            return data
    return Bundle


def _Bundle(owner, children):
    return _bundle_class()(owner, children)


# ---------------- notebook 03: gamma against conditions (d) and (e) ----------------

def theorem1_margins(system, model, x_eq, u_eq, ing, n, seed=0, dt=None):
    """``margins(gamma) -> (E, d, e)``: the samples of X_f and the margins of Theorem 1's conditions (d) and (e)
    on them, as :func:`kmpc.stability.check_conditions` computes them (the same samples for the same ``n`` and
    ``seed``; a margin <= 0 holds). The last few gammas asked for are remembered."""
    from functools import lru_cache

    from ..stability import sample_sublevel_set

    F = model.discrete_numpy(system, system.mpc_dt if dt is None else dt)
    Q, R = ing.Q, ing.R

    def p(e):
        return np.einsum("bi,ij,bj->b", e, ing.P, e)

    @lru_cache(maxsize=64)
    def margins(gamma):
        Ec = sample_sublevel_set(ing.P_c, gamma, n, np.random.default_rng(seed))
        X = system.project(x_eq + Ec @ ing.T)
        E = X - x_eq
        V = E @ ing.K.T
        En = F(X, u_eq + V) - x_eq
        q = np.einsum("bi,ij,bj->b", E, Q, E) + np.einsum("bi,ij,bj->b", V, R, V)
        return E, p(En) - gamma, p(En) - p(E) + q
    return margins


def gamma_slider(margins, largest, gamma=0.01, paper_gamma=0.01, span=(1e-3, 10.0), grid=25, largest_cde=None,
                 labels=("angle error [rad]", "rate error [rad/s]")):
    """A log slider over gamma: the samples of X_f coloured by the margins of (d) and (e), the violating ones
    marked, and the share of violating samples over gamma with the largest gamma for which both hold.

    ``margins``: from :func:`theorem1_margins`; ``largest``: the bisection's largest gamma for (d) and (e)
    (``largest_cde``: for (c), (d), (e), drawn too when given); ``span``: the slider's range; ``grid``: how many
    gammas the curve of violations is computed on, once.
    """
    import ipywidgets as w

    lo, hi = np.log10(span[0]), np.log10(span[1])
    gammas = np.logspace(lo, hi, grid)
    share = np.array([[np.mean(m > 1e-12) for m in margins(float(g))[1:]] for g in gammas])
    n = len(margins(float(gamma))[1])
    shown = np.sort(np.random.default_rng(0).permutation(n)[:min(n, 1500)])  # the samples drawn as dots
    art, start = {}, gamma

    def draw(fig, gamma):
        if not art:
            _gamma_axes(fig, art, labels)
            _gamma_curve(art, gammas, share, start, largest, largest_cde, paper_gamma)
        return _gamma_redraw(art, margins(float(gamma)), gamma, shown, largest)

    slider = w.FloatLogSlider(value=gamma, base=10, min=lo, max=hi, step=(hi - lo) / 200, description="gamma",
                              readout_format=".3g", continuous_update=False,
                              layout=w.Layout(width="min(36rem, 100%)"))
    return SliderFigure({"gamma": slider}, draw, (11, 3.7), f"conditions (d) and (e) on the samples at gamma = {gamma:g}")


def _gamma_axes(fig, art, labels):
    """The gamma slider's three axes, and on the first two the (empty) samples of X_f coloured by the margin
    of (d) and of (e): into ``art`` (``'d'``, ``'e'``: ``(ax, scatter, failing, colorbar)``; ``'curve'``: the third)."""
    axes = fig.subplots(1, 3, width_ratios=[1, 1, 1.25],
                        gridspec_kw=dict(left=0.06, right=0.99, bottom=0.14, top=0.9, wspace=0.62))
    for ax, key, name in [(axes[0], "d", "(d): p(f(x, v(x))) / gamma - 1"), (axes[1], "e", "(e): p(f) - p(x) + q")]:
        sc = ax.scatter([0.0], [0.0], c=[0.0], s=5, cmap="viridis")
        bad = ax.scatter([], [], s=16, marker="x", color="crimson", label="fails")
        cb = fig.colorbar(sc, ax=ax, shrink=0.85)
        cb.set_label(name + "  (<= 0 holds)", fontsize=8)
        ax.set_xlabel(labels[0])
        ax.set_ylabel(labels[1])
        ax.legend(loc="upper right", fontsize=8)
        art[key] = (ax, sc, bad, cb)
    art["curve"] = axes[2]


def _gamma_curve(art, gammas, share, gamma, largest, largest_cde, paper_gamma):
    """The third axes: the share of failing samples over ``gammas``, the largest gammas, the paper's and the
    slider's (``gamma``, its line kept as ``art['line']``)."""
    ax = art["curve"]
    ax.semilogx(gammas, 100 * share[:, 0], "o-", ms=3, label="(d) fails")
    ax.semilogx(gammas, 100 * share[:, 1], "s-", ms=3, label="(e) fails")
    ax.axvline(largest, color="k", ls="--", lw=1, label=f"largest gamma (d, e): {largest:.3g}")
    if largest_cde is not None:
        ax.axvline(largest_cde, color="grey", ls="-.", lw=1, label=f"largest gamma (c, d, e): {largest_cde:.3g}")
    ax.axvline(paper_gamma, color="tab:green", ls=":", lw=1.5, label=f"paper: {paper_gamma:g}")
    art["line"] = ax.axvline(gamma, color="crimson", lw=2, alpha=0.7, label="the slider's gamma")
    ax.set_xlabel("gamma (the size of X_f)")
    ax.set_ylabel("samples that fail [%]")
    ax.set_ylim(-3, 103)
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title("where the conditions stop holding", fontsize=10)


def _gamma_redraw(art, samples, gamma, shown, largest):
    """The samples and margins ``(E, d, e)`` at ``gamma`` drawn into ``art``; returns the caption."""
    E, d, e = samples
    for key, m in [("d", d / gamma), ("e", e)]:
        ax, sc, bad, cb = art[key]
        fails = (d if key == "d" else e) > 1e-12
        sc.set_offsets(E[shown, :2])  # a fixed share of the samples, for a light picture; every failing one
        sc.set_array(m[shown])
        sc.set_clim(float(m.min()), float(max(m.max(), m.min() + 1e-300)))
        bad.set_offsets(E[fails, :2] if fails.any() else np.empty((0, 2)))
        pad = 0.08 * np.ptp(E[:, :2], axis=0)
        ax.set_xlim(E[:, 0].min() - pad[0], E[:, 0].max() + pad[0])
        ax.set_ylim(E[:, 1].min() - pad[1], E[:, 1].max() + pad[1])
        verdict = "holds on every sample" if not fails.any() else f"fails on {fails.sum()} of {len(fails)}"
        ax.set_title(f"({key}) {verdict}", fontsize=10, color="black" if not fails.any() else "crimson")
    art["line"].set_xdata([gamma, gamma])
    bad_d, bad_e = int((d > 1e-12).sum()), int((e > 1e-12).sum())
    side = "at or below" if gamma <= largest else "above"
    return (f"gamma = {gamma:.4g}: (d) fails on {bad_d}, (e) on {bad_e} of {len(d)} samples; "
            f"{'both hold' if not (bad_d or bad_e) else 'not both hold'} ({side} the largest gamma for (d) and "
            f"(e), {largest:.3g})")


# ---------------- notebook 02: the ensemble's weights against the one-step MSE ----------------

def trajectory_grams(pred, target, trajectory):
    """``(n_traj, L, L)``: the Gram matrix of the models' one-step errors on each test trajectory, so that the
    weighted prediction's MSE on trajectory k is ``a' G[k] a`` (as the weight problem's G on the hold-out set).

    ``pred (L, M, nx)``, ``target (M, nx)``: every model's one-step predictions and the measured next states;
    ``trajectory (M,)``: the test trajectory of each sample.
    """
    E = pred - target[None]
    n = int(trajectory.max()) + 1
    G = np.zeros((n, len(E), len(E)))
    for k in range(n):
        Ek = E[:, trajectory == k]
        G[k] = np.einsum("jmi,lmi->jl", Ek, Ek) / Ek.shape[1]
    return G


def weights_slider(G_test, widths, equal, different, single_median, G_holdout=None, start=None,
                   unit="rad², rad²/s²"):
    """Five sliders over the ensemble's weights (normalised to sum to one): the one-step MSE of the weighted
    prediction on each test trajectory, ``a' G_test[k] a``, beside Equal's and Different's.

    ``G_test``: from :func:`trajectory_grams`; ``single_median``: the single models' median one-step MSE (the
    yardstick of F1's claims); ``G_holdout``: the weight problem's G, whose objective the caption shows too;
    ``start``: the sliders' first weights (default ``equal``).
    """
    widths = list(widths)
    L = len(widths)
    equal, different = np.asarray(equal, float), np.asarray(different, float)

    def mse(a):
        return np.einsum("kjl,j,l->k", G_test, a, a)

    ref = {"Equal": mse(equal), "Different": mse(different)}
    order = np.argsort(ref["Equal"])
    art = {}

    def draw(fig, **raw):
        if not art:
            _weights_axes(fig, art, widths, equal, different, ref, order, single_median, unit)
        v = np.array([raw[f"w{j}"] for j in range(L)])
        a = v / v.sum() if v.sum() > 0 else equal.copy()
        yours = mse(a)
        _weights_redraw(art, a, yours, ref, order, single_median)
        return _weights_caption(a, yours, ref, equal, different, G_holdout)

    controls = _weight_controls(widths, equal if start is None else np.asarray(start, float))
    fig = SliderFigure(controls, draw, (11, 3.9), "the one-step MSE of the weighted prediction at Equal's weights")
    _add_set_buttons(fig, controls, [("Equal", equal), ("Different", different)])
    return fig


def _weights_axes(fig, art, widths, equal, different, ref, order, single_median, unit):
    """The weights slider's two axes: the weights (yours as bars, Different's, Equal's) and the one-step MSE on
    each test trajectory (Equal's, Different's, yours, the single models' median), their artists into ``art``."""
    L = len(widths)
    k = np.arange(len(order))
    ax1, ax2 = fig.subplots(1, 2, width_ratios=[1, 2],
                            gridspec_kw=dict(left=0.06, right=0.99, bottom=0.13, top=0.9, wspace=0.2))
    x = np.arange(L)
    art["bars"] = ax1.bar(x, equal, color="tab:blue", label="yours")
    ax1.plot(x, different, "D", color="tab:orange", label="Different")
    ax1.axhline(1 / L, color="grey", ls="--", lw=1, label="Equal")
    ax1.set_xticks(x, [str(s) for s in widths])
    ax1.set_xlabel("model (hidden width)")
    ax1.set_ylabel("weight alpha_j (they sum to 1)")
    ax1.set_ylim(0, 1)
    ax1.legend(fontsize=8)
    ax1.set_title("the weights", fontsize=10)
    ax2.semilogy(k, ref["Equal"][order], "o", color="grey", ms=5, label="Equal")
    ax2.semilogy(k, ref["Different"][order], "D", color="tab:orange", ms=5, label="Different")
    (art["yours"],) = ax2.semilogy(k, ref["Equal"][order], ".-", color="tab:blue", lw=1.5, label="yours")
    ax2.axhline(single_median, color="k", ls=":", lw=1, label="single models' median")
    ax2.set_xlabel("test trajectory (sorted by Equal's MSE)")
    ax2.set_ylabel(f"one-step MSE [{unit}]")
    ax2.legend(fontsize=8, ncols=2)
    art["ax2"] = ax2


def _weights_redraw(art, a, yours, ref, order, single_median):
    """The weights ``a`` and their MSE on each test trajectory (``yours``) drawn into ``art``."""
    for bar, h in zip(art["bars"], a):
        bar.set_height(h)
    art["yours"].set_ydata(yours[order])
    everything = np.concatenate([yours, *ref.values(), [single_median]])
    art["ax2"].set_ylim(everything.min() / 1.5, everything.max() * 1.5)
    red = {n: 100 * (1 - np.median(m) / single_median) for n, m in [("yours", yours), *ref.items()]}
    art["ax2"].set_title("median below the single models' by: " + ", ".join(f"{n} {r:.1f} %" for n, r in red.items()),
                         fontsize=10)


def _weights_caption(a, yours, ref, equal, different, G_holdout):
    """The caption of the weights ``a``: their median one-step MSE against Equal's and Different's (and the
    hold-out objective, with ``G_holdout``)."""
    text = (f"weights {np.array2string(a, precision=3, suppress_small=True)}: median one-step MSE "
            f"{np.median(yours):.3e} (Equal {np.median(ref['Equal']):.3e}, Different "
            f"{np.median(ref['Different']):.3e}); yours is lower by over 0.1 % than Equal on "
            f"{np.mean(yours < 0.999 * ref['Equal']) * 100:.0f} % and than Different on "
            f"{np.mean(yours < 0.999 * ref['Different']) * 100:.0f} % of the test trajectories")
    if G_holdout is not None:
        obj = lambda b: float(b @ G_holdout @ b)  # noqa: E731
        text += (f"; hold-out objective (what Different minimises): {obj(a):.3e} (Equal {obj(equal):.3e}, "
                 f"Different {obj(different):.3e})")
    return text


def _weight_controls(widths, start):
    """``{'w<j>': slider}``: one slider per model (its hidden width), at the weights ``start``."""
    import ipywidgets as w

    return {f"w{j}": w.FloatSlider(value=round(float(start[j]), 3), min=0.0, max=1.0, step=0.001,
                                   description=f"width {s}", readout_format=".3f", continuous_update=False,
                                   style={"description_width": "5.5em"}, layout=w.Layout(width="18rem"))
            for j, s in enumerate(widths)}


def _add_set_buttons(fig, controls, presets):
    """A button per ``(name, weights)`` of ``presets`` that sets the sliders to them, in a row after
    ``controls`` at the top of ``fig``'s widget."""
    import ipywidgets as w

    buttons = []
    for name, a in presets:
        b = w.Button(description=f"set {name}", layout=w.Layout(width="9rem"))
        b.on_click(lambda _b, a=a: fig.update(**{f"w{j}": round(float(x), 3) for j, x in enumerate(a)}))
        buttons.append(b)
    fig.widget.children = (w.HBox(list(controls.values()) + buttons, layout=w.Layout(flex_flow="row wrap")),
                           *fig.widget.children[1:])
