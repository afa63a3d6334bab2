"""`mole_jax.InterpolatedAdjoint`: the continuous adjoint's gradients against central
finite differences, under ``vmap`` and ``jit``, and its configuration key.

Each compiled program is built once per module (fixtures) and serves several tests: the
tracking loss is one ``vmap(value_and_grad)`` over members that differ in parameters and
tolerance (``rtol`` is data), so the finite-difference, tolerance and batch tests share it.
"""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mole_jax as mj

#: Compiles or runs long: left out of the quick tier (tests/conftest.py).
pytestmark = pytest.mark.slow

FD_STEP = 1e-4


def _tracking_base():
    raw = {
        "robot": {"a_over_b": 0.5},
        "control": {"actuation": "lateral"},
        "soil": {"model": "constant", "k1": 10.0, "k2": 5.0},
        "plan": {"kickoff_depth": 0.4, "radius": 10.0, "angle_deg": 5.0, "total_depth": 1.5,
                 "speed": 0.01},
    }  # fmt: skip
    return mj.load_run(raw).model


def _tracking_loss(base, adjoint, max_steps=8192, solver=None):
    """``theta = (log plan.speed, plan.kickoff_depth, log damping.cx)``: the first two move
    the plan's jumps and its end (save times follow the plan's duration), the third is a
    damping leaf. ``rtol`` is data (``atol = 1e-2 rtol``); ``solver`` None: the default."""

    def loss(theta, rtol):
        plan = mj.Plan.dogleg(kickoff_depth=theta[1], radius=10.0, angle_deg=5.0,
                              total_depth=1.5, speed=jnp.exp(theta[0]))  # fmt: skip
        model = eqx.tree_at(lambda m: (m.driver.plan, m.damping.cx), base,
                            (plan, jnp.exp(theta[2])))  # fmt: skip
        ts = jnp.linspace(0.0, plan.duration, 21)
        extra = {} if adjoint is None else {"adjoint": adjoint}
        extra |= {} if solver is None else {"solver": solver}
        config = mj.SolverConfig(rtol=rtol, atol=1e-2 * rtol, max_steps=max_steps, **extra)
        out = mj.outputs(model, mj.solve(model, ts, config))
        return (
            jnp.mean(out["x"] ** 2 + 10 * out["y"] ** 2) + 100 * out["theta"][-1]
            + 1e-2 * jnp.mean(out["P"]) + 1e-2 * out["work"][-1]
            + 1e3 * jnp.mean(out["tracking_error"] ** 2)
        )  # fmt: skip

    return loss


def _central(f, points, step):
    cols = []
    for k in range(points.shape[1]):
        e = jnp.zeros(points.shape[1]).at[k].set(step)
        cols.append((np.asarray(f(points + e)) - np.asarray(f(points - e))) / (2 * step))
    return np.stack(cols, axis=-1)


def _richardson(f, points):
    """Central differences at steps 1e-4 and 5e-5, extrapolated (error O(step^4)): at
    1e-4 alone their truncation error (2e-4 of the kickoff's derivative) would hide the
    gradient's own error at rtol 1e-8."""
    return (4 * _central(f, points, FD_STEP / 2) - _central(f, points, FD_STEP)) / 3


def _error(a, b):
    """Largest error of each gradient (last axis) relative to its largest component."""
    a, b = np.asarray(a), np.asarray(b)
    return np.max(np.abs(a - b), axis=-1) / np.max(np.abs(b), axis=-1)


#: Members: the same point at rtol 1e-6 and 1e-8, then two others (other jump times and
#: durations, 71 .. 150 s) at 1e-8.
POINTS = jnp.asarray(
    [[np.log(0.01), 0.4, np.log(10.0)], [np.log(0.01), 0.4, np.log(10.0)],
     [np.log(0.015), 0.45, np.log(20.0)], [np.log(0.02), 0.35, np.log(5.0)]]
)  # fmt: skip
RTOLS = jnp.asarray([1e-6, 1e-8, 1e-8, 1e-8])


@pytest.fixture(scope="module")
def tracking():
    base = _tracking_base()
    loss = _tracking_loss(base, mj.InterpolatedAdjoint())
    values, grads = jax.jit(jax.vmap(jax.value_and_grad(loss)))(POINTS, RTOLS)
    reference = jax.jit(jax.vmap(lambda p: _tracking_loss(base, None, 16384)(p, 1e-10)))
    fd = _richardson(reference, POINTS)
    return np.asarray(values), np.asarray(grads), fd


def test_tracking_gradient_matches_finite_differences(tracking):
    """Speed and kickoff move the plan's jumps (the jump terms) and its end (the moving
    save times); ``cx`` is a damping leaf. The members at rtol 1e-8, batched with members
    of other durations: finite, and within 1e-3 of the finite differences (measured
    1.0e-4, 3.7e-5, 3.1e-5)."""
    _, grads, fd = tracking
    assert np.all(np.isfinite(grads))
    err = _error(grads[1:], fd[1:])
    assert np.all(err < 1e-3), err


def test_tracking_error_follows_the_tolerance(tracking):
    """The same member at rtol 1e-6 and 1e-8 (atol 1e-2 rtol), relative to the
    gradient's largest component. Measured: 1.6e-3 at rtol 1e-6, 1.0e-4 at rtol 1e-8; the
    other two members 3.7e-5 and 3.1e-5 at rtol 1e-8. (RecursiveCheckpointAdjoint's
    gradient of this loss is 2e-4 off at both tolerances.)"""
    _, grads, fd = tracking
    loose, tight = _error(grads[:2], fd[:2])
    assert loose < 1e-2
    assert tight < loose / 10, (loose, tight)


def _open_loop_base():
    return mj.load_run(
        {"gravity": "moon", "soil": {"model": "constant", "k1": 10.0, "k2": 5.0},
         "drive": {"thrust": 20.0, "lateral": 0.05, "torque": 0.02, "duration": 20.0}}
    ).model  # fmt: skip


def _open_loop_loss(base, config):
    """``(log C_x, log C_theta, duration)``: the duration is the run's end."""

    def loss(p):
        model = eqx.tree_at(lambda m: (m.damping.cx, m.damping.ctheta), base,
                            (jnp.exp(p[0]), jnp.exp(p[1])))  # fmt: skip
        out = mj.outputs(model, mj.solve(model, jnp.linspace(0.0, p[2], 11), config))
        return out["x"][-1] + 1e2 * out["y"][-1] + 1e2 * out["theta"][-1] + jnp.mean(out["work"])

    return loss


OPEN_POINTS = jnp.asarray([[np.log(10.0), np.log(100.0), 8.0], [np.log(20.0), np.log(50.0), 12.0],
                           [np.log(5.0), np.log(200.0), 5.0]])  # fmt: skip


@pytest.fixture(scope="module")
def open_loop():
    base = _open_loop_base()
    config = mj.SolverConfig(rtol=1e-8, atol=1e-10, adjoint=mj.InterpolatedAdjoint())
    grad = jax.jit(jax.grad(_open_loop_loss(base, config)))
    batched = jax.jit(jax.vmap(jax.grad(_open_loop_loss(base, config))))(OPEN_POINTS)
    reference = jax.jit(jax.vmap(_open_loop_loss(base, mj.SolverConfig(rtol=1e-10, atol=1e-12))))
    return grad, np.asarray(batched), _richardson(reference, OPEN_POINTS)


def test_open_loop_gradient_matches_finite_differences(open_loop):
    _, batched, fd = open_loop
    assert np.all(_error(batched, fd) < 1e-4), _error(batched, fd)


def test_vmap_grad_equals_a_loop_of_grads(open_loop):
    """Members of other durations (5 .. 12 s) in one batch: each member's backward solve
    takes its own steps, so the batch gives every member's own gradient, up to the
    gradient's error (batched arithmetic rounds differently, which can move a step;
    measured 5e-7 relative)."""
    grad, batched, _ = open_loop
    looped = np.stack([np.asarray(grad(p)) for p in OPEN_POINTS])
    np.testing.assert_allclose(batched, looped, rtol=1e-5, atol=0)


def test_failed_forward_solve_gives_nan_gradient():
    """A member whose forward solve fails (here: the step budget) gets NaN, not a
    plausible-looking number."""
    base = _open_loop_base()
    config = mj.SolverConfig(rtol=1e-8, atol=1e-10, max_steps=4, adjoint=mj.InterpolatedAdjoint())
    g = jax.jit(jax.grad(_open_loop_loss(base, config)))(OPEN_POINTS[0])
    assert np.all(np.isnan(np.asarray(g)))


def test_solver_adjoint_key():
    raw = {"solver": {"adjoint": "interpolated"}}
    assert isinstance(mj.load_run(raw).solver.adjoint, mj.InterpolatedAdjoint)
    assert isinstance(mj.load_run(None).solver.adjoint, mj.SensitivityAdjoint)
    assert isinstance(mj.SolverConfig().adjoint, mj.SensitivityAdjoint)
    checkpoint = mj.load_run({"solver": {"adjoint": "checkpoint"}}).solver.adjoint
    assert isinstance(checkpoint, diffrax.RecursiveCheckpointAdjoint)
    assert isinstance(
        mj.load_run({"solver": {"adjoint": "forward"}}).solver.adjoint, diffrax.ForwardMode
    )
    with pytest.raises(mj.ConfigError, match="adjoint"):
        mj.load_run({"solver": {"adjoint": "backsolve"}})
