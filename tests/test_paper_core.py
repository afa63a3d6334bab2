"""The paper's qualitative results that follow from the core model (Figs. 8-11, 14)."""

import jax
import numpy as np
import pytest

import mole_jax as mj

#: Compiles or runs long: left out of the quick tier (tests/conftest.py).
pytestmark = pytest.mark.slow

N_SAVE = 201


def run(raw, n=N_SAVE, **solver):
    cfg = mj.load_run(raw)
    ts = np.linspace(0.0, cfg.duration, n)
    config = mj.SolverConfig(**solver) if solver else cfg.solver
    sol = mj.simulate(cfg.model, ts, config)
    return cfg, sol, {k: np.asarray(v) for k, v in mj.outputs(cfg.model, sol).items()}


def test_fig8_damping_penetration():
    """More axial damping: smaller peak displacement and velocity under constant thrust."""
    peaks = []
    for cx in (0.1, 1.0, 10.0):
        # C_x = 0.1 leaves ~60 lightly damped periods: give the solver the steps it needs.
        raw = {"drive": {"thrust_bar": 5.0, "duration": 60.0}, "damping": {"cx": cx},
               "solver": {"max_steps": 50_000}}  # fmt: skip
        _, _, o = run(raw)
        peaks.append((o["x"].max(), o["vx"].max()))
    x_peak, v_peak = np.array(peaks).T
    assert np.all(np.diff(x_peak) < 0) and np.all(np.diff(v_peak) < 0), peaks
    # Settling value is damping-independent: P/(k1 + k_f) (the curves meet at the end).
    assert x_peak[-1] == pytest.approx(50.0 / (10.0 + 30.536), rel=2e-2)


def test_fig8_damping_rotation():
    """More rotational damping: lower angle (at any time before settling) and velocity."""
    curves = []
    for ct in (1.0, 10.0, 100.0):
        _, _, o = run({"drive": {"torque_bar": 0.5, "duration": 60.0}, "damping": {"ctheta": ct}})
        curves.append((o["theta"], o["omega"]))
    for (th_lo, om_lo), (th_hi, om_hi) in zip(curves, curves[1:], strict=False):
        assert np.all(th_hi[1:] < th_lo[1:])
        assert om_hi.max() < om_lo.max()


def test_fig9_output_interval_does_not_change_result():
    """Saving every tau, tau/10 or tau/100 (tau = t1) gives the same trajectory: the
    solver's steps are adaptive and independent of the output times."""
    raw = {"drive": {"torque_bar": 0.5, "duration": 40.0}, "damping": {"ctheta": 10.0}}
    cfg = mj.load_run(raw)
    t1 = float(mj.scales(cfg.model).t1)
    end = 20 * t1
    coarse = np.linspace(0.0, end, 21)
    results = []
    for per_tau in (1, 10, 100):  # save interval tau, tau/10, tau/100
        ts = np.linspace(0.0, end, 20 * per_tau + 1)
        sol = mj.simulate(cfg.model, ts, cfg.solver)
        idx = np.searchsorted(ts, coarse)
        assert np.allclose(ts[idx], coarse)
        results.append((np.asarray(sol.ys)[idx], int(sol.num_steps)))
    for ys, steps in results[1:]:
        assert steps == results[0][1]
        assert np.max(np.abs(ys - results[0][0])) < 1e-12


def test_fig10_earth_needs_several_times_the_thrust():
    """The settled depth is P/(k1 + k_f) with k_f proportional to g: on Earth the same
    Pbar penetrates far less, and reaching the Moon's depth takes ~4.8x the thrust (the
    paper says "roughly six times")."""
    depth = {}
    for g in ("moon", "earth"):
        for pbar in (5.0, 7.5, 10.0, 30.0):
            _, _, o = run({"gravity": g, "drive": {"thrust_bar": pbar, "duration": 60.0}})
            depth[g, pbar] = o["x"][-1]
    for g in ("moon", "earth"):  # more thrust, deeper
        assert depth[g, 5.0] < depth[g, 7.5] < depth[g, 10.0]
    ratio = depth["moon", 5.0] / depth["earth", 5.0]  # the model is linear in P
    assert 4.0 < ratio < 6.0, ratio
    kf_moon = 0.1 * 1500 * 1.62 * np.pi * 0.04
    kf_earth = 0.1 * 1500 * 9.80665 * np.pi * 0.04
    assert ratio == pytest.approx((10 + kf_earth) / (10 + kf_moon), rel=1e-4)
    assert depth["earth", 30.0] > depth["moon", 5.0]  # 6x Pbar overshoots the Moon's depth


def test_fig11_torque_limited_rotation():
    """Larger torque, larger limited rotation; the angular velocity decays to zero."""
    finals = []
    for mbar in (0.1, 0.5, 1.0):
        _, _, o = run({"drive": {"torque_bar": mbar, "duration": 3000.0}})
        finals.append(o["theta"][-1])
        assert abs(o["omega"][-1]) < 1e-6 * np.abs(o["omega"]).max()
        assert o["theta"][-1] == pytest.approx(o["theta"][-20], rel=1e-6)  # limited
    assert finals[0] < finals[1] < finals[2]


@pytest.fixture(scope="module")
def table2():
    return run(None, n=1001)


def test_fig14_table2_follows_the_plan(table2):
    """The Table 2 PD run follows the planned path: within 0.4 mm of it and 0.001 deg of
    its inclination. It lags the planned *point*, though: the incremental soil reaction
    grows as (k1 + k_f) x and a P controller needs an error P/K_P1 to push against it, so
    the robot trails by up to 0.39 m (RMS 0.22 m) at the end of the 10 m plan."""
    cfg, sol, o = table2
    plan = cfg.model.driver.plan
    deviation = np.asarray(jax.vmap(lambda x, y: plan.nearest(x, y)[1])(sol.ys[:, 0], sol.ys[:, 1]))
    assert deviation.max() < 4e-4
    assert np.rad2deg(np.abs(o["e_theta"]).max()) < 1e-3
    assert np.abs(o["e_lateral"]).max() < 1e-5
    lag = o["s_ref"] - o["s_nearest"]
    np.testing.assert_allclose(lag[-1], o["P"][-1] / 1e3, rtol=1e-3)  # e_axial = P/K_P1
    assert 0.3 < o["tracking_error"].max() < 0.45
    assert o["theta"][-1] == pytest.approx(np.deg2rad(3.0), abs=1e-5)
    assert 1.0 < o["Rc_over_R"].max() < 1.1  # reaming during the arc, back to ~1 after
    assert o["Rc_over_R"][-1] < 1.001
