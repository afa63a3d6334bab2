"""`mole_jax.SensitivityAdjoint`: ``jax.grad`` by forward sensitivities, against central
finite differences, under ``vmap``, ``jit`` and ``jacrev``, with every kind of solver.

The losses are test_adjoint.py's (the continuous adjoint's): a tracking loss whose
parameters move the plan's jumps and its end (save times that follow the plan's duration),
and an open-loop push whose duration is the run's end. Each compiled program is built once
per module (fixtures) and serves several tests. The finite differences are Richardson-
extrapolated central differences of plain solves at rtol 1e-10 (test_adjoint.py).
"""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_adjoint import (
    OPEN_POINTS,
    POINTS,
    RTOLS,
    _error,
    _open_loop_base,
    _open_loop_loss,
    _richardson,
    _tracking_base,
    _tracking_loss,
)

import mole_jax as mj

#: Compiles or runs long: left out of the quick tier (tests/conftest.py).
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def tracking():
    """The tracking loss's ``vmap(value_and_grad)`` with Rodas4P2's stages in a loop (the
    smaller program; the open-loop tests take them unrolled), the plain solve's values,
    and the finite differences (one plain program: ``rtol`` is data, the step budget
    does not change the steps)."""
    base = _tracking_base()
    loss = _tracking_loss(base, mj.SensitivityAdjoint(), solver=mj.Rodas4P2(stage_loop=True))
    values, grads = jax.jit(jax.vmap(jax.value_and_grad(loss)))(POINTS, RTOLS)
    plain = jax.jit(
        jax.vmap(_tracking_loss(base, None, 16384, solver=mj.Rodas4P2(stage_loop=True)))
    )
    fd = _richardson(lambda p: plain(p, jnp.full(p.shape[0], 1e-10)), POINTS)
    return np.asarray(values), np.asarray(grads), np.asarray(plain(POINTS, RTOLS)), fd


def test_tracking_gradient_matches_finite_differences(tracking):
    """Speed and kickoff move the plan's jumps (the jump rows) and its end (the moving
    save times); ``cx`` is a damping leaf. Members at rtol 1e-8 with other durations in
    the batch: within 1e-5 of the finite differences (measured 1.2e-7, 8.0e-8, 3.3e-8;
    the checkpointed gradient is 2e-4 off, the continuous adjoint 3.5e-5 .. 1.8e-4)."""
    _, grads, _, fd = tracking
    assert np.all(np.isfinite(grads))
    err = _error(grads[1:], fd[1:])
    assert np.all(err < 1e-5), err


def test_tracking_error_follows_the_tolerance(tracking):
    """The same member at rtol 1e-6 and 1e-8 (measured 8.9e-5 and 1.2e-7): the
    sensitivities are those of the ODE's solution, so their error follows ``rtol``."""
    _, grads, _, fd = tracking
    loose, tight = _error(grads[:2], fd[:2])
    assert loose < 1e-3
    assert tight < loose / 100, (loose, tight)


def test_values_are_the_plain_solve_s(tracking):
    """The sensitivities take no part in the step-size control: the forward pass takes
    the plain solve's steps, so the loss is the plain solve's (to rounding)."""
    values, _, plain, _ = tracking
    np.testing.assert_allclose(values, plain, rtol=1e-12, atol=0)


@pytest.fixture(scope="module")
def open_loop():
    """The open-loop push: its finite differences, and the gradient with the default
    Rodas4P2 (stages unrolled), one point at a time and batched, traced once."""
    base = _open_loop_base()
    reference = jax.jit(jax.vmap(_open_loop_loss(base, mj.SolverConfig(rtol=1e-10, atol=1e-12))))
    config = mj.SolverConfig(rtol=1e-8, atol=1e-10, adjoint=mj.SensitivityAdjoint())
    loss = eqx.debug.assert_max_traces(_open_loop_loss(base, config), max_traces=2)
    grad = jax.jit(jax.grad(loss))
    batched = jax.jit(jax.vmap(jax.grad(loss)))(OPEN_POINTS)
    return base, _richardson(reference, OPEN_POINTS), grad, np.asarray(batched)


@pytest.mark.parametrize(
    "solver",
    [None, mj.Ros3(), diffrax.Tsit5(), diffrax.Kvaerno5()],
    ids=["rodas4p2", "ros3", "tsit5", "kvaerno5"],
)
def test_open_loop_vmap_grad_matches_finite_differences(open_loop, solver):
    """The default Rodas4P2 (its stages unrolled), Ros3 (a Hermite dense output: the
    sensitivities' end slope is one more linearisation), an explicit solver and an ESDIRK
    (the sensitivities by Rodas4P2's tableau along their dense output, with the Newton
    iterations' tolerances from the step controller), over members of other durations:
    within 1e-6 (measured 4e-9 .. 1.1e-7)."""
    base, fd, _, grads = open_loop
    if solver is not None:
        config = mj.SolverConfig(
            solver=solver, rtol=1e-8, atol=1e-10, adjoint=mj.SensitivityAdjoint()
        )
        grads = jax.jit(jax.vmap(jax.grad(_open_loop_loss(base, config))))(OPEN_POINTS)
    assert np.all(_error(grads, fd) < 1e-6), _error(grads, fd)


def test_vmap_grad_equals_a_loop_traced_once(open_loop):
    """``vmap(grad)`` gives each member's own gradient (members of 5 .. 12 s in one
    batch; the forward pass takes the plain solve's steps, so to rounding), and the
    gradient at a new point reuses the first point's trace (parameters are data: one
    trace for ``grad``, one for its ``vmap``, `eqx.debug.assert_max_traces`)."""
    _, _, grad, batched = open_loop
    looped = np.stack([np.asarray(grad(p)) for p in OPEN_POINTS])
    np.testing.assert_allclose(batched, looped, rtol=1e-9, atol=0)


def test_jacrev_of_a_vector_output_matches_finite_differences(open_loop):
    """``jacrev`` (one cotangent per output, vmapped through the custom VJP), each row
    against its largest entry: within 2e-5 (measured 4.8e-6 on the final depth, whose
    derivatives are 1e-5 m, where the differences' own rounding is about 1e-6 of the row;
    2.3e-7 and below on the others)."""
    base = open_loop[0]

    def outputs(config):
        def out(p):
            model = eqx.tree_at(lambda m: (m.damping.cx, m.damping.ctheta), base,
                                (jnp.exp(p[0]), jnp.exp(p[1])))  # fmt: skip
            o = mj.outputs(model, mj.solve(model, jnp.linspace(0.0, p[2], 11), config))
            return jnp.stack(
                [o["x"][-1], o["y"][-1] * 1e2, o["theta"][-1] * 1e2, jnp.mean(o["work"])]
            )

        return out

    config = mj.SolverConfig(rtol=1e-8, atol=1e-10, adjoint=mj.SensitivityAdjoint())
    jac = np.asarray(jax.jit(jax.jacrev(outputs(config)))(OPEN_POINTS[0]))
    plain = jax.jit(jax.vmap(outputs(mj.SolverConfig(rtol=1e-10, atol=1e-12))))
    fd = _richardson(plain, OPEN_POINTS[:1])[0]
    assert np.all(_error(jac, fd) < 2e-5), _error(jac, fd)


def test_failed_forward_solve_gives_nan_gradient():
    """A member whose forward solve fails (here: the step budget) gets NaN."""
    base = _open_loop_base()
    config = mj.SolverConfig(rtol=1e-8, atol=1e-10, max_steps=4, adjoint=mj.SensitivityAdjoint())
    g = jax.jit(jax.grad(_open_loop_loss(base, config)))(OPEN_POINTS[0])
    assert np.all(np.isnan(np.asarray(g)))


def test_solver_adjoint_key():
    config = mj.load_run({"solver": {"adjoint": "sensitivity"}}).solver
    assert isinstance(config.adjoint, mj.SensitivityAdjoint)


@pytest.mark.parametrize(
    "adjoint",
    [mj.SensitivityAdjoint(), mj.InterpolatedAdjoint()],
    ids=["sensitivity", "interpolated"],
)
def test_a_gradient_through_the_save_times_alone(adjoint):
    """No leaf of the model is differentiated, only the run's end ``d`` through the save
    times: ``d x(d) / d d = dx/dt = v_x(d)``, the saved velocity (exactly: the custom VJP's
    ``c . f(t_N, y_N)``). Both custom VJPs once failed here (an empty parameter tree)."""
    base = _open_loop_base()
    config = mj.SolverConfig(rtol=1e-8, atol=1e-10, adjoint=adjoint)

    def end_depth(d):
        ys = mj.solve(base, jnp.linspace(0.0, d, 11), config).ys
        return ys[-1, 0], ys[-1, 3]

    g, v_x = jax.jit(jax.grad(end_depth, has_aux=True))(8.0)
    np.testing.assert_allclose(g, v_x, rtol=1e-12)
