"""Figures 14-22: PD tracking of the planned dogleg (Sections 4.2-4.4; Table 2, the Moon).

Choices where the paper gives no value: Fig. 18 runs under the ``lateral`` actuation
reading with ``robot.lateral_arm = b`` (with Eq. 24's independent generalized forces
neither ``l_F`` nor ``a`` vs ``b`` matters beyond ``J_0``, which is symmetric in ``a, b``:
a/b = 0.25 and 4 would coincide). The R_s = 300 m plan keeps its whole arc (it ends at
17.7 m depth; docs/model.md section 6); horizontal movement is compared at the planned
depth of 10 m.
"""

import math

import numpy as np

from ._analysis import at_depth, column, decreasing, fmt, increasing, verdict, where_max
from ._plots import (
    DEPTH,
    HORIZONTAL,
    RC_LABEL,
    XBAR,
    borehole,
    depth_panel,
    finish,
    max_rc,
    panels,
    rc_panels,
)
from ._readings import Reading
from ._spec import Check, FigureSpec, FigureSweep

#: Saved states per member (resolves the F/P spikes where the plan changes segment) and
#: members per chunk: figures of one structure share one compilation.
NUM_SAVE = 401
CHUNK = 4
#: The Table 2 plan: kick-off depth (m), arc radius (m), build angle (rad).
KICK_OFF, RADIUS, BUILD = 2.0, 100.0, math.radians(3)
ARC_END = KICK_OFF + RADIUS * math.sin(BUILD)  # planned depth where the arc ends, m
#: Layer blend for the total-memory reading of Fig. 20, m (docs/model.md sections 3.1,
#: 4.2): with sharp layers the total reaction jumps with the stiffness and the run chatters
#: until it exhausts its step budget; 1 to 5 cm let it through with the same max Rc/R to
#: 5 digits on the layered Fig. 20 run.
TRANSITION_WIDTH = 0.05


def _sweep(base: dict, axes: dict, *, mode: str = "grid", chunk: int = CHUNK, **kw):
    return FigureSweep(base, axes, mode=mode, num_save=NUM_SAVE, chunk=chunk, **kw)


def _on_arc(f) -> np.ndarray:
    """Saved states on the Table 2 arc, by planned arc length s_ref, per member."""
    s = column(f, "s_ref")
    return (s > KICK_OFF) & (s < KICK_OFF + RADIUS * BUILD)


def _colour_bar(fig, ax, sc) -> None:
    fig.colorbar(sc, ax=ax, label=RC_LABEL)


# --------------------------------------------------------------------------------------
# Fig. 14-15: trajectory tracking (Section 4.2)
# --------------------------------------------------------------------------------------


def _rates(f):
    """Time (s), simulated and planned positions (m) and velocities (m/s), member 0."""
    t, x, y = column(f, "t")[0], column(f, "x")[0], column(f, "y")[0]
    xr, yr = column(f, "x_ref")[0], column(f, "y_ref")[0]
    vx, vy = column(f, "vx")[0], column(f, "vy")[0]
    return t, (x, y, vx, vy), (xr, yr, np.gradient(xr, t), np.gradient(yr, t))


def _draw14(d):
    t, sim, des = _rates(d["track"])
    fig, ax = panels(
        2, 2, (12, 8), "Fig. 14: Table 2 PD tracking (R_s = 100 m, 3 deg, 2 mm/s, Moon)"
    )
    scale = (1.0, 1.0, 1e3, 1e3)
    labels = ("x [m]", "y [m]", "xdot [mm/s]", "ydot [mm/s]")
    for a, s, p, k, lab in zip(ax.flat, sim, des, scale, labels, strict=True):
        a.plot(t, s * k, label="Sim")
        a.plot(t, p * k, "k--", label="Designed")
        a.set(xlabel="time t [s]", ylabel=lab)
    finish(ax, fontsize=10)
    return fig


def _draw15(d):
    f = d["track"]
    fig, ax = panels(1, 2, (11, 5), "Fig. 15: borehole development")
    _colour_bar(fig, ax[0], borehole(ax[0], f, 0, "(a) trajectory coloured by Rc/R"))
    rc_panels(ax[1], None, f, ["R_s = 100 m"], ("(b) borehole ratio along depth", None))
    finish(ax, legend=False)
    return fig


def _follows_plan(d):
    f = d["track"]
    t, (x, y, vx, vy), (xr, yr, vxr, vyr) = _rates(f)
    ex, ey = np.max(np.abs(x - xr)), np.max(np.abs(y - yr))
    dv_all = np.hypot(vx - vxr, vy - vyr)
    dv = float(np.sqrt(np.mean(dv_all**2)))
    dv_mid = float(np.max(dv_all[(t > 0.05 * t[-1]) & (t < 0.95 * t[-1])]))
    p_end = float(column(f, "P")[0, -1])
    return (
        f"max |x - x_ref| = {ex:.3g} m (an axial lag P/k_P1: the incremental soil "
        f"reaction reaches P = {p_end:.0f} N at 10 m, so the axial error is "
        f"{p_end / 1e3:.2f} m with k_P1 = 1e3), max |y - y_ref| = {ey:.3g} m; velocity "
        f"error RMS {dv * 1e3:.3g} mm/s, max {dv_mid * 1e3:.3g} mm/s away from the "
        "start and end (where the plan starts and stops at V_s = 2 mm/s)",
        "partly" if ex > 0.05 else "reproduced",
    )


def _borehole_grows_and_closes(d):
    f = d["track"]
    rc = column(f, "Rc_over_R")[0]
    peak, end = float(np.nanmax(rc[_on_arc(f)[0]])), rc[-1]
    return (
        f"max Rc/R on the arc {peak:.4g}, Rc/R at the end {end:.5f}",
        verdict(peak > 1.001 and end < 1.001),
    )


FIG14_15 = FigureSpec(
    number="14-15",
    title="Trajectory tracking via PD control (Section 4.2)",
    setup="Table 2 (constant k1 = 10, k2 = 5 N/m, Moon), dogleg plan: kick-off 2 m, "
    "R_s = 100 m, theta_R = 3 deg, total depth 10 m, V_s = 2 mm/s (5,003 s).",
    sweeps={"track": _sweep({}, {"plan.radius": [RADIUS]})},
    plots={"fig14_tracking.png": _draw14, "fig15_borehole.png": _draw15},
    checks=(
        Check(
            '"the prediction follows well with the specified trajectory in both '
            'displacements and velocities"',
            _follows_plan,
        ),
        Check(
            '"R_c increases from segment 1 to segment 2. Near the end of segment 2, '
            'the R_c decreases to R again"',
            _borehole_grows_and_closes,
        ),
    ),
)


# --------------------------------------------------------------------------------------
# Fig. 16-17: curvature of the planned trajectory (Section 4.3.1)
# --------------------------------------------------------------------------------------

_RADII = [30.0, 100.0, 300.0]
_RADII_LABELS = [f"R_s = {r:g} m" for r in _RADII]


def _draw16(d):
    f = d["track"]
    fig, ax = panels(1, 3, (13, 5), "Fig. 16: the three designed traces (theta_R = 3 deg)")
    for i, a in enumerate(ax):
        a.plot(column(f, "y_ref")[i], column(f, "x_ref")[i], "k")
        dls = 1718.87 / _RADII[i]  # deg/30 m
        depth_panel(a, HORIZONTAL, f"({'abc'[i]}) {_RADII_LABELS[i]}, DLS = {dls:.3g} deg/30 m")
    finish(ax)
    return fig


def _draw17(d):
    f = d["track"]
    fig, ax = panels(2, 3, (16, 9), "Fig. 17: different DLS (R_s = 30, 100, 300 m)")
    for i, lab in enumerate(_RADII_LABELS):
        ax[0, 0].plot(column(f, "y")[i], column(f, "x")[i], label=lab)
        ax[0, 1].plot(np.rad2deg(column(f, "theta")[i]), column(f, "x")[i], label=lab)
    depth_panel(ax[0, 0], "ybar = y/L_B [-]", "(a) displacement", ylabel=XBAR)
    depth_panel(ax[0, 1], "inclination theta [deg]", "(a) angular rotation", ylabel=XBAR)
    rc_panels(ax[1, 1], ax[1, 0], f, _RADII_LABELS, ("(c) borehole ratio", "(b) force ratio"))
    vmax = max_rc(f)
    borehole(ax[0, 2], f, 0, f"(d) {_RADII_LABELS[0]}", vmax=vmax)
    _colour_bar(fig, ax[1, 2], borehole(ax[1, 2], f, 2, f"(d) {_RADII_LABELS[2]}", vmax=vmax))
    finish(ax, fontsize=7)
    return fig


def _force_with_curvature(d):
    f = d["track"]
    fp, fm = column(f, "max_F_over_P"), column(f, "max_FM_over_P")
    return (
        f"max |F/P| = {fmt(fp, '.4g')}, max |F_M/P| = {fmt(fm, '.4g')} for R_s = 30, 100, 300 m",
        verdict(decreasing(fp)),
    )


def _wider_with_curvature(d):
    f = d["track"]
    y10 = [at_depth(f, i, "y", 10.0) for i in range(len(_RADII))]
    return f"y where the plan reaches 10 m depth: {fmt(y10, '.4g')} m", verdict(decreasing(y10))


def _slender_when_gentle(d):
    rc = column(d["track"], "max_Rc_over_R")
    return f"max Rc/R = {fmt(rc, '.5g')}", verdict(decreasing(rc))


FIG16_17 = FigureSpec(
    number="16-17",
    title="Effect of the curvature of the planned trajectory (Section 4.3.1)",
    setup="Table 2, R_s = 30, 100, 300 m (DLS 57.3, 17.2, 5.7 deg/30 m), theta_R = 3 deg. The "
    "R_s = 300 m arc alone is 15.7 m deep, so that plan ends at 17.7 m depth (8,854 s); "
    "members are aligned on progress and, below, on planned depth.",
    sweeps={"track": _sweep({}, {"plan.radius": _RADII})},
    plots={"fig16_traces.png": _draw16, "fig17_dls.png": _draw17},
    checks=(
        Check(
            '"the higher curvature of trajectory produces ... higher value of F/P"',
            _force_with_curvature,
        ),
        Check(
            '"the higher curvature of trajectory produces a larger horizontal movement"',
            _wider_with_curvature,
        ),
        Check(
            '"For the small curvature case, the shape of the wellbore becomes '
            'slender" (smaller Rc/R)',
            _slender_when_gentle,
        ),
    ),
)


# --------------------------------------------------------------------------------------
# Fig. 18: rotation centre (Section 4.3.2)
# --------------------------------------------------------------------------------------

_AB = [0.25, 1.0, 4.0]
_ARM = [1.0 / (1.0 + r) for r in _AB]  # l_F = b = L_B / (1 + a/b), m


def _draw18(d):
    f = d["track"]
    labels = [f"a/b = {r:g} (l_F = b = {b:.2g} m)" for r, b in zip(_AB, _ARM, strict=True)]
    title = "Fig. 18: rotation centre a/b, l_F = b, control.actuation = 'lateral'"
    fig, ax = panels(1, 2, (12, 5.5), title)
    titles = ("(b) borehole ratio", "(a) force ratio (lateral actuation: F_M = F)")
    rc_panels(ax[1], ax[0], f, labels, titles)
    finish(ax, fontsize=7)
    return fig


def _optimal_centre(d):
    f = d["track"]
    rc, fp = column(f, "max_Rc_over_R"), column(f, "max_F_over_P")
    return (
        f"max Rc/R = {fmt(rc, '.5g')} for a/b = 0.25, 1, 4; max |F/P| = {fmt(fp, '.3g')}",
        verdict(bool(rc[1] < rc[0] < rc[2])),
    )


FIG18 = FigureSpec(
    number="18",
    title="Effect of the rotation centre (Section 4.3.2)",
    setup="Table 2 plan and gains, a/b = 0.25, 1, 4 with l_F = b (0.8, 0.5, 0.2 m) and "
    'control.actuation = "lateral" (one lateral pad force F acting across the axis and '
    "as the torque F l_F): only then does l_F enter the motion. With Eq. 24's independent "
    "forces a/b = 0.25 and 4 give the same J_0 and the same run, so the paper's Fig. 18 "
    "needs the lateral reading; the independent columns of the readings matrix say what "
    "independent actuation gives.",
    sweeps={"track": _sweep({}, {"robot.a_over_b": _AB, "robot.lateral_arm": _ARM}, mode="zip")},
    plots={"fig18_rotation_centre.png": _draw18},
    checks=(
        Check(
            '"a/b = 1 has the optimal bore hole diameter ... The maximum R_c/R is '
            'produced at a/b = 4"',
            _optimal_centre,
        ),
    ),
    reading=Reading(actuation="lateral"),
    reading_note="its own reading is `incremental/lateral/paper`. With Eq. 24's independent "
    "forces a/b = 0.25 and 4 give the same J_0 and the same run (docs/model.md section "
    "5.4), so the paper's Fig. 18 needs `lateral` actuation; the `ind` columns say what "
    "independent actuation gives.",
)


# --------------------------------------------------------------------------------------
# Fig. 19: cruising speed (Section 4.3.3)
# --------------------------------------------------------------------------------------

_SPEEDS = [0.001, 0.005, 0.01, 0.02]  # m/s


def _draw19(d):
    f = d["track"]
    labels = [f"V_s = {v * 1e3:g} mm/s" for v in _SPEEDS]
    fig, ax = panels(1, 3, (16, 5.5), "Fig. 19: cruising speed")
    rc_panels(ax[1], ax[0], f, labels, ("(a) borehole ratio", "(a) force ratio"))
    sc = borehole(ax[2], f, 0, "(b) borehole, V_s = 1 mm/s", vmax=max_rc(f))
    _colour_bar(fig, ax[2], sc)
    finish(ax, fontsize=7)
    return fig


def _slender_when_fast(d):
    rc = column(d["track"], "max_Rc_over_R")
    return (
        f"max Rc/R = {fmt(rc, '.7g')}: falls, but by only {rc[0] - rc[-1]:.1e} over a "
        "20x change of speed (the tracked attitude, hence the borehole, barely depends "
        "on V_s in this model)",
        verdict(decreasing(rc)),
    )


def _force_with_speed(d):
    f = d["track"]
    fp, fm = column(f, "max_F_over_P"), column(f, "max_FM_over_P")
    ratio, arc = np.abs(column(f, "F_over_P")), _on_arc(f)
    fp_arc = [float(np.mean(ratio[i][arc[i]])) for i in range(len(_SPEEDS))]
    return (
        f"mean |F/P| on the arc = {fmt(fp_arc, '.5g')}; max |F/P| = "
        f"{fmt(fp, '.5g')} (a spike at the arc's end, sampled at {NUM_SAVE} "
        f"states); max |F_M/P| = {fmt(fm, '.4g')}. A rise of ~2 %",
        verdict(increasing(fp_arc) and increasing(fp)),
    )


def _transitions(d):
    f = d["track"]
    # Transition regions: around the kick-off (planned depth 1.5-3 m) and the arc's end.
    xr, r = column(f, "x_ref"), column(f, "Rc_over_R")
    n = len(_SPEEDS)
    t12 = [where_max(r[i], (xr[i] > 1.5) & (xr[i] < 3.0)) for i in range(n)]
    t23 = [where_max(r[i], (xr[i] > ARC_END - 0.5) & (xr[i] < ARC_END + 1.0)) for i in range(n)]
    return (
        f"max Rc/R at planned depth 1.5-3 m: {fmt(t12, '.7g')}; around the arc's "
        f"end: {fmt(t23, '.7g')}",
        verdict(bool(np.argmin(t12) == 0) and bool(np.argmin(t23) == n - 1)),
    )


FIG19 = FigureSpec(
    number="19",
    title="Effect of the cruising speed (Section 4.3.3)",
    setup="Table 2, V_s = 1, 5, 10, 20 mm/s (runs of 10,006 to 500 s, aligned on progress and "
    "planned depth).",
    sweeps={"track": _sweep({}, {"plan.speed": _SPEEDS})},
    plots={"fig19_speed.png": _draw19},
    checks=(
        Check(
            '"The maximum R_c/R is decreased with the higher value of velocity"', _slender_when_fast
        ),
        Check('"the value of F/P is increased with the rise in velocity"', _force_with_speed),
        Check(
            '"In the transition region between segments 1 and 2, the value of R_c/R is '
            "lower under the velocity of 1 mm/s. In contrast, ... smaller with the "
            "faster locomotive velocity during the transition region between segments 2 "
            'and 3"',
            _transitions,
        ),
    ),
)


# --------------------------------------------------------------------------------------
# Fig. 20: layered vs uniform formations (Section 4.4.1)
# --------------------------------------------------------------------------------------

_K1 = [1.0, 50.0, 100.0]  # N/m, uniform soils
_INTERFACES = [2.0, 7.3]  # m: the hard layer of Eq. 25


def _draw20(d):
    uni, lay = d["uniform"], d["layered"]
    fig, ax = panels(1, 3, (16, 5.5), "Fig. 20: layered vs uniform formations")
    rc_panels(ax[0], None, uni, [f"uniform k1 = {k:g} N/m" for k in _K1])
    ax[0].plot(
        column(lay, "Rc_over_R")[0], column(lay, "x")[0], "k", lw=2, label="layered k1 = 1:100:1"
    )
    for depth in _INTERFACES:
        ax[0].axhline(depth, color="gray", lw=0.8, ls=":")
    ax[0].set_title("(a) borehole ratio (k2/k1 = 0.5)")
    ax[0].legend(fontsize=7)
    vmax = max_rc(uni, lay)
    borehole(ax[1], uni, 2, "(b) uniform k1 = 100 N/m", vmax=vmax)
    _colour_bar(fig, ax[2], borehole(ax[2], lay, 0, "(b) layered 1:100:1", vmax=vmax))
    finish(ax, legend=False)
    return fig


def _in_hard_layer(f, i: int) -> np.ndarray:
    xr = column(f, "x_ref")[i]
    return (xr >= _INTERFACES[0]) & (xr < _INTERFACES[1])


def _attitude_error(f, i: int) -> float:
    """Mean |theta - theta_ref| over the hard layer's planned depths, deg."""
    e = np.abs(column(f, "theta")[i] - column(f, "theta_ref")[i])
    return float(np.rad2deg(np.mean(e[_in_hard_layer(f, i)])))


def _elongated_when_hard(d):
    rc = column(d["uniform"], "max_Rc_over_R")
    return f"max Rc/R = {fmt(rc, '.5g')} for uniform k1 = 1, 50, 100 N/m", verdict(increasing(rc))


def _hard_layer_steers(d):
    uni, lay = d["uniform"], d["layered"]
    te_u = [_attitude_error(uni, i) for i in range(len(_K1))]
    te_l = _attitude_error(lay, 0)
    rh_u = [where_max(column(uni, "Rc_over_R")[i], _in_hard_layer(uni, i)) for i in range(3)]
    rh_l = where_max(column(lay, "Rc_over_R")[0], _in_hard_layer(lay, 0))
    rc_l = float(lay["max_Rc_over_R"].values[0])
    return (
        f"mean |theta - theta_ref| over planned depths 2-7.3 m: layered {te_l:.3g} "
        f"deg; uniform k1 = 1, 50, 100: {fmt(te_u, '.3g')} deg. Max Rc/R there: "
        f"layered {rh_l:.5g}; uniform {fmt(rh_u, '.5g')} (overall max layered "
        f"{rc_l:.5g}). In the hard layer the layered run steers about as the "
        "uniform 100 N/m soil does (similar attitude error, somewhat lower Rc/R), "
        "and clearly worse than the soft soils: stiffness hinders steering here",
        verdict(te_l < min(te_u)),
    )


FIG20 = FigureSpec(
    number="20",
    title="Layered formation vs uniform ones (Section 4.4.1)",
    setup="Table 2 plan and gains; uniform k1 = 1, 50, 100 N/m and layered k1 = 1:100:1 "
    "(interfaces 2 m and 7.3 m, Eq. 25), k2/k1 = 0.5 throughout; incremental soil memory "
    f"(under total memory: soil.transition_width = {TRANSITION_WIDTH:g} m, see the readings).",
    sweeps={
        "uniform": _sweep({"soil": {"k2_over_k1": 0.5}}, {"soil.k1": _K1}),
        "layered": _sweep(
            {"soil": {"model": "layered", "interfaces": _INTERFACES, "k2_over_k1": 0.5}},
            {"soil.k1": [[1.0, 100.0, 1.0]]},
            chunk=1,
            per_memory={"total": {"soil": {"transition_width": TRANSITION_WIDTH}}},
        ),
    },
    plots={"fig20_layered.png": _draw20},
    reading_note="under `total` memory the layered run blends its layers over "
    f"`soil.transition_width = {TRANSITION_WIDTH:g} m` (docs/model.md sections 3.1, 4.2). With "
    "sharp 1:100:1 layers the total reaction jumps with the stiffness, the run chatters at "
    "the 2 m interface and exhausts its 16,384-step budget; 5 cm is docs/model.md's "
    "measured width (1,007 steps), small against the 5.3 m hard layer, and widths of 1 to "
    "5 cm give the same max Rc/R to 5 digits.",
    checks=(
        Check(
            "\"The locomotion in 'harder' regolith could lead to a more elongated "
            'borehole shape" (read: a larger Rc/R in stiffer uniform soil)',
            _elongated_when_hard,
        ),
        Check(
            "\"the segment with a 'hard' formation actually helps the robot to maintain "
            'a good steering stability and adjustment of its attitude angle" (read: '
            "the layered run steers better in its hard layer than uniform soils do)",
            _hard_layer_steers,
        ),
    ),
)


# --------------------------------------------------------------------------------------
# Fig. 21-22: linear formations (Section 4.4.2)
# --------------------------------------------------------------------------------------

_SLOPES = [1.0, 1.5, 2.0]  # delta_a, N/m^2
_K_RATIOS = [0.5, 1.0, 2.0]  # k2/k1 = delta_l/delta_a


def _draw21(d):
    f = d["track"]
    labels = [f"delta_a = {s:g} N/m^2" for s in _SLOPES]
    fig, ax = panels(1, 3, (16, 5.5), "Fig. 21: linear formations, k2/k1 = delta_l/delta_a = 0.5")
    for i, lab in enumerate(labels):
        ax[0].plot(np.rad2deg(column(f, "theta")[i]), column(f, "x")[i], label=lab)
    ax[0].plot(
        np.rad2deg(column(f, "theta_ref")[0]), column(f, "x_ref")[0], "k--", lw=1, label="planned"
    )
    depth_panel(ax[0], "inclination theta [deg]", "angular deflection", ylabel=DEPTH)
    rc_panels(ax[2], ax[1], f, labels, ("borehole ratio", "force ratio"))
    finish(ax, fontsize=7)
    return fig


def _attitude_on_arc(f):
    """Peak theta (deg) and mean |theta - theta_ref| on the arc (deg), per member."""
    th, thr, xr = (
        np.rad2deg(column(f, "theta")),
        np.rad2deg(column(f, "theta_ref")),
        column(f, "x_ref"),
    )
    arc = (xr > KICK_OFF) & (xr < ARC_END)
    return th.max(1), [float(np.mean(np.abs(th[i] - thr[i])[arc[i]])) for i in range(len(th))]


def _deflects_when_stiff(d):
    peak, lag = _attitude_on_arc(d["track"])
    return (
        f"peak theta = {fmt(peak, '.6g')} deg (theta_R = 3 deg); mean "
        f"|theta - theta_ref| on the arc = {fmt(lag, '.3g')} deg",
        verdict(increasing(peak)),
    )


def _adjusts_when_stiff(d):
    _, lag = _attitude_on_arc(d["track"])
    return f"mean attitude error on the arc = {fmt(lag, '.3g')} deg", verdict(decreasing(lag))


FIG21 = FigureSpec(
    number="21",
    title="Linear formations (Section 4.4.2)",
    setup="Table 2 plan and gains; k1 = delta_a x with delta_a = 1, 1.5, 2 N/m^2 and k2/k1 = 0.5.",
    sweeps={
        "track": _sweep(
            {"soil": {"model": "linear", "k2_over_k1": 0.5}}, {"soil.slope_axial": _SLOPES}, chunk=3
        )
    },
    plots={"fig21_linear.png": _draw21},
    checks=(
        Check(
            '"steering in media of the higher stiffness, it can achieve the higher '
            'angular deflection"',
            _deflects_when_stiff,
        ),
        Check(
            '"steering in regolith with a higher stiffness makes it easier to adjust '
            'the attitude angle" (read: smaller attitude error)',
            _adjusts_when_stiff,
        ),
    ),
)


def _draw22(d):
    f = d["track"]
    labels = [f"k2/k1 = {r:g}" for r in _K_RATIOS]
    title = "Fig. 22: stiffness ratio k2/k1 (linear soil, delta_a = 1 N/m^2)"
    fig, ax = panels(1, 2, (12, 5.5), title)
    rc_panels(ax[1], ax[0], f, labels, ("(b) borehole ratio", "(a) force ratio"))
    finish(ax, fontsize=7)
    return fig


def _slender_when_ratio_high(d):
    f = d["track"]
    rc, mean_rc = column(f, "max_Rc_over_R"), column(f, "mean_Rc_over_R")
    fp = column(f, "max_F_over_P")
    return (
        f"max Rc/R = {fmt(rc, '.6g')} (a change of {rc[0] - rc[-1]:.1e}: small), mean "
        f"Rc/R = {fmt(mean_rc, '.6g')}; max |F/P| = {fmt(fp, '.3g')}",
        verdict(decreasing(rc)),
    )


FIG22 = FigureSpec(
    number="22",
    title="Stiffness ratio k2/k1 (Section 4.4.2)",
    setup="Table 2 plan and gains; linear soil delta_a = 1 N/m^2, k2/k1 = delta_l/delta_a = "
    "0.5, 1, 2.",
    sweeps={
        "track": _sweep(
            {"soil": {"model": "linear", "slope_axial": 1.0}},
            {"soil.k2_over_k1": _K_RATIOS},
            chunk=3,
        )
    },
    plots={"fig22_stiffness_ratio.png": _draw22},
    checks=(
        Check(
            '"the higher stiffness ratios of k2/k1 leads to a slenderer wellbore '
            'geometry" (smaller Rc/R)',
            _slender_when_ratio_high,
        ),
    ),
)

#: The tracking figures by name.
TRACKING_FIGURES = {s.number: s for s in (FIG14_15, FIG16_17, FIG18, FIG19, FIG20, FIG21, FIG22)}
