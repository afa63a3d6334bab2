"""The paper's Figures 8-12, 14-15 and 16-22, regenerated from the model with the sweep API.

Each ``fig_*`` function runs its sweep(s), draws a PNG (axes with units; dimensionless
quantities as in the paper: ``xbar = x/L_B``, ``tau_1 = t/t1``, ``xdot_bar = xdot/v1``,
marked ``[-]``) and returns a `Finding` list: the paper's claim (quoted or paraphrased
from Sections 3-4), what the model gives (the numbers that decide it) and a verdict.
`write_figures` runs them all and writes ``figures.md``.

Choices where the paper does not give a value (stated in ``figures.md`` too):

- Fig. 8a and 12 use ``Pbar = 5`` resp. ``P = 10 N`` on the Moon; Fig. 8b, 9 and 11 are
  Case II, torque only with gravity off (Section 3.1), ``Mbar = 0.5`` for Fig. 8b/9;
  open-loop runs last 60 s (600 s for rotation with ``C_theta = 100``, whose time
  constant ``C_theta/G_r`` is ~115 s).
- Fig. 18 uses ``control.actuation = "lateral"`` with ``robot.lateral_arm = b``: with
  Eq. 24's independent generalized forces neither ``l_F`` nor ``a`` vs ``b`` matters
  beyond ``J_0``, which is symmetric in ``a, b`` (a/b = 0.25 and 4 would coincide).
- The R_s = 300 m plan keeps its whole arc (it ends at 17.7 m depth; Section 6 of
  MODEL.md); horizontal movement is compared at the planned depth of 10 m.
"""

import dataclasses
import json
import math
import pathlib
import sys
import time
from collections.abc import Callable

import numpy as np

from ._sweep import flat_members, sweep

#: Saved states per member in the figures' sweeps (one compilation per structure).
NUM_SAVE_OPEN = 303
NUM_SAVE_TRACK = 401
#: Members per chunk for each structure, so that figures of one structure share a compile.
CHUNK_OPEN = 6
CHUNK_TRACK = 4


@dataclasses.dataclass
class Finding:
    """One claim of the paper and what the model says about it."""

    claim: str
    result: str
    verdict: str  # "reproduced" | "not reproduced" | "partly" | "n/a"


@dataclasses.dataclass
class FigureResult:
    number: str
    title: str
    files: list[str]
    setup: str
    findings: list[Finding]


def _mpl():
    from ._plot import _mpl as mpl

    return mpl()


def _v(ok: bool) -> str:
    return "reproduced" if ok else "not reproduced"


def _f(ds):
    return flat_members(ds)


def _arr(f, name) -> np.ndarray:
    return np.asarray(f[name].values, dtype=float)


def _fmt(xs, spec=".4g") -> str:
    return ", ".join(format(float(x), spec) for x in xs)


def _increasing(xs) -> bool:
    return bool(np.all(np.diff(np.asarray(xs, dtype=float)) > 0))


def _decreasing(xs) -> bool:
    return bool(np.all(np.diff(np.asarray(xs, dtype=float)) < 0))


def _at_depth(f, i: int, name: str, depth: float) -> float:
    """``name`` of member ``i`` where its planned depth ``x_ref`` first reaches ``depth``."""
    xr = _arr(f, "x_ref")[i]
    v = _arr(f, name)[i]
    k = int(np.searchsorted(xr, depth))
    k = min(max(k, 1), len(xr) - 1)
    w = (depth - xr[k - 1]) / (xr[k] - xr[k - 1]) if xr[k] != xr[k - 1] else 1.0
    return float(v[k - 1] + np.clip(w, 0, 1) * (v[k] - v[k - 1]))


def _run(base, axes, *, mode="grid", num_save, chunk, log):
    ds = sweep(base, axes, mode=mode, num_save=num_save, chunk_size=chunk, progress=log)
    bad = [s for s in np.asarray(ds["status"].values).ravel() if s != "ok"]
    if bad:
        log.message(f"warning: {len(bad)} member(s) failed: {bad[0]}")
    return ds


# --------------------------------------------------------------------------------------
# Scales (Table 1, Moon): t1 = 2 pi sqrt(m/k1), v1 = L_B/t1
# --------------------------------------------------------------------------------------

#: Open-loop runs: lightly damped oscillations take hundreds of steps per period.
_OPEN_SOLVER = {"max_steps": 65_536}
_T1 = 2 * math.pi * math.sqrt(1.0 / 10.0)
_V1 = 1.0 / _T1


# --------------------------------------------------------------------------------------
# Section 3: numerical procedures
# --------------------------------------------------------------------------------------


def fig08(out: pathlib.Path, log) -> FigureResult:
    pen = _f(
        _run(
            {"drive": {"thrust_bar": 5.0, "duration": 60.0}, "solver": _OPEN_SOLVER},
            {"damping.cx": [0.1, 1.0, 10.0]},
            num_save=NUM_SAVE_OPEN,
            chunk=CHUNK_OPEN,
            log=log,
        )
    )
    rot = _f(
        _run(
            {
                "gravity": 0.0,
                "drive": {"torque_bar": 0.5, "duration": 60.0},
                "solver": _OPEN_SOLVER,
            },
            {"damping.ctheta": [1.0, 10.0, 100.0]},
            num_save=NUM_SAVE_OPEN,
            chunk=CHUNK_OPEN,
            log=log,
        )
    )
    plt = _mpl()
    fig, ax = plt.subplots(2, 2, figsize=(12, 8), layout="constrained")
    for i, c in enumerate(pen["damping.cx"].values):
        t = _arr(pen, "t")[i] / _T1
        ax[0, 0].plot(t, _arr(pen, "x")[i], label=f"C_x = {c:g} kg/s")
        ax[1, 0].plot(t, _arr(pen, "vx")[i] / _V1, label=f"C_x = {c:g} kg/s")
    for i, c in enumerate(rot["damping.ctheta"].values):
        t = _arr(rot, "t")[i] / _T1
        ax[0, 1].plot(t, _arr(rot, "theta")[i], label=f"C_theta = {c:g} kg m^2/s")
        ax[1, 1].plot(t, _arr(rot, "omega")[i] * _T1, label=f"C_theta = {c:g} kg m^2/s")
    ax[0, 0].set(
        xlabel="tau_1 = t/t1 [-]",
        ylabel="xbar = x/L_B [-]",
        title="(a) penetration, Pbar = 5, Moon: displacement",
    )
    ax[1, 0].set(xlabel="tau_1 = t/t1 [-]", ylabel="xdot/v1 [-]", title="(a) velocity")
    ax[0, 1].set(
        xlabel="tau_1 = t/t1 [-]",
        ylabel="theta [rad]",
        title="(b) deflection, Mbar = 0.5, no gravity: angle",
    )
    ax[1, 1].set(
        xlabel="tau_1 = t/t1 [-]", ylabel="thetadot * t1 [rad]", title="(b) angular velocity"
    )
    for a in ax.flat:
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.suptitle("Fig. 8: numerical damping")
    fig.savefig(out / "fig08_damping.png", dpi=110)
    plt.close(fig)
    px, pv = _arr(pen, "x").max(1), _arr(pen, "vx").max(1) / _V1
    t_rot = _arr(rot, "t")
    rx = np.array([np.interp(5.0, t_rot[i], _arr(rot, "theta")[i]) for i in range(3)])
    rv = _arr(rot, "omega").max(1) * _T1
    ok_pen = _decreasing(px) and _decreasing(pv)
    ok_rot = _decreasing(rx) and _decreasing(rv)
    return FigureResult(
        "8",
        "Numerical damping (Section 3.1)",
        ["fig08_damping.png"],
        "Open loop, Table 1. (a) Pbar = 5 on the Moon, C_x = 0.1, 1, 10 kg/s, 60 s. "
        "(b) Case II: torque Mbar = 0.5, gravity off, C_theta = 1, 10, 100 kg m^2/s, 60 s. "
        "max_steps = 65,536: the lightly damped C_x = 0.1 run needs ~14,000 steps.",
        [
            Finding(
                '"the displacement and velocity reach the lower (blue) curve due to the '
                'higher value of C_x" (damping suppresses displacement and velocity)',
                f"peak xbar = {_fmt(px)}, peak xdot/v1 = {_fmt(pv)} for C_x = 0.1, 1, 10 "
                f"(final xbar {_fmt(_arr(pen, 'x')[:, -1])}: the equilibrium "
                "P/(k1 + k_f) does not depend on damping)",
                _v(ok_pen),
            ),
            Finding(
                "the same for C_theta in rotation",
                f"theta at t = 5 s = {_fmt(rx)} rad, peak thetadot*t1 = {_fmt(rv)} for "
                "C_theta = 1, 10, 100 (all settle at the same theta = Mbar-like "
                "equilibrium later)",
                _v(ok_rot),
            ),
        ],
    )


def fig09(out: pathlib.Path, log) -> FigureResult:
    base = {
        "gravity": 0.0,
        "damping": {"ctheta": 10.0},
        "drive": {"torque_bar": 0.5, "duration": 60.0},
    }
    runs = {}
    for label, interval in (("tau", _T1), ("tau/10", _T1 / 10), ("tau/100", _T1 / 100)):
        b = dict(base, solver={**_OPEN_SOLVER, "save_interval": interval})
        chunk = CHUNK_OPEN if label == "tau/10" else 1  # tau/10 shares the open-loop compile
        runs[label] = _f(_run(b, {"damping.ctheta": [10.0]}, num_save=None, chunk=chunk, log=log))
    plt = _mpl()
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.5), layout="constrained")
    styles = {"tau": ("k", "-", 3), "tau/10": ("r", "--", 2), "tau/100": ("b", ":", 1.5)}
    for label, f in runs.items():
        c, ls, lw = styles[label]
        t = _arr(f, "t")[0] / _T1
        ax[0].plot(t, _arr(f, "theta")[0], color=c, ls=ls, lw=lw, label=f"output every {label}")
        ax[1].plot(t, _arr(f, "omega")[0] * _T1, color=c, ls=ls, lw=lw, label=f"every {label}")
    ax[0].set(xlabel="tau_1 = t/t1 [-]", ylabel="theta [rad]", title="angle")
    ax[1].set(xlabel="tau_1 = t/t1 [-]", ylabel="thetadot * t1 [rad]", title="angular velocity")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.suptitle("Fig. 9: output interval (C_theta = 10, Mbar = 0.5, no gravity)")
    fig.savefig(out / "fig09_time_step.png", dpi=110)
    plt.close(fig)
    coarse = runs["tau"]
    tc, thc = _arr(coarse, "t")[0], _arr(coarse, "theta")[0]
    diffs = []
    for label in ("tau/10", "tau/100"):
        f = runs[label]
        diffs.append(np.max(np.abs(np.interp(tc, _arr(f, "t")[0], _arr(f, "theta")[0]) - thc)))
    steps = [int(runs[k]["num_steps"].values[0]) for k in runs]
    rng = float(np.ptp(thc))
    return FigureResult(
        "9",
        "Output interval (Section 3.2)",
        ["fig09_time_step.png"],
        "Case II rotation, C_theta = 10, Mbar = 0.5, gravity off, 60 s; states saved every "
        "tau = t1, t1/10, t1/100 (t1 = 1.987 s). The integrator's steps are adaptive and "
        "independent of the output interval (MODEL.md section 8).",
        [
            Finding(
                '"increment size of time ... only affects the sampling rate, but not the '
                'results" (curves overlap)',
                f"max |theta(tau/10) - theta(tau)| = {diffs[0]:.2e} rad, tau/100: "
                f"{diffs[1]:.2e} rad (theta range {rng:.3g} rad; fine runs interpolated "
                f"linearly onto the coarse times); solver steps {steps}",
                _v(max(diffs) < 1e-2 * rng),
            ),
        ],
    )


# --------------------------------------------------------------------------------------
# Section 4.1: 1-DOF movement, Earth vs Moon
# --------------------------------------------------------------------------------------


def fig10(out: pathlib.Path, log) -> FigureResult:
    pbar = [5.0, 7.5, 10.0, 30.0, 45.0, 60.0]
    grav = ["moon"] * 3 + ["earth"] * 3
    f = _f(
        _run(
            {"drive": {"thrust_bar": 5.0, "duration": 60.0}, "solver": _OPEN_SOLVER},
            {"gravity": grav, "drive.thrust_bar": pbar},
            mode="zip",
            num_save=NUM_SAVE_OPEN,
            chunk=CHUNK_OPEN,
            log=log,
        )
    )
    x, v, t = _arr(f, "x"), _arr(f, "vx") / _V1, _arr(f, "t") / _T1
    plt = _mpl()
    fig, ax = plt.subplots(2, 2, figsize=(12, 8), layout="constrained")
    for i in range(6):
        col = 0 if i < 3 else 1
        ax[0, col].plot(t[i], x[i], label=f"Pbar = {pbar[i]:g}")
        ax[1, col].plot(t[i], v[i], ls=":", label=f"Pbar = {pbar[i]:g}")
    for col, g in enumerate(("Moon (1.62 m/s^2)", "Earth (9.81 m/s^2)")):
        ax[0, col].set(
            xlabel="tau_1 = t/t1 [-]",
            ylabel="xbar = x/L_B [-]",
            title=f"({'ab'[col]}) displacement, {g}",
        )
        ax[1, col].set(
            xlabel="tau_1 = t/t1 [-]", ylabel="xdot/v1 [-]", title=f"({'cd'[col]}) velocity, {g}"
        )
    for a in ax.flat:
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.suptitle("Fig. 10: penetration at constant thrust")
    fig.savefig(out / "fig10_penetration.png", dpi=110)
    plt.close(fig)
    xm, vm = x.max(1), v.max(1)
    ratio_x = xm[3:] / xm[:3]
    ratio_v = vm[3:] / vm[:3]
    # Linear in P: the Earth thrust for the Moon's depth at Pbar = 5.
    xf = x[:, -1]
    need = 5.0 * (xf[0] / 5.0) / (xf[3] / 30.0)
    return FigureResult(
        "10",
        "Penetration, Moon vs Earth (Section 4.1.1)",
        ["fig10_penetration.png"],
        "Open loop, Table 1, thrust only, 60 s; Pbar = 5, 7.5, 10 on the Moon and 30, 45, 60 "
        "on Earth (Pbar = P/(k1 L_B)). Skin friction k_f = mu rho g pi R L_B = 30.5 N/m on "
        "the Moon, 184.8 N/m on Earth (rho = 1500 kg/m^3, MODEL.md section 3).",
        [
            Finding(
                '"The higher driving force leads to a deeper and faster penetration"',
                f"max xbar = {_fmt(xm)}; max xdot/v1 = {_fmt(vm)} (Pbar = {_fmt(pbar, 'g')})",
                _v(
                    _increasing(xm[:3])
                    and _increasing(xm[3:])
                    and _increasing(vm[:3])
                    and _increasing(vm[3:])
                ),
            ),
            Finding(
                '"The maximum displacement under 1 g is reduced to roughly 1/6 compared to '
                'ones under 1/6 g at six times Pbar"',
                f"Earth/Moon max displacement at 6x Pbar: {_fmt(ratio_x, '.3g')} (not 1/6: "
                "the equilibrium P/(k1 + k_f) grows with P faster than k_f grows with g)",
                _v(bool(np.all(np.abs(ratio_x - 1 / 6) < 0.1))),
            ),
            Finding(
                '"The amplitude of velocity is faster than the ones under 1/6 g"',
                f"Earth/Moon peak velocity at 6x Pbar: {_fmt(ratio_v, '.3g')}",
                _v(bool(np.all(ratio_v > 1))),
            ),
            Finding(
                '"the Pbar required on the Earth to penetrate the same depth is roughly '
                'six times that on the Moon"',
                f"same final depth as Pbar = 5 on the Moon ({xf[0]:.3g} L_B) needs Pbar = "
                f"{need:.3g} on Earth "
                f"({need / 5:.2f}x): (k1 + k_f,Earth)/(k1 + k_f,Moon)",
                "partly" if 4 <= need / 5 < 5.5 else _v(5.5 <= need / 5 <= 6.5),
            ),
        ],
    )


def fig11(out: pathlib.Path, log) -> FigureResult:
    mbar = [0.1, 0.5, 1.0]
    f = _f(
        _run(
            {
                "gravity": 0.0,
                "drive": {"torque_bar": 0.5, "duration": 600.0},
                "solver": _OPEN_SOLVER,
            },
            {"drive.torque_bar": mbar},
            num_save=NUM_SAVE_OPEN,
            chunk=CHUNK_OPEN,
            log=log,
        )
    )
    th, om, t = _arr(f, "theta"), _arr(f, "omega"), _arr(f, "t") / _T1
    plt = _mpl()
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.5), layout="constrained")
    for i, m in enumerate(mbar):
        ax[0].plot(t[i], th[i], label=f"Mbar = {m:g}")
        ax[1].plot(t[i], om[i] * _T1, label=f"Mbar = {m:g}")
    ax[0].set(xlabel="tau_1 = t/t1 [-]", ylabel="theta [rad]", title="(a) angular displacement")
    ax[1].set(xlabel="tau_1 = t/t1 [-]", ylabel="thetadot * t1 [rad]", title="(b) angular velocity")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.suptitle("Fig. 11: deflection at constant torque (C_theta = 100, no gravity)")
    fig.savefig(out / "fig11_deflection.png", dpi=110)
    plt.close(fig)
    final, peak_w, end_w = th[:, -1], np.abs(om).max(1), np.abs(om[:, -1])
    settled = bool(np.all(end_w < 0.05 * peak_w)) and bool(np.all(th.max(1) <= final * 1.05))
    return FigureResult(
        "11",
        "Deflection at constant torque (Section 4.1.2)",
        ["fig11_deflection.png"],
        "Case II: torque only, Mbar = tau/G_r = 0.1, 0.5, 1 (G_r at theta = 0), gravity off, "
        "C_theta = 100, 600 s (time constant C_theta/G_r ~ 115 s).",
        [
            Finding(
                '"The higher Mbar leads to the larger deviation"',
                f"final theta = {_fmt(final)} rad",
                _v(_increasing(final)),
            ),
            Finding(
                '"The angular rotation reaches a limited value, and the angular velocity '
                'reduces gradually to zero"',
                f"|thetadot| at the end / peak = {_fmt(end_w / peak_w, '.2g')}; theta "
                f"overshoot max/final = {_fmt(th.max(1) / final, '.4g')}",
                _v(settled),
            ),
        ],
    )


def fig12(out: pathlib.Path, log) -> FigureResult:
    ratios = [0.01, 0.02, 0.05]
    p0, f0 = 10.0, 0.5  # N: constant P (F = ratio P) and constant F (P = F / ratio)
    thrust, lateral, grav, group = [], [], [], []
    for g in ("moon", "earth"):
        for kind in ("constant P", "constant F"):
            for r in ratios:
                thrust.append(p0 if kind == "constant P" else f0 / r)
                lateral.append(r * p0 if kind == "constant P" else f0)
                grav.append(g)
                group.append((g, kind))
    f = _f(
        _run(
            {"drive": {"thrust": p0, "duration": 60.0}, "solver": _OPEN_SOLVER},
            {"gravity": grav, "drive.thrust": thrust, "drive.lateral": lateral},
            mode="zip",
            num_save=NUM_SAVE_OPEN,
            chunk=CHUNK_OPEN,
            log=log,
        )
    )
    x, y, th, t = _arr(f, "x"), _arr(f, "y"), _arr(f, "theta"), _arr(f, "t") / _T1
    plt = _mpl()
    fig, ax = plt.subplots(2, 2, figsize=(13, 8), layout="constrained")
    panels = [
        ("moon", "constant P"),
        ("moon", "constant F"),
        ("earth", "constant P"),
        ("earth", "constant F"),
    ]
    for a, key in zip(ax.flat, panels, strict=True):
        for i in [i for i, gk in enumerate(group) if gk == key]:
            r = lateral[i] / thrust[i]
            line = a.plot(t[i], x[i], label=f"xbar, F/P = {r:g}")[0]
            a.plot(t[i], y[i], ls="--", color=line.get_color(), label=f"ybar, F/P = {r:g}")
        a.set(
            xlabel="tau_1 = t/t1 [-]",
            ylabel="xbar, ybar = (x, y)/L_B [-]",
            title=f"{key[0].capitalize()}, {key[1]} ({'P = 10' if 'P' in key[1] else 'F = 0.5'} N)",
        )
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.suptitle("Fig. 12: open-loop directional motion, F/P = 0.01, 0.02, 0.05 (M = F l_F)")
    fig.savefig(out / "fig12_directional.png", dpi=110)
    plt.close(fig)
    res = []
    steer_ok = True
    for key in panels:
        idx = [i for i, gk in enumerate(group) if gk == key]
        angle = np.abs(th[idx, -1])
        ratio = np.abs(y[idx, -1]) / np.maximum(np.abs(x[idx, -1]), 1e-12)
        steer_ok &= _increasing(ratio)
        res.append(
            f"{key[0]}, {key[1]}: final |theta| = {_fmt(angle, '.3g')} rad, "
            f"|y|/x = {_fmt(ratio, '.3g')}"
        )
    same = [
        i
        for i in range(len(group))
        if abs(lateral[i] / thrust[i] - 0.05) < 1e-12 and group[i][1] == "constant P"
    ]
    im, ie = same
    amp = np.hypot(x[im, -1], y[im, -1]) / np.hypot(x[ie, -1], y[ie, -1])
    amp_th = abs(th[im, -1]) / abs(th[ie, -1])
    return FigureResult(
        "12",
        "Open-loop directional motion (Section 4.1.3)",
        ["fig12_directional.png"],
        "Open loop, Table 1, 60 s. Constant P = 10 N with F = 0.1, 0.2, 0.5 N, and constant "
        "F = 0.5 N with P = 50, 25, 10 N (F/P = 0.01, 0.02, 0.05; the F/P = 0.05 case is the "
        "same P and F in both groups and on both bodies); the lateral force acts at l_F, so "
        "M_act = F l_F. (The paper does not give its P; 10 N keeps theta moderate.)",
        [
            Finding(
                '"The high value of F/P means there is a high potential to deflect and a '
                'low potential to penetrate" (read: the deflection |y|/x grows with F/P)',
                "; ".join(res) + " (F/P = 0.01, 0.02, 0.05; with constant F the torque "
                "F l_F, hence theta, is the same for all three)",
                _v(steer_ok),
            ),
            Finding(
                '"the same value of F/P can drive the robot easier under lunar gravity"; '
                '"the amplitude of the movement can be magnified by approximately six '
                'times from the Earth to the Moon"',
                f"at P = 10 N, F = 0.5 N: Moon/Earth displacement |r| = {amp:.3g}x, "
                f"inclination {amp_th:.3g}x (friction acts on the axial motion only, so "
                "the rotation barely depends on g)",
                "partly" if amp > 1 and not 4.5 < amp < 7.5 else _v(amp > 1),
            ),
        ],
    )


# --------------------------------------------------------------------------------------
# Section 4.2-4.4: PD tracking
# --------------------------------------------------------------------------------------


def _track(base, axes, log, *, mode="grid", chunk=CHUNK_TRACK):
    return _f(_run(base, axes, mode=mode, num_save=NUM_SAVE_TRACK, chunk=chunk, log=log))


def _rc_panels(ax_rc, ax_fp, f, labels):
    for i, lab in enumerate(labels):
        x = _arr(f, "x")[i]
        ax_rc.plot(_arr(f, "Rc_over_R")[i], x, label=lab)
        if ax_fp is not None:
            line = ax_fp.plot(_arr(f, "F_over_P")[i], x, label=f"F/P, {lab}")[0]
            ax_fp.plot(
                _arr(f, "FM_over_P")[i], x, ls=":", color=line.get_color(), label=f"F_M/P, {lab}"
            )
    ax_rc.set(xlabel="borehole ratio Rc/R [-]", ylabel="depth x [m]")
    ax_rc.invert_yaxis()
    if ax_fp is not None:
        ax_fp.set(xlabel="force ratio F/P, F_M/P = M/(l_F P) [-]", ylabel="depth x [m]")
        ax_fp.invert_yaxis()


def _borehole(ax, f, i, title, vmax=None):
    """Trajectory coloured by Rc/R (the paper's borehole colour maps)."""
    rc = _arr(f, "Rc_over_R")[i]
    sc = ax.scatter(
        _arr(f, "y")[i],
        _arr(f, "x")[i],
        c=rc,
        s=6,
        cmap="viridis",
        vmin=1.0,
        vmax=vmax or max(float(np.nanmax(rc)), 1.001),
    )
    ax.plot(_arr(f, "y_ref")[i], _arr(f, "x_ref")[i], "k--", lw=0.8)
    ax.invert_yaxis()
    ax.set(xlabel="horizontal y [m]", ylabel="depth x [m]", title=title)
    return sc


def fig14_15(out: pathlib.Path, log) -> FigureResult:
    f = _track({}, {"plan.radius": [100.0]}, log)
    t, x, y = _arr(f, "t")[0], _arr(f, "x")[0], _arr(f, "y")[0]
    xr, yr = _arr(f, "x_ref")[0], _arr(f, "y_ref")[0]
    vxr, vyr = np.gradient(xr, t), np.gradient(yr, t)
    vx, vy = _arr(f, "vx")[0], _arr(f, "vy")[0]
    plt = _mpl()
    fig, ax = plt.subplots(2, 2, figsize=(12, 8), layout="constrained")
    for a, sim, des, lab in (
        (ax[0, 0], x, xr, "x [m]"),
        (ax[0, 1], y, yr, "y [m]"),
        (ax[1, 0], vx * 1e3, vxr * 1e3, "xdot [mm/s]"),
        (ax[1, 1], vy * 1e3, vyr * 1e3, "ydot [mm/s]"),
    ):
        a.plot(t, sim, label="Sim")
        a.plot(t, des, "k--", label="Designed")
        a.set(xlabel="time t [s]", ylabel=lab)
        a.grid(alpha=0.3)
        a.legend()
    fig.suptitle("Fig. 14: Table 2 PD tracking (R_s = 100 m, 3 deg, 2 mm/s, Moon)")
    fig.savefig(out / "fig14_tracking.png", dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(1, 2, figsize=(11, 5), layout="constrained")
    sc = _borehole(ax[0], f, 0, "(a) trajectory coloured by Rc/R")
    fig.colorbar(sc, ax=ax[0], label="Rc/R [-]")
    _rc_panels(ax[1], None, f, ["R_s = 100 m"])
    ax[1].set_title("(b) borehole ratio along depth")
    for a in ax:
        a.grid(alpha=0.3)
    fig.suptitle("Fig. 15: borehole development")
    fig.savefig(out / "fig15_borehole.png", dpi=110)
    plt.close(fig)
    rc = _arr(f, "Rc_over_R")[0]
    s = _arr(f, "s_ref")[0]
    arc = (s > 2.0) & (s < 2.0 + 100 * math.radians(3))
    tangent_end = rc[-1]
    ey = np.max(np.abs(y - yr))
    ex = np.max(np.abs(x - xr))
    dv_all = np.hypot(vx - vxr, vy - vyr)
    dv = float(np.sqrt(np.mean(dv_all**2)))
    dv_mid = float(np.max(dv_all[(t > 0.05 * t[-1]) & (t < 0.95 * t[-1])]))
    p_end = float(_arr(f, "P")[0, -1])
    return FigureResult(
        "14-15",
        "Trajectory tracking via PD control (Section 4.2)",
        ["fig14_tracking.png", "fig15_borehole.png"],
        "Table 2 (constant k1 = 10, k2 = 5 N/m, Moon), dogleg plan: kick-off 2 m, "
        "R_s = 100 m, theta_R = 3 deg, total depth 10 m, V_s = 2 mm/s (5,003 s).",
        [
            Finding(
                '"the prediction follows well with the specified trajectory in both '
                'displacements and velocities"',
                f"max |x - x_ref| = {ex:.3g} m (an axial lag P/k_P1: the incremental soil "
                f"reaction reaches P = {p_end:.0f} N at 10 m, so the axial error is "
                f"{p_end / 1e3:.2f} m with k_P1 = 1e3), max |y - y_ref| = {ey:.3g} m; velocity "
                f"error RMS {dv * 1e3:.3g} mm/s, max {dv_mid * 1e3:.3g} mm/s away from the "
                "start and end (where the plan starts and stops at V_s = 2 mm/s)",
                "partly" if ex > 0.05 else "reproduced",
            ),
            Finding(
                '"R_c increases from segment 1 to segment 2. Near the end of segment 2, '
                'the R_c decreases to R again"',
                f"max Rc/R on the arc {np.nanmax(rc[arc]):.4g}, Rc/R at the end {tangent_end:.5f}",
                _v(np.nanmax(rc[arc]) > 1.001 and tangent_end < 1.001),
            ),
        ],
    )


def fig16_17(out: pathlib.Path, log) -> FigureResult:
    radii = [30.0, 100.0, 300.0]
    f = _track({}, {"plan.radius": radii}, log)
    labels = [f"R_s = {r:g} m" for r in radii]
    plt = _mpl()
    fig, ax = plt.subplots(1, 3, figsize=(13, 5), layout="constrained")
    for i, a in enumerate(ax):
        a.plot(_arr(f, "y_ref")[i], _arr(f, "x_ref")[i], "k")
        a.invert_yaxis()
        a.set(
            xlabel="horizontal y [m]",
            ylabel="depth x [m]",
            title=f"({'abc'[i]}) {labels[i]}, DLS = {1718.87 / radii[i]:.3g} deg/30 m",
        )
        a.grid(alpha=0.3)
    fig.suptitle("Fig. 16: the three designed traces (theta_R = 3 deg)")
    fig.savefig(out / "fig16_traces.png", dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(2, 3, figsize=(16, 9), layout="constrained")
    for i, lab in enumerate(labels):
        ax[0, 0].plot(_arr(f, "y")[i], _arr(f, "x")[i], label=lab)
        ax[0, 1].plot(np.rad2deg(_arr(f, "theta")[i]), _arr(f, "x")[i], label=lab)
    ax[0, 0].set(xlabel="ybar = y/L_B [-]", ylabel="xbar = x/L_B [-]", title="(a) displacement")
    ax[0, 1].set(
        xlabel="inclination theta [deg]", ylabel="xbar = x/L_B [-]", title="(a) angular rotation"
    )
    for a in ax[0, :2]:
        a.invert_yaxis()
    _rc_panels(ax[1, 1], ax[1, 0], f, labels)
    ax[1, 0].set_title("(b) force ratio")
    ax[1, 1].set_title("(c) borehole ratio")
    vmax = float(np.nanmax(_arr(f, "Rc_over_R")))
    _borehole(ax[0, 2], f, 0, f"(d) {labels[0]}", vmax=vmax)
    sc = _borehole(ax[1, 2], f, 2, f"(d) {labels[2]}", vmax=vmax)
    fig.colorbar(sc, ax=ax[1, 2], label="Rc/R [-]")
    for a in ax.flat:
        a.grid(alpha=0.3)
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=7)
    fig.suptitle("Fig. 17: different DLS (R_s = 30, 100, 300 m)")
    fig.savefig(out / "fig17_dls.png", dpi=110)
    plt.close(fig)
    fp = _arr(f, "max_F_over_P")
    fm = _arr(f, "max_FM_over_P")
    rc = _arr(f, "max_Rc_over_R")
    y10 = np.array([_at_depth(f, i, "y", 10.0) for i in range(3)])
    return FigureResult(
        "16-17",
        "Effect of the curvature of the planned trajectory (Section 4.3.1)",
        ["fig16_traces.png", "fig17_dls.png"],
        "Table 2, R_s = 30, 100, 300 m (DLS 57.3, 17.2, 5.7 deg/30 m), theta_R = 3 deg. The "
        "R_s = 300 m arc alone is 15.7 m deep, so that plan ends at 17.7 m depth (8,854 s); "
        "members are aligned on progress and, below, on planned depth.",
        [
            Finding(
                '"the higher curvature of trajectory produces ... higher value of F/P"',
                f"max |F/P| = {_fmt(fp, '.4g')}, max |F_M/P| = {_fmt(fm, '.4g')} for "
                "R_s = 30, 100, 300 m",
                _v(_decreasing(fp)),
            ),
            Finding(
                '"the higher curvature of trajectory produces a larger horizontal movement"',
                f"y where the plan reaches 10 m depth: {_fmt(y10, '.4g')} m",
                _v(_decreasing(y10)),
            ),
            Finding(
                '"For the small curvature case, the shape of the wellbore becomes '
                'slender" (smaller Rc/R)',
                f"max Rc/R = {_fmt(rc, '.5g')}",
                _v(_decreasing(rc)),
            ),
        ],
    )


def fig18(out: pathlib.Path, log) -> FigureResult:
    ab = [0.25, 1.0, 4.0]
    arm = [1.0 / (1.0 + r) for r in ab]  # l_F = b = L_B / (1 + a/b)
    f = _track(
        {"control": {"actuation": "lateral"}},
        {"robot.a_over_b": ab, "robot.lateral_arm": arm},
        log,
        mode="zip",
    )
    labels = [f"a/b = {r:g} (l_F = b = {b:.2g} m)" for r, b in zip(ab, arm, strict=True)]
    plt = _mpl()
    fig, ax = plt.subplots(1, 2, figsize=(12, 5.5), layout="constrained")
    _rc_panels(ax[1], ax[0], f, labels)
    ax[0].set_title("(a) force ratio (lateral actuation: F_M = F)")
    ax[1].set_title("(b) borehole ratio")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.suptitle("Fig. 18: rotation centre a/b, l_F = b, control.actuation = 'lateral'")
    fig.savefig(out / "fig18_rotation_centre.png", dpi=110)
    plt.close(fig)
    rc = _arr(f, "max_Rc_over_R")
    fp = _arr(f, "max_F_over_P")
    return FigureResult(
        "18",
        "Effect of the rotation centre (Section 4.3.2)",
        ["fig18_rotation_centre.png"],
        "Table 2 plan and gains, a/b = 0.25, 1, 4 with l_F = b (0.8, 0.5, 0.2 m) and "
        'control.actuation = "lateral" (one lateral pad force F acting across the axis and '
        "as the torque F l_F): only then does l_F enter the motion. With Eq. 24's independent "
        "forces a/b = 0.25 and 4 give the same J_0 and the same run.",
        [
            Finding(
                '"a/b = 1 has the optimal bore hole diameter ... The maximum R_c/R is '
                'produced at a/b = 4"',
                f"max Rc/R = {_fmt(rc, '.5g')} for a/b = 0.25, 1, 4; max |F/P| = {_fmt(fp, '.3g')}",
                _v(bool(rc[1] < rc[0] < rc[2])),
            ),
        ],
    )


def fig19(out: pathlib.Path, log) -> FigureResult:
    speeds = [0.001, 0.005, 0.01, 0.02]
    f = _track({}, {"plan.speed": speeds}, log)
    labels = [f"V_s = {v * 1e3:g} mm/s" for v in speeds]
    plt = _mpl()
    fig, ax = plt.subplots(1, 3, figsize=(16, 5.5), layout="constrained")
    _rc_panels(ax[1], ax[0], f, labels)
    ax[0].set_title("(a) force ratio")
    ax[1].set_title("(a) borehole ratio")
    vmax = float(np.nanmax(_arr(f, "Rc_over_R")))
    sc = _borehole(ax[2], f, 0, "(b) borehole, V_s = 1 mm/s", vmax=vmax)
    fig.colorbar(sc, ax=ax[2], label="Rc/R [-]")
    for a in ax:
        a.grid(alpha=0.3)
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=7)
    fig.suptitle("Fig. 19: cruising speed")
    fig.savefig(out / "fig19_speed.png", dpi=110)
    plt.close(fig)
    rc = _arr(f, "max_Rc_over_R")
    fp = _arr(f, "max_F_over_P")
    fm = _arr(f, "max_FM_over_P")
    s_ref = _arr(f, "s_ref")
    on_arc = (s_ref > 2.0) & (s_ref < 2.0 + 100 * math.radians(3))
    fp_arc = [float(np.mean(np.abs(_arr(f, "F_over_P")[i][on_arc[i]]))) for i in range(4)]
    # Transition regions: around the kick-off (planned depth 1.5-3 m) and the arc's end.
    x_ref = _arr(f, "x_ref")
    arc_end = 2.0 + 100 * math.sin(math.radians(3))
    r = _arr(f, "Rc_over_R")
    t12 = [np.nanmax(np.where((x_ref[i] > 1.5) & (x_ref[i] < 3.0), r[i], np.nan)) for i in range(4)]
    t23 = [
        np.nanmax(np.where((x_ref[i] > arc_end - 0.5) & (x_ref[i] < arc_end + 1.0), r[i], np.nan))
        for i in range(4)
    ]
    return FigureResult(
        "19",
        "Effect of the cruising speed (Section 4.3.3)",
        ["fig19_speed.png"],
        "Table 2, V_s = 1, 5, 10, 20 mm/s (runs of 10,006 to 500 s, aligned on progress and "
        "planned depth).",
        [
            Finding(
                '"The maximum R_c/R is decreased with the higher value of velocity"',
                f"max Rc/R = {_fmt(rc, '.7g')}: falls, but by only {rc[0] - rc[-1]:.1e} over a "
                "20x change of speed (the tracked attitude, hence the borehole, barely depends "
                "on V_s in this model)",
                _v(_decreasing(rc)),
            ),
            Finding(
                '"the value of F/P is increased with the rise in velocity"',
                f"mean |F/P| on the arc = {_fmt(fp_arc, '.5g')}; max |F/P| = "
                f"{_fmt(fp, '.5g')} (a spike at the arc's end, sampled at {NUM_SAVE_TRACK} "
                f"states); max |F_M/P| = {_fmt(fm, '.4g')}. A rise of ~2 %",
                _v(_increasing(fp_arc) and _increasing(fp)),
            ),
            Finding(
                '"In the transition region between segments 1 and 2, the value of R_c/R is '
                "lower under the velocity of 1 mm/s. In contrast, ... smaller with the "
                "faster locomotive velocity during the transition region between segments 2 "
                'and 3"',
                f"max Rc/R at planned depth 1.5-3 m: {_fmt(t12, '.7g')}; around the arc's "
                f"end: {_fmt(t23, '.7g')}",
                _v(bool(np.argmin(t12) == 0) and bool(np.argmin(t23) == 3)),
            ),
        ],
    )


def fig20(out: pathlib.Path, log) -> FigureResult:
    uni = _track({"soil": {"k2_over_k1": 0.5}}, {"soil.k1": [1.0, 50.0, 100.0]}, log)
    lay = _f(
        _run(
            {"soil": {"model": "layered", "interfaces": [2.0, 7.3], "k2_over_k1": 0.5}},
            {"soil.k1": [[1.0, 100.0, 1.0]]},
            num_save=NUM_SAVE_TRACK,
            chunk=1,
            log=log,
        )
    )
    labels = ["uniform k1 = 1 N/m", "uniform k1 = 50 N/m", "uniform k1 = 100 N/m"]
    plt = _mpl()
    fig, ax = plt.subplots(1, 3, figsize=(16, 5.5), layout="constrained")
    _rc_panels(ax[0], None, uni, labels)
    ax[0].plot(
        _arr(lay, "Rc_over_R")[0], _arr(lay, "x")[0], "k", lw=2, label="layered k1 = 1:100:1"
    )
    for d in (2.0, 7.3):
        ax[0].axhline(d, color="gray", lw=0.8, ls=":")
    ax[0].set_title("(a) borehole ratio (k2/k1 = 0.5)")
    ax[0].legend(fontsize=7)
    vmax = max(float(np.nanmax(_arr(uni, "Rc_over_R"))), float(np.nanmax(_arr(lay, "Rc_over_R"))))
    _borehole(ax[1], uni, 2, "(b) uniform k1 = 100 N/m", vmax=vmax)
    sc = _borehole(ax[2], lay, 0, "(b) layered 1:100:1", vmax=vmax)
    fig.colorbar(sc, ax=ax[2], label="Rc/R [-]")
    for a in ax:
        a.grid(alpha=0.3)
    fig.suptitle("Fig. 20: layered vs uniform formations")
    fig.savefig(out / "fig20_layered.png", dpi=110)
    plt.close(fig)
    rc_u = _arr(uni, "max_Rc_over_R")
    rc_l = float(lay["max_Rc_over_R"].values[0])

    def theta_err(f, i, lo=2.0, hi=7.3):
        xr = _arr(f, "x_ref")[i]
        e = np.abs(_arr(f, "theta")[i] - _arr(f, "theta_ref")[i])
        sel = (xr >= lo) & (xr < hi)
        return float(np.rad2deg(np.mean(e[sel])))

    te_u = [theta_err(uni, i) for i in range(3)]
    te_l = theta_err(lay, 0)

    def rc_hard(f, i):
        xr = _arr(f, "x_ref")[i]
        return float(np.nanmax(_arr(f, "Rc_over_R")[i][(xr >= 2.0) & (xr < 7.3)]))

    rh_u = [rc_hard(uni, i) for i in range(3)]
    rh_l = rc_hard(lay, 0)
    return FigureResult(
        "20",
        "Layered formation vs uniform ones (Section 4.4.1)",
        ["fig20_layered.png"],
        "Table 2 plan and gains; uniform k1 = 1, 50, 100 N/m and layered k1 = 1:100:1 "
        "(interfaces 2 m and 7.3 m, Eq. 25), k2/k1 = 0.5 throughout; incremental soil memory.",
        [
            Finding(
                "\"The locomotion in 'harder' regolith could lead to a more elongated "
                'borehole shape" (read: a larger Rc/R in stiffer uniform soil)',
                f"max Rc/R = {_fmt(rc_u, '.5g')} for uniform k1 = 1, 50, 100 N/m",
                _v(_increasing(rc_u)),
            ),
            Finding(
                "\"the segment with a 'hard' formation actually helps the robot to maintain "
                'a good steering stability and adjustment of its attitude angle" (read: '
                "the layered run steers better in its hard layer than uniform soils do)",
                f"mean |theta - theta_ref| over planned depths 2-7.3 m: layered {te_l:.3g} "
                f"deg; uniform k1 = 1, 50, 100: {_fmt(te_u, '.3g')} deg. Max Rc/R there: "
                f"layered {rh_l:.5g}; uniform {_fmt(rh_u, '.5g')} (overall max layered "
                f"{rc_l:.5g}). In the hard layer the layered run steers about as the "
                "uniform 100 N/m soil does (similar attitude error, somewhat lower Rc/R), "
                "and clearly worse than the soft soils: stiffness hinders steering here",
                _v(te_l < min(te_u)),
            ),
        ],
    )


def fig21(out: pathlib.Path, log) -> FigureResult:
    slopes = [1.0, 1.5, 2.0]
    f = _track(
        {"soil": {"model": "linear", "k2_over_k1": 0.5}}, {"soil.slope_axial": slopes}, log, chunk=3
    )
    labels = [f"delta_a = {s:g} N/m^2" for s in slopes]
    plt = _mpl()
    fig, ax = plt.subplots(1, 3, figsize=(16, 5.5), layout="constrained")
    for i, lab in enumerate(labels):
        ax[0].plot(np.rad2deg(_arr(f, "theta")[i]), _arr(f, "x")[i], label=lab)
    ax[0].plot(
        np.rad2deg(_arr(f, "theta_ref")[0]), _arr(f, "x_ref")[0], "k--", lw=1, label="planned"
    )
    ax[0].invert_yaxis()
    ax[0].set(xlabel="inclination theta [deg]", ylabel="depth x [m]", title="angular deflection")
    _rc_panels(ax[2], ax[1], f, labels)
    ax[1].set_title("force ratio")
    ax[2].set_title("borehole ratio")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.suptitle("Fig. 21: linear formations, k2/k1 = delta_l/delta_a = 0.5")
    fig.savefig(out / "fig21_linear.png", dpi=110)
    plt.close(fig)
    th = np.rad2deg(_arr(f, "theta"))
    thr = np.rad2deg(_arr(f, "theta_ref"))
    peak = th.max(1)
    x_ref = _arr(f, "x_ref")
    arc = (x_ref > 2.0) & (x_ref < 2.0 + 100 * math.sin(math.radians(3)))
    lag = [float(np.mean(np.abs(th[i] - thr[i])[arc[i]])) for i in range(3)]
    return FigureResult(
        "21",
        "Linear formations (Section 4.4.2)",
        ["fig21_linear.png"],
        "Table 2 plan and gains; k1 = delta_a x with delta_a = 1, 1.5, 2 N/m^2 and k2/k1 = 0.5.",
        [
            Finding(
                '"steering in media of the higher stiffness, it can achieve the higher '
                'angular deflection"',
                f"peak theta = {_fmt(peak, '.6g')} deg (theta_R = 3 deg); mean "
                f"|theta - theta_ref| on the arc = {_fmt(lag, '.3g')} deg",
                _v(_increasing(peak)),
            ),
            Finding(
                '"steering in regolith with a higher stiffness makes it easier to adjust '
                'the attitude angle" (read: smaller attitude error)',
                f"mean attitude error on the arc = {_fmt(lag, '.3g')} deg",
                _v(_decreasing(lag)),
            ),
        ],
    )


def fig22(out: pathlib.Path, log) -> FigureResult:
    ratios = [0.5, 1.0, 2.0]
    f = _track(
        {"soil": {"model": "linear", "slope_axial": 1.0}}, {"soil.k2_over_k1": ratios}, log, chunk=3
    )
    labels = [f"k2/k1 = {r:g}" for r in ratios]
    plt = _mpl()
    fig, ax = plt.subplots(1, 2, figsize=(12, 5.5), layout="constrained")
    _rc_panels(ax[1], ax[0], f, labels)
    ax[0].set_title("(a) force ratio")
    ax[1].set_title("(b) borehole ratio")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.suptitle("Fig. 22: stiffness ratio k2/k1 (linear soil, delta_a = 1 N/m^2)")
    fig.savefig(out / "fig22_stiffness_ratio.png", dpi=110)
    plt.close(fig)
    rc = _arr(f, "max_Rc_over_R")
    mean_rc = _arr(f, "mean_Rc_over_R")
    fp = _arr(f, "max_F_over_P")
    return FigureResult(
        "22",
        "Stiffness ratio k2/k1 (Section 4.4.2)",
        ["fig22_stiffness_ratio.png"],
        "Table 2 plan and gains; linear soil delta_a = 1 N/m^2, k2/k1 = delta_l/delta_a = "
        "0.5, 1, 2.",
        [
            Finding(
                '"the higher stiffness ratios of k2/k1 leads to a slenderer wellbore '
                'geometry" (smaller Rc/R)',
                f"max Rc/R = {_fmt(rc, '.6g')} (a change of {rc[0] - rc[-1]:.1e}: small), mean "
                f"Rc/R = {_fmt(mean_rc, '.6g')}; "
                f"max |F/P| = {_fmt(fp, '.3g')}",
                _v(_decreasing(rc)),
            ),
        ],
    )


FIGURES: dict[str, Callable] = {
    "8": fig08,
    "9": fig09,
    "10": fig10,
    "11": fig11,
    "12": fig12,
    "14-15": fig14_15,
    "16-17": fig16_17,
    "18": fig18,
    "19": fig19,
    "20": fig20,
    "21": fig21,
    "22": fig22,
}


class _Log:
    """Progress: one line per figure and per sweep chunk, on stderr."""

    def __init__(self, quiet: bool = False, stream=None):
        self.quiet = quiet
        self.stream = stream or sys.stderr

    def message(self, text: str) -> None:
        if not self.quiet:
            self.stream.write(f"    {text}\n")
            self.stream.flush()

    def __call__(self, done_chunks, chunks, done, members, elapsed):
        if not self.quiet and done_chunks == chunks:
            self.message(f"{members} member(s) in {chunks} chunk(s), {elapsed:.2f} s")


def render_markdown(results: list[FigureResult], total_s: float) -> str:
    from . import __version__

    lines = [
        "# The paper's figures, regenerated by mole_jax",
        "",
        f"mole_jax {__version__}; `mole-jax figures` ran in {total_s:.0f} s. Each figure's "
        "members ran as one batched sweep (`mole_jax.sweep`). Verdicts compare the model "
        "(MODEL.md: incremental soil memory, `paper` projection, independent actuation unless "
        "stated) with the claims of the paper's Sections 3-4; a claim the model does not "
        "reproduce is a finding about the model or the paper, stated plainly.",
        "",
        "| figure | claim | verdict |",
        "|---|---|---|",
    ]
    for r in results:
        for fd in r.findings:
            short = fd.claim if len(fd.claim) < 90 else fd.claim[:87] + "..."
            lines.append(f"| {r.number} | {short} | {fd.verdict} |")
    lines.append("")
    for r in results:
        lines += [
            f"## Fig. {r.number}: {r.title}",
            "",
            f"Files: {', '.join(r.files)}",
            "",
            f"Setup: {r.setup}",
            "",
        ]
        for fd in r.findings:
            lines += [
                f"- **Paper:** {fd.claim}",
                f"  **Model:** {fd.result}",
                f"  **Verdict: {fd.verdict}.**",
                "",
            ]
    return "\n".join(lines) + "\n"


def write_figures(out: pathlib.Path, *, only: list[str] | None = None, quiet: bool = False):
    """Run the figures (all, or those in ``only``) into ``out``; write ``figures.md``.
    Returns the `FigureResult` list."""
    log = _Log(quiet)
    start = time.perf_counter()
    results = []
    names = only or list(FIGURES)
    for k, name in enumerate(names, start=1):
        t0 = time.perf_counter()
        if not quiet:
            sys.stderr.write(f"[{k}/{len(names)}] Fig. {name} ...\n")
            sys.stderr.flush()
        results.append(FIGURES[name](out, log))
        log.message(f"Fig. {name} done in {time.perf_counter() - t0:.1f} s")
    total = time.perf_counter() - start
    (out / "figures.md").write_text(render_markdown(results, total))
    (out / "figures.json").write_text(
        json.dumps([dataclasses.asdict(r) for r in results], indent=1) + "\n"
    )
    return results
