"""Plot helpers shared by the figures: panels with units, depth-inverted axes, the
borehole colour maps and the repeated "Rc/R and F/P against depth" panels.

Dimensionless quantities are as in the paper and marked ``[-]``: ``xbar = x/L_B``,
``tau_1 = t/t1``, ``xdot/v1`` (docs/model.md section 8).
"""

import pathlib

import numpy as np

from ._analysis import column

TAU = "tau_1 = t/t1 [-]"
XBAR = "xbar = x/L_B [-]"
DEPTH = "depth x [m]"
HORIZONTAL = "horizontal y [m]"
RC_LABEL = "Rc/R [-]"


def pyplot():
    """matplotlib's pyplot on the Agg backend (files only, no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def panels(rows: int, cols: int, size: tuple[float, float], title: str):
    """A figure of ``rows x cols`` panels titled ``title``: ``(fig, axes)``."""
    fig, ax = pyplot().subplots(rows, cols, figsize=size, layout="constrained")
    fig.suptitle(title)
    return fig, ax


def save(fig, path: pathlib.Path) -> None:
    """Write ``fig`` at the committed PNGs' resolution (110 dpi) and free it."""
    fig.savefig(path, dpi=110)
    pyplot().close(fig)


def finish(axes, fontsize: float = 8, legend: bool = True) -> None:
    """A light grid on every panel, and (``legend``) a legend on those with labelled
    lines."""
    for a in np.ravel(axes):
        a.grid(alpha=0.3)
        if legend and a.get_legend_handles_labels()[0]:
            a.legend(fontsize=fontsize)


def depth_panel(ax, xlabel: str, title: str | None = None, ylabel: str = DEPTH) -> None:
    """Label a panel plotted against depth and turn it downwards, as the paper does."""
    ax.set(xlabel=xlabel, ylabel=ylabel)
    if title:
        ax.set_title(title)
    ax.invert_yaxis()


def rc_panels(ax_rc, ax_fp, f, labels, titles: tuple[str | None, str | None] = (None, None)):
    """Rc/R (``ax_rc``) and, unless ``ax_fp`` is None, F/P and F_M/P = M/(l_F P)
    (``ax_fp``) against depth x (m), one line per member of ``f``."""
    x = column(f, "x")
    for i, lab in enumerate(labels):
        ax_rc.plot(column(f, "Rc_over_R")[i], x[i], label=lab)
        if ax_fp is not None:
            line = ax_fp.plot(column(f, "F_over_P")[i], x[i], label=f"F/P, {lab}")[0]
            ax_fp.plot(
                column(f, "FM_over_P")[i],
                x[i],
                ls=":",
                color=line.get_color(),
                label=f"F_M/P, {lab}",
            )
    depth_panel(ax_rc, "borehole ratio Rc/R [-]", titles[0])
    if ax_fp is not None:
        depth_panel(ax_fp, "force ratio F/P, F_M/P = M/(l_F P) [-]", titles[1])


def borehole(ax, f, i: int, title: str, vmax: float | None = None):
    """Member ``i``'s trajectory coloured by Rc/R (the paper's borehole colour maps),
    over its plan (dashed); returns the scatter for a colour bar."""
    rc = column(f, "Rc_over_R")[i]
    sc = ax.scatter(
        column(f, "y")[i],
        column(f, "x")[i],
        c=rc,
        s=6,
        cmap="viridis",
        vmin=1.0,
        vmax=vmax or max(float(np.nanmax(rc)), 1.001),
    )
    ax.plot(column(f, "y_ref")[i], column(f, "x_ref")[i], "k--", lw=0.8)
    depth_panel(ax, HORIZONTAL, title)
    return sc


def max_rc(*datasets) -> float:
    """The largest Rc/R over the members of ``datasets``: one colour scale for a figure."""
    return max(float(np.nanmax(column(f, "Rc_over_R"))) for f in datasets)
