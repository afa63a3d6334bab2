"""Analytic solutions: settling values, a matrix-exponential solution, convergence
under tightening tolerances, the order of the default solver, and work-energy balance."""

import diffrax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
import scipy.linalg
import scipy.optimize

import mole_jax as mj

#: Compiles or runs long: left out of the quick tier (tests/conftest.py).
pytestmark = pytest.mark.slow

N_SAVE = 201  # one shape for every open-loop run here: compiled once


def penetration(gravity="moon", thrust_bar=5.0, duration=60.0, **damping):
    return mj.load_run(
        {
            "gravity": gravity,
            "drive": {"thrust_bar": thrust_bar, "duration": duration},
            "damping": damping,
        }  # fmt: skip
    )


def run(cfg, rtol=1e-10, atol=1e-12, solver=None):
    ts = np.linspace(0.0, cfg.duration, N_SAVE)
    config = mj.SolverConfig(rtol=rtol, atol=atol, max_steps=50_000)
    if solver is not None:
        config = mj.SolverConfig(solver=solver, rtol=rtol, atol=atol, max_steps=50_000)
    sol = mj.simulate(cfg.model, ts, config)
    return {k: np.asarray(v) for k, v in mj.outputs(cfg.model, sol).items()}


def axial_exact(cfg, ts):
    """Exact solution of the 1-DOF axial system z = (x, v, N_x):
    m xddot = P - N_x - C_x xdot, dN_x/dt = (k1 + k_f) xdot (theta stays 0)."""
    model = cfg.model
    m, cx = float(model.robot.mass), float(model.damping.cx)
    k = float(model.regolith.profile.k1 + model.friction_stiffness)
    p = float(model.driver.thrust)
    a = np.zeros((4, 4))
    a[0, 1] = 1.0
    a[1, 1], a[1, 2], a[1, 3] = -cx / m, -1.0 / m, p / m
    a[2, 1] = k
    return np.stack([scipy.linalg.expm(a * t)[:3, 3] for t in ts])


@pytest.mark.parametrize("gravity", ["moon", "earth"])
def test_penetration_settles(gravity):
    cfg = penetration(gravity, duration=200.0)
    out = run(cfg)
    model = cfg.model
    expected = float(model.driver.thrust / (model.regolith.profile.k1 + model.friction_stiffness))
    assert out["x"][-1] == pytest.approx(expected, rel=1e-8)
    assert abs(out["vx"][-1]) < 1e-8
    assert np.all(out["y"] == 0) and np.all(out["theta"] == 0)


def test_matrix_exponential():
    cfg = penetration(thrust_bar=5.0, duration=20.0, cx=3.0)
    out = run(cfg)
    exact = axial_exact(cfg, out["t"])
    scale = np.abs(exact).max(axis=0)
    for i, col in enumerate(("x", "vx", "Nx")):
        assert np.max(np.abs(out[col] - exact[:, i])) < 1e-8 * scale[i], col


def test_convergence_with_tolerance():
    """The error against the exact solution falls as the tolerances tighten."""
    cfg = penetration(thrust_bar=5.0, duration=20.0, cx=3.0)
    errors = []
    for rtol in (1e-4, 1e-6, 1e-8, 1e-10):
        out = run(cfg, rtol=rtol, atol=rtol * 1e-3)
        exact = axial_exact(cfg, out["t"])
        errors.append(np.max(np.abs(out["x"] - exact[:, 0])))
    assert all(b < a for a, b in zip(errors, errors[1:], strict=False)), errors
    assert errors[0] / errors[-1] > 1e3, errors
    assert errors[-1] < 1e-9


@pytest.mark.parametrize(
    "name,steps,order",
    [
        ("rodas4p2", [0.2, 0.1, 0.05, 0.025], 4),  # the default
        ("rodas4p", [0.2, 0.1, 0.05, 0.025], 4),
        ("ros3", [0.1, 0.05, 0.025, 0.0125], 3),
        ("kvaerno3", [0.05, 0.025, 0.0125, 0.00625], 3),
    ],
)
def test_order_of_solvers(name, steps, order):
    """With constant steps on the model's vector field, each solver converges at its
    order against the exact solution (diffrax's test_ode_order pattern)."""
    cfg = penetration(thrust_bar=5.0, duration=4.0, cx=3.0)
    model = cfg.model
    exact = axial_exact(cfg, [4.0])[0]
    if name == "kvaerno3":
        # The system is linear: Newton converges in one iteration, so the root finder's
        # tolerance does not pollute the truncation error being measured.
        newton = optx.Newton(rtol=1e-12, atol=1e-12, norm=optx.max_norm)
        solver = diffrax.Kvaerno3(root_finder=newton)
    else:
        solver = mj.SOLVERS[name]()
    errors = []
    for dt in steps:
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(model.vector_field), solver, 0.0, 4.0, dt,
            model.initial_state(), max_steps=1000,
        )  # fmt: skip
        errors.append(abs(float(sol.ys[-1, 0]) - exact[0]))
    measured = np.polyfit(np.log(steps), np.log(errors), 1)[0]
    assert order - 0.25 < measured < order + 0.4, (measured, errors)


def _torque_run(memory="incremental", projection="paper", torque_bar=0.5, duration=3000.0):
    return mj.load_run(
        {
            "drive": {"torque_bar": torque_bar, "duration": duration},
            "soil": {"memory": memory, "projection": projection},
        }  # fmt: skip
    )


def _reaction(memory, projection, lever, k1, k2):
    """N_theta(theta) for a rotation from 0 at fixed S (docs/model.md section 4)."""
    if memory == "total":
        proj = mj.PaperProjection() if projection == "paper" else mj.TensorProjection()
        return lambda th: lever * float(proj(k1, k2, jnp.asarray(th))[1]) * th
    if projection == "paper":  # integral of lever (k2 cos + k1 sin)
        return lambda th: lever * (k2 * np.sin(th) + k1 * (1 - np.cos(th)))
    # tensor: integral of lever (k1 sin^2 + k2 cos^2)
    return lambda th: (
        lever * (k1 * (th / 2 - np.sin(2 * th) / 4) + k2 * (th / 2 + np.sin(2 * th) / 4))
    )


@pytest.mark.parametrize(
    "memory,projection", [("incremental", "paper"), ("incremental", "tensor"), ("total", "paper")]
)
def test_pure_torque_settles(memory, projection):
    """Case II: a pure torque rotates the rod about S until the torsional reaction
    balances it; S does not move."""
    cfg = _torque_run(memory, projection)
    out = run(cfg)
    model = cfg.model
    lever = float(model.robot.lever_integral)
    k1, k2 = float(model.regolith.profile.k1), float(model.regolith.profile.k2)
    tau = float(model.driver.torque)
    reaction = _reaction(memory, projection, lever, k1, k2)
    theta_eq = scipy.optimize.brentq(lambda th: reaction(th) - tau, 0.0, 1.5)
    assert out["theta"][-1] == pytest.approx(theta_eq, rel=1e-7)
    assert abs(out["omega"][-1]) < 1e-9
    assert np.max(np.abs(out["x"])) < 1e-12 and np.max(np.abs(out["y"])) < 1e-12


def test_work_energy_balance():
    """Actuator work = kinetic + spring energy + damping dissipation (axial run)."""
    cfg = penetration(thrust_bar=7.5, duration=15.0, cx=1.0)
    ts = np.linspace(0.0, cfg.duration, N_SAVE)
    config = mj.SolverConfig(solver=diffrax.Kvaerno5(), rtol=1e-9, atol=1e-11, max_steps=50_000)
    sol = mj.simulate(cfg.model, ts, config)
    work = np.asarray(sol.ys[:, mj.STATE_NAMES.index("work")])
    diss = np.asarray(sol.ys[:, mj.STATE_NAMES.index("dissipation")])
    stored = np.asarray(jnp.stack([cfg.model.stored_energy(z) for z in sol.ys]))
    assert np.max(np.abs(work - stored - diss)) < 1e-7 * work[-1]
    assert diss[-1] > 0.1 * work[-1]  # the check is not vacuous: damping took a share
