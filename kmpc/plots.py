"""Figure helpers shared by the pendulum and quadrotor notebooks."""
from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from .profiles import get_profile


def save_figure(fig, fig_id, profile=None) -> None:
    """Write ``fig`` as ``<out_dir>/<fig_id>.png`` (the paper's figure id) at a moderate dpi; returns nothing, so that
    a notebook cell ending in it stores no machine-specific (or staging) path in its outputs."""
    prof = profile or get_profile()
    prof.out_dir.mkdir(parents=True, exist_ok=True)
    fig.savefig(prof.out_dir / f"{fig_id}.png", dpi=110, bbox_inches="tight")


def mse_statistics(mse, ylabel, title, relative_to=None):
    """Paper-style F1/F2: left a box plot per scheme, right the MSE of each test trajectory.

    ``mse``: ``{scheme: (n_traj,) or (n_models, n_traj)}``; 2-D entries are pooled in the box plot.
    ``relative_to``: a scheme of ``mse``; the right panel then shows every other scheme's MSE on each trajectory
    relative to it, in per cent above or below (where the MSEs differ by a few per cent, so that on a log axis
    they would overlap into one line).
    """
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 3.8))
    names = list(mse)
    ax1.boxplot([np.ravel(mse[n]) for n in names], tick_labels=names, showfliers=True)
    ax1.set_yscale("log")
    ax1.set_ylabel(ylabel)
    ax1.set_title(title + ": statistics")
    ax1.tick_params(axis="x", rotation=20)
    base = None if relative_to is None else np.ravel(mse[relative_to])
    if base is not None:
        ax2.axhline(0.0, color="k", lw=0.8, label=relative_to)
    for n in names:
        if n == relative_to:
            continue
        v = np.atleast_2d(mse[n]) if base is None else 100 * (np.atleast_2d(mse[n]) / base - 1)
        idx = np.arange(1, v.shape[1] + 1)
        if v.shape[0] > 1:
            for j, row in enumerate(v):
                ax2.plot(idx, row, ".", color="0.7", label="individual models" if j == 0 else None)
        else:
            ax2.plot(idx, v[0], "o-", ms=4, label=n)
    ax2.set_xlabel("test trajectory")
    if base is None:
        ax2.set_yscale("log")
        ax2.set_ylabel(ylabel)
        ax2.set_title(title + ": per trajectory")
    else:
        ax2.set_ylabel(f"{ylabel} vs. {relative_to} [%]")
        ax2.set_title(title + f": per trajectory, vs. {relative_to} (below 0: lower)")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    return fig


def median_band(ax, t, errors, label, color):
    """Median (dashed) and min-max band over runs of ``errors (n_runs, K)``."""
    ax.fill_between(t, errors.min(0), errors.max(0), color=color, alpha=0.2, lw=0)
    ax.plot(t, np.median(errors, 0), "--", color=color, label=label)
