"""Plots of a run (`plot_run`, like the paper's Figs. 10-11 and 14-15) and the one way
every plot of mole_jax gets matplotlib (`pyplot`); a sweep's are in
`mole_jax._sweep._plots`."""

import numpy as np


def pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend (files only, no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_run(out: dict[str, np.ndarray], path, *, title: str, tracking: bool) -> None:
    """Write a PNG summarising a run. ``out`` maps column names to arrays."""
    plt = pyplot()
    if tracking:
        fig = _plot_tracking(plt, out)
    else:
        fig = _plot_open_loop(plt, out)
    fig.suptitle(title)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _plot_tracking(plt, o):
    fig, ax = plt.subplots(2, 3, figsize=(14, 8), layout="constrained")
    x, y, t = o["x"], o["y"], o["t"]
    a = ax[0, 0]
    a.plot(o["y_ref"], o["x_ref"], "k--", lw=1.5, label="planned")
    a.plot(y, x, "C0", lw=1.2, label="simulated (S)")
    a.invert_yaxis()
    a.set_xlabel("horizontal y [m]")
    a.set_ylabel("depth x [m]")
    a.set_title("trajectory (horizontal axis exaggerated)")
    a.legend()

    a = ax[0, 1]
    a.plot(t, x, "C0", label="x, simulated")
    a.plot(t, o["x_ref"], "k--", lw=1, label="x, planned")
    a.set_xlabel("time t [s]")
    a.set_ylabel("depth x [m]")
    a2 = a.twinx()
    a2.plot(t, y, "C1", label="y, simulated")
    a2.plot(t, o["y_ref"], "C1", ls=":", lw=1, label="y, planned")
    a2.set_ylabel("horizontal y [m]", color="C1")
    a.set_title("displacements (Fig. 14a,b)")
    lines = a.get_lines() + a2.get_lines()
    a.legend(lines, [line.get_label() for line in lines], fontsize=8)

    a = ax[0, 2]
    a.plot(np.rad2deg(o["theta"]), x, "C0", label="simulated")
    a.plot(np.rad2deg(o["theta_ref"]), o["x_ref"], "k--", lw=1, label="planned")
    a.invert_yaxis()
    a.set_xlabel("inclination theta [deg]")
    a.set_ylabel("depth x [m]")
    a.set_title("inclination")
    a.legend()

    a = ax[1, 0]
    a.plot(o["P"], x, "C2", label="P (axial thrust)")
    a.invert_yaxis()
    a.set_xlabel("axial thrust P [N]")
    a.set_ylabel("depth x [m]")
    a.set_title("thrust")

    a = ax[1, 1]
    a.plot(o["F_over_P"], x, "C3", label="F/P (lateral force)")
    a.plot(o["FM_over_P"], x, "C4", ls="--", label="F_M/P (torque / l_F)")
    a.invert_yaxis()
    a.set_xlabel("force ratio [-]")
    a.set_ylabel("depth x [m]")
    a.set_title("F/P along depth (Fig. 17b)")
    a.legend()

    a = ax[1, 2]
    a.plot(o["Rc_over_R"], x, "C5")
    a.invert_yaxis()
    a.set_xlabel("borehole ratio Rc/R [-]")
    a.set_ylabel("depth x [m]")
    a.set_title("borehole enlargement (Fig. 15b)")
    for a in ax.flat:
        a.grid(alpha=0.3)
        a.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4), useMathText=True)
    return fig


def _plot_open_loop(plt, o):
    fig, ax = plt.subplots(1, 3, figsize=(14, 4.5), layout="constrained")
    t = o["t"]
    a = ax[0]
    a.plot(t, o["x"], label="x (depth)")
    a.plot(t, o["y"], label="y (horizontal)")
    a.set_xlabel("time t [s]")
    a.set_ylabel("displacement of S [m]")
    a.legend()
    a.set_title("displacement")
    a = ax[1]
    a.plot(t, o["vx"], label="vx")
    a.plot(t, o["vy"], label="vy")
    a.set_xlabel("time t [s]")
    a.set_ylabel("velocity [m/s]")
    a.legend()
    a.set_title("velocity")
    a = ax[2]
    a.plot(t, np.rad2deg(o["theta"]), "C2", label="theta")
    a.set_xlabel("time t [s]")
    a.set_ylabel("inclination theta [deg]", color="C2")
    a2 = a.twinx()
    a2.plot(t, np.rad2deg(o["omega"]), "C3", ls="--", label="omega")
    a2.set_ylabel("angular velocity [deg/s]", color="C3")
    a.set_title("rotation")
    for a in ax:
        a.grid(alpha=0.3)
    return fig
