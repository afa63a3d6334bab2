"""Figures 8-12: the open-loop runs of Sections 3 and 4.1 (constant thrust, torque or
lateral force; Table 1, the Moon unless stated).

Choices where the paper gives no value: Fig. 8a and 12 use ``Pbar = 5`` resp.
``P = 10 N``; Fig. 8b, 9 and 11 are Case II, torque only with gravity off (Section 3.1),
``Mbar = 0.5`` for Fig. 8b and 9; runs last 60 s (600 s for rotation with
``C_theta = 100``, whose time constant ``C_theta/G_r`` is ~115 s).
"""

import numpy as np

from ._analysis import T1, V1, column, decreasing, fmt, increasing, verdict
from ._plots import TAU, XBAR, finish, panels
from ._spec import Check, FigureSpec, FigureSweep

#: Saved states and members per chunk: figures of one structure share one compilation.
NUM_SAVE = 303
CHUNK = 6
#: Lightly damped oscillations take hundreds of steps per period.
SOLVER = {"max_steps": 65_536}
#: Open-loop runs have no controller: the actuation reading does not enter.
OPEN_LOOP = {"actuation": "n/a: open loop"}


def _sweep(drive: dict, axes: dict, *, gravity: float | None = None, mode: str = "grid"):
    base = {"drive": drive, "solver": SOLVER}
    if gravity is not None:
        base["gravity"] = gravity
    return FigureSweep(base, axes, mode=mode, num_save=NUM_SAVE, chunk=CHUNK)


# --------------------------------------------------------------------------------------
# Fig. 8: numerical damping (Section 3.1)
# --------------------------------------------------------------------------------------


def _draw08(d):
    pen, rot = d["pen"], d["rot"]
    fig, ax = panels(2, 2, (12, 8), "Fig. 8: numerical damping")
    for i, c in enumerate(pen["damping.cx"].values):
        t = column(pen, "t")[i] / T1
        ax[0, 0].plot(t, column(pen, "x")[i], label=f"C_x = {c:g} kg/s")
        ax[1, 0].plot(t, column(pen, "vx")[i] / V1, label=f"C_x = {c:g} kg/s")
    for i, c in enumerate(rot["damping.ctheta"].values):
        t = column(rot, "t")[i] / T1
        ax[0, 1].plot(t, column(rot, "theta")[i], label=f"C_theta = {c:g} kg m^2/s")
        ax[1, 1].plot(t, column(rot, "omega")[i] * T1, label=f"C_theta = {c:g} kg m^2/s")
    ax[0, 0].set(xlabel=TAU, ylabel=XBAR, title="(a) penetration, Pbar = 5, Moon: displacement")
    ax[1, 0].set(xlabel=TAU, ylabel="xdot/v1 [-]", title="(a) velocity")
    ax[0, 1].set(
        xlabel=TAU, ylabel="theta [rad]", title="(b) deflection, Mbar = 0.5, no gravity: angle"
    )
    ax[1, 1].set(xlabel=TAU, ylabel="thetadot * t1 [rad]", title="(b) angular velocity")
    finish(ax)
    return fig


def _damped_penetration(d):
    pen = d["pen"]
    px, pv = column(pen, "x").max(1), column(pen, "vx").max(1) / V1
    return (
        f"peak xbar = {fmt(px)}, peak xdot/v1 = {fmt(pv)} for C_x = 0.1, 1, 10 "
        f"(final xbar {fmt(column(pen, 'x')[:, -1])}: the equilibrium "
        "P/(k1 + k_f) does not depend on damping)",
        verdict(decreasing(px) and decreasing(pv)),
    )


def _damped_rotation(d):
    rot = d["rot"]
    t, th = column(rot, "t"), column(rot, "theta")
    rx = np.array([np.interp(5.0, t[i], th[i]) for i in range(len(t))])
    rv = column(rot, "omega").max(1) * T1
    return (
        f"theta at t = 5 s = {fmt(rx)} rad, peak thetadot*t1 = {fmt(rv)} for "
        "C_theta = 1, 10, 100 (all settle at the same theta = Mbar-like "
        "equilibrium later)",
        verdict(decreasing(rx) and decreasing(rv)),
    )


FIG08 = FigureSpec(
    number="8",
    title="Numerical damping (Section 3.1)",
    setup="Open loop, Table 1. (a) Pbar = 5 on the Moon, C_x = 0.1, 1, 10 kg/s, 60 s. "
    "(b) Case II: torque Mbar = 0.5, gravity off, C_theta = 1, 10, 100 kg m^2/s, 60 s. "
    "max_steps = 65,536: the lightly damped C_x = 0.1 run needs ~14,000 steps.",
    sweeps={
        "pen": _sweep({"thrust_bar": 5.0, "duration": 60.0}, {"damping.cx": [0.1, 1.0, 10.0]}),
        "rot": _sweep(
            {"torque_bar": 0.5, "duration": 60.0},
            {"damping.ctheta": [1.0, 10.0, 100.0]},
            gravity=0.0,
        ),
    },
    plots={"fig08_damping.png": _draw08},
    checks=(
        Check(
            '"the displacement and velocity reach the lower (blue) curve due to the '
            'higher value of C_x" (damping suppresses displacement and velocity)',
            _damped_penetration,
        ),
        Check("the same for C_theta in rotation", _damped_rotation),
    ),
    fixed=OPEN_LOOP,
)


# --------------------------------------------------------------------------------------
# Fig. 9: output interval (Section 3.2)
# --------------------------------------------------------------------------------------

#: Output intervals, s, and the chunk of each run: t1/10 is the open-loop default
#: interval, so its run shares the open-loop compilation.
_INTERVALS = {"tau": (T1, 1), "tau/10": (T1 / 10, CHUNK), "tau/100": (T1 / 100, 1)}
_STYLES = {"tau": ("k", "-", 3), "tau/10": ("r", "--", 2), "tau/100": ("b", ":", 1.5)}


def _interval_sweep(interval: float, chunk: int) -> FigureSweep:
    base = {
        "gravity": 0.0,
        "damping": {"ctheta": 10.0},
        "drive": {"torque_bar": 0.5, "duration": 60.0},
        "solver": {**SOLVER, "save_interval": interval},
    }
    return FigureSweep(base, {"damping.ctheta": [10.0]}, num_save=None, chunk=chunk)


def _draw09(d):
    fig, ax = panels(
        1, 2, (12, 4.5), "Fig. 9: output interval (C_theta = 10, Mbar = 0.5, no gravity)"
    )
    for label, f in d.items():
        c, ls, lw = _STYLES[label]
        t = column(f, "t")[0] / T1
        ax[0].plot(t, column(f, "theta")[0], color=c, ls=ls, lw=lw, label=f"output every {label}")
        ax[1].plot(t, column(f, "omega")[0] * T1, color=c, ls=ls, lw=lw, label=f"every {label}")
    ax[0].set(xlabel=TAU, ylabel="theta [rad]", title="angle")
    ax[1].set(xlabel=TAU, ylabel="thetadot * t1 [rad]", title="angular velocity")
    finish(ax)
    return fig


def _interval_free(d):
    tc, thc = column(d["tau"], "t")[0], column(d["tau"], "theta")[0]
    diffs = [
        np.max(np.abs(np.interp(tc, column(d[k], "t")[0], column(d[k], "theta")[0]) - thc))
        for k in ("tau/10", "tau/100")
    ]
    steps = [int(d[k]["num_steps"].values[0]) for k in _INTERVALS]
    rng = float(np.ptp(thc))
    return (
        f"max |theta(tau/10) - theta(tau)| = {diffs[0]:.2e} rad, tau/100: "
        f"{diffs[1]:.2e} rad (theta range {rng:.3g} rad; fine runs interpolated "
        f"linearly onto the coarse times); solver steps {steps}",
        verdict(max(diffs) < 1e-2 * rng),
    )


FIG09 = FigureSpec(
    number="9",
    title="Output interval (Section 3.2)",
    setup="Case II rotation, C_theta = 10, Mbar = 0.5, gravity off, 60 s; states saved every "
    "tau = t1, t1/10, t1/100 (t1 = 1.987 s). The integrator's steps are adaptive and "
    "independent of the output interval (docs/model.md section 8).",
    sweeps={k: _interval_sweep(*v) for k, v in _INTERVALS.items()},
    plots={"fig09_time_step.png": _draw09},
    checks=(
        Check(
            '"increment size of time ... only affects the sampling rate, but not the '
            'results" (curves overlap)',
            _interval_free,
        ),
    ),
    fixed=OPEN_LOOP,
)


# --------------------------------------------------------------------------------------
# Fig. 10: penetration, Moon vs Earth (Section 4.1.1)
# --------------------------------------------------------------------------------------

_PBAR = [5.0, 7.5, 10.0, 30.0, 45.0, 60.0]  # the Moon's three, then Earth's at 6x


def _draw10(d):
    f = d["pen"]
    x, v, t = column(f, "x"), column(f, "vx") / V1, column(f, "t") / T1
    fig, ax = panels(2, 2, (12, 8), "Fig. 10: penetration at constant thrust")
    for i, p in enumerate(_PBAR):
        col = 0 if i < 3 else 1
        ax[0, col].plot(t[i], x[i], label=f"Pbar = {p:g}")
        ax[1, col].plot(t[i], v[i], ls=":", label=f"Pbar = {p:g}")
    for col, g in enumerate(("Moon (1.62 m/s^2)", "Earth (9.81 m/s^2)")):
        ax[0, col].set(xlabel=TAU, ylabel=XBAR, title=f"({'ab'[col]}) displacement, {g}")
        ax[1, col].set(xlabel=TAU, ylabel="xdot/v1 [-]", title=f"({'cd'[col]}) velocity, {g}")
    finish(ax)
    return fig


def _peaks10(d):
    f = d["pen"]
    return column(f, "x").max(1), (column(f, "vx") / V1).max(1)


def _deeper_faster(d):
    xm, vm = _peaks10(d)
    ok = all(increasing(a[:3]) and increasing(a[3:]) for a in (xm, vm))
    return f"max xbar = {fmt(xm)}; max xdot/v1 = {fmt(vm)} (Pbar = {fmt(_PBAR, 'g')})", verdict(ok)


def _sixth_displacement(d):
    xm, _ = _peaks10(d)
    ratio = xm[3:] / xm[:3]
    return (
        f"Earth/Moon max displacement at 6x Pbar: {fmt(ratio, '.3g')} (not 1/6: "
        "the equilibrium P/(k1 + k_f) grows with P faster than k_f grows with g)",
        verdict(bool(np.all(np.abs(ratio - 1 / 6) < 0.1))),
    )


def _faster_on_earth(d):
    _, vm = _peaks10(d)
    ratio = vm[3:] / vm[:3]
    return f"Earth/Moon peak velocity at 6x Pbar: {fmt(ratio, '.3g')}", verdict(
        bool(np.all(ratio > 1))
    )


def _six_times_thrust(d):
    xf = column(d["pen"], "x")[:, -1]
    need = 5.0 * (xf[0] / 5.0) / (xf[3] / 30.0)  # linear in P
    return (
        f"same final depth as Pbar = 5 on the Moon ({xf[0]:.3g} L_B) needs Pbar = "
        f"{need:.3g} on Earth ({need / 5:.2f}x): (k1 + k_f,Earth)/(k1 + k_f,Moon)",
        "partly" if 4 <= need / 5 < 5.5 else verdict(5.5 <= need / 5 <= 6.5),
    )


FIG10 = FigureSpec(
    number="10",
    title="Penetration, Moon vs Earth (Section 4.1.1)",
    setup="Open loop, Table 1, thrust only, 60 s; Pbar = 5, 7.5, 10 on the Moon and 30, 45, 60 "
    "on Earth (Pbar = P/(k1 L_B)). Skin friction k_f = mu rho g pi R L_B = 30.5 N/m on "
    "the Moon, 184.8 N/m on Earth (rho = 1500 kg/m^3, docs/model.md section 3).",
    sweeps={
        "pen": _sweep(
            {"thrust_bar": 5.0, "duration": 60.0},
            {"gravity": ["moon"] * 3 + ["earth"] * 3, "drive.thrust_bar": _PBAR},
            mode="zip",
        )
    },
    plots={"fig10_penetration.png": _draw10},
    checks=(
        Check(
            '"The higher driving force leads to a deeper and faster penetration"', _deeper_faster
        ),
        Check(
            '"The maximum displacement under 1 g is reduced to roughly 1/6 compared to '
            'ones under 1/6 g at six times Pbar"',
            _sixth_displacement,
        ),
        Check('"The amplitude of velocity is faster than the ones under 1/6 g"', _faster_on_earth),
        Check(
            '"the Pbar required on the Earth to penetrate the same depth is roughly '
            'six times that on the Moon"',
            _six_times_thrust,
        ),
    ),
    fixed={**OPEN_LOOP, "projection": "n/a: theta = 0"},
    reading_note="run under the `paper` projection only: thrust alone keeps theta = 0, where "
    "both projections give k1e = k1 and k2e = k2 (‡).",
)


# --------------------------------------------------------------------------------------
# Fig. 11: deflection at constant torque (Section 4.1.2)
# --------------------------------------------------------------------------------------

_MBAR = [0.1, 0.5, 1.0]


def _draw11(d):
    f = d["rot"]
    th, om, t = column(f, "theta"), column(f, "omega"), column(f, "t") / T1
    title = "Fig. 11: deflection at constant torque (C_theta = 100, no gravity)"
    fig, ax = panels(1, 2, (12, 4.5), title)
    for i, m in enumerate(_MBAR):
        ax[0].plot(t[i], th[i], label=f"Mbar = {m:g}")
        ax[1].plot(t[i], om[i] * T1, label=f"Mbar = {m:g}")
    ax[0].set(xlabel=TAU, ylabel="theta [rad]", title="(a) angular displacement")
    ax[1].set(xlabel=TAU, ylabel="thetadot * t1 [rad]", title="(b) angular velocity")
    finish(ax)
    return fig


def _larger_deviation(d):
    final = column(d["rot"], "theta")[:, -1]
    return f"final theta = {fmt(final)} rad", verdict(increasing(final))


def _settles(d):
    th, om = column(d["rot"], "theta"), column(d["rot"], "omega")
    final, peak_w, end_w = th[:, -1], np.abs(om).max(1), np.abs(om[:, -1])
    ok = bool(np.all(end_w < 0.05 * peak_w)) and bool(np.all(th.max(1) <= final * 1.05))
    return (
        f"|thetadot| at the end / peak = {fmt(end_w / peak_w, '.2g')}; theta "
        f"overshoot max/final = {fmt(th.max(1) / final, '.4g')}",
        verdict(ok),
    )


FIG11 = FigureSpec(
    number="11",
    title="Deflection at constant torque (Section 4.1.2)",
    setup="Case II: torque only, Mbar = tau/G_r = 0.1, 0.5, 1 (G_r at theta = 0), gravity off, "
    "C_theta = 100, 600 s (time constant C_theta/G_r ~ 115 s).",
    sweeps={
        "rot": _sweep(
            {"torque_bar": 0.5, "duration": 600.0}, {"drive.torque_bar": _MBAR}, gravity=0.0
        )
    },
    plots={"fig11_deflection.png": _draw11},
    checks=(
        Check('"The higher Mbar leads to the larger deviation"', _larger_deviation),
        Check(
            '"The angular rotation reaches a limited value, and the angular velocity '
            'reduces gradually to zero"',
            _settles,
        ),
    ),
    fixed=OPEN_LOOP,
)


# --------------------------------------------------------------------------------------
# Fig. 12: open-loop directional motion (Section 4.1.3)
# --------------------------------------------------------------------------------------

_RATIOS = [0.01, 0.02, 0.05]
_P0, _F0 = 10.0, 0.5  # N: constant P (F = ratio P) and constant F (P = F / ratio)
_PANELS = [
    ("moon", "constant P"),
    ("moon", "constant F"),
    ("earth", "constant P"),
    ("earth", "constant F"),
]
#: Members in panel order, three F/P ratios each: (gravity, group), P (N), F (N).
_GROUP = [key for key in _PANELS for _ in _RATIOS]
_THRUST = [_P0 if k == "constant P" else _F0 / r for _, k in _PANELS for r in _RATIOS]
_LATERAL = [r * _P0 if k == "constant P" else _F0 for _, k in _PANELS for r in _RATIOS]


def _members(key) -> list[int]:
    return [i for i, gk in enumerate(_GROUP) if gk == key]


def _draw12(d):
    f = d["dir"]
    x, y, t = column(f, "x"), column(f, "y"), column(f, "t") / T1
    title = "Fig. 12: open-loop directional motion, F/P = 0.01, 0.02, 0.05 (M = F l_F)"
    fig, ax = panels(2, 2, (13, 8), title)
    for a, key in zip(ax.flat, _PANELS, strict=True):
        for i in _members(key):
            r = _LATERAL[i] / _THRUST[i]
            line = a.plot(t[i], x[i], label=f"xbar, F/P = {r:g}")[0]
            a.plot(t[i], y[i], ls="--", color=line.get_color(), label=f"ybar, F/P = {r:g}")
        held = "P = 10" if "P" in key[1] else "F = 0.5"
        a.set(
            xlabel=TAU,
            ylabel="xbar, ybar = (x, y)/L_B [-]",
            title=f"{key[0].capitalize()}, {key[1]} ({held} N)",
        )
    finish(ax, fontsize=7)
    return fig


def _deflects_with_ratio(d):
    f = d["dir"]
    x, y, th = column(f, "x"), column(f, "y"), column(f, "theta")
    texts, ok = [], True
    for key in _PANELS:
        idx = _members(key)
        ratio = np.abs(y[idx, -1]) / np.maximum(np.abs(x[idx, -1]), 1e-12)
        ok &= increasing(ratio)
        texts.append(
            f"{key[0]}, {key[1]}: final |theta| = {fmt(np.abs(th[idx, -1]), '.3g')} rad, "
            f"|y|/x = {fmt(ratio, '.3g')}"
        )
    return (
        "; ".join(texts) + " (F/P = 0.01, 0.02, 0.05; with constant F the torque "
        "F l_F, hence theta, is the same for all three)",
        verdict(ok),
    )


def _easier_on_moon(d):
    f = d["dir"]
    x, y, th = column(f, "x"), column(f, "y"), column(f, "theta")
    # The F/P = 0.05 member of the constant-P groups: P = 10 N, F = 0.5 N on both bodies.
    im, ie = (_members((g, "constant P"))[-1] for g in ("moon", "earth"))
    amp = np.hypot(x[im, -1], y[im, -1]) / np.hypot(x[ie, -1], y[ie, -1])
    amp_th = abs(th[im, -1]) / abs(th[ie, -1])
    return (
        f"at P = 10 N, F = 0.5 N: Moon/Earth displacement |r| = {amp:.3g}x, "
        f"inclination {amp_th:.3g}x (friction acts on the axial motion only, so "
        "the rotation barely depends on g)",
        "partly" if amp > 1 and not 4.5 < amp < 7.5 else verdict(amp > 1),
    )


FIG12 = FigureSpec(
    number="12",
    title="Open-loop directional motion (Section 4.1.3)",
    setup="Open loop, Table 1, 60 s. Constant P = 10 N with F = 0.1, 0.2, 0.5 N, and constant "
    "F = 0.5 N with P = 50, 25, 10 N (F/P = 0.01, 0.02, 0.05; the F/P = 0.05 case is the "
    "same P and F in both groups and on both bodies); the lateral force acts at l_F, so "
    "M_act = F l_F. (The paper does not give its P; 10 N keeps theta moderate.)",
    sweeps={
        "dir": _sweep(
            {"thrust": _P0, "duration": 60.0},
            {"gravity": [g for g, _ in _GROUP], "drive.thrust": _THRUST, "drive.lateral": _LATERAL},
            mode="zip",
        )
    },
    plots={"fig12_directional.png": _draw12},
    checks=(
        Check(
            '"The high value of F/P means there is a high potential to deflect and a '
            'low potential to penetrate" (read: the deflection |y|/x grows with F/P)',
            _deflects_with_ratio,
        ),
        Check(
            '"the same value of F/P can drive the robot easier under lunar gravity"; '
            '"the amplitude of the movement can be magnified by approximately six '
            'times from the Earth to the Moon"',
            _easier_on_moon,
        ),
    ),
    fixed=OPEN_LOOP,
)

#: The open-loop figures by name.
OPEN_LOOP_FIGURES = {s.number: s for s in (FIG08, FIG09, FIG10, FIG11, FIG12)}
