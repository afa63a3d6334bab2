"""The Rosenbrock solvers on problems of the Test Set for IVP Solvers (`mole_jax.testset`):
the shipped definitions, correct digits against the test set's reference solutions, E5
(right answer or a reported failure, never a wrong answer reported as success), dense
output order and a gradient through the refined stage solves."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate

import mole_jax as mj
from mole_jax import testset

#: Compiles or runs long: left out of the quick tier (tests/conftest.py).
pytestmark = pytest.mark.slow


def _solve(problem, solver, rtol, max_steps=20_000, saveat=None):
    return diffrax.diffeqsolve(
        diffrax.ODETerm(problem.vector_field), solver, problem.t0, problem.t1, None,
        jnp.asarray(problem.y0), saveat=saveat or diffrax.SaveAt(t1=True),
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=problem.atol_ratio * rtol),
        max_steps=max_steps, throw=False,
    )  # fmt: skip


@pytest.mark.parametrize("name", list(testset.PROBLEMS))
def test_numpy_and_jax_definitions_agree(name):
    """The NumPy right-hand side and analytic Jacobian (for scipy) are the JAX vector
    field and its autodiff Jacobian: one transcription, checked against the other."""
    p = testset.PROBLEMS[name]
    rng = np.random.default_rng(1)
    for y in [p.y0, p.y0 + np.abs(rng.normal(size=p.size)) * (1e-3 + np.abs(p.reference))]:
        f_jax = np.asarray(p.vector_field(0.0, jnp.asarray(y), None))
        np.testing.assert_allclose(p.rhs(0.0, y), f_jax, rtol=1e-13, atol=1e-300)
        jac_jax = np.asarray(jax.jacfwd(lambda z: p.vector_field(0.0, z, None))(jnp.asarray(y)))
        np.testing.assert_allclose(p.jacobian(0.0, y), jac_jax, rtol=1e-13, atol=1e-300)


def test_correct_digits_convention():
    p = testset.E5
    assert testset.correct_digits(p.reference, p) == np.inf
    # y1 ~ 1e-290 and y4 = 0 are scored in absolute terms against floor = 1e-30 ...
    assert testset.correct_digits(p.reference + np.array([1e-33, 0, 0, 1e-32]), p) == (
        pytest.approx(2.0)
    )
    # ... y2, y3 by their relative error; a wrong sign is no digit at all.
    assert testset.correct_digits(p.reference * np.array([1, 1.001, 1, 1]), p) == (
        pytest.approx(3.0)
    )
    assert testset.correct_digits(p.reference * np.array([1, -1, 1, 1]), p) < 0
    assert testset.correct_digits(np.full(4, np.nan), p) == -np.inf


@pytest.mark.parametrize(
    "name,low", [("HIRES", 5.5), ("ROBER", 5.5), ("VDPOL", 5.5), ("OREGO", 4.5)]
)
def test_rodas4p2_against_the_reference(name, low):
    """rtol 1e-6 (atol as the problem suggests): at least ``low`` correct digits where the
    tolerance asks for ~6 (measured 6.2, 7.5, 6.5, 5.3; Kvaerno5 8.6, 5.9, -, 4.6: on VDPOL it
    rejects every step from diffrax's automatic first step)."""
    p = testset.PROBLEMS[name]
    sol = _solve(p, mj.Rodas4P2(mj.DenseLU()), 1e-6)
    assert sol.result == diffrax.RESULTS.successful
    assert testset.correct_digits(sol.ys[-1], p) > low


def test_e5_right_answer_or_a_reported_failure():
    """E5 to t = 1e13 at rtol 1e-6, atol 1e-26. The answer (y2 = 8.87e-23, y3 = 8.85e-23) is
    fixed by the conserved y2 - y3 - y4 = 0; the plain LU stage solves let it drift to
    ~1e-22 and returned y2, y3 wrong by 20-1000 % as a success (-0.3 .. 0.2 digits). With
    the refined solves (DenseLU's default) the invariant holds to ~1e-24 .. 1e-23 and y2, y3
    are right to 1.4-2.6 digits at rtol 1e-6, which the rounding decides (1.65 here;
    Kvaerno5 3.5)."""
    p = testset.E5
    sol = _solve(p, mj.Rodas4P2(mj.DenseLU()), 1e-6)
    y = np.asarray(sol.ys[-1])
    if sol.result == diffrax.RESULTS.successful:
        assert testset.correct_digits(y, p) > 1.0, y
        assert abs(y[1] - y[2] - y[3]) < 1e-23


@pytest.mark.parametrize("cls", [mj.Ros3, mj.Rodas4P2])
def test_e5_refinement_is_what_holds_the_invariant(cls):
    """The same solver with ``DenseLU(refine=0)`` (the plain LU solve): the invariant
    y2 - y3 - y4 drifts at least 5x further (measured 14x for Rodas4P2, 1500x for Ros3, at
    rtol 1e-4), beyond the size of the final y2 (8.9e-23)."""
    p = testset.E5
    drift = {}
    for refine in (0, 1):
        y = np.asarray(_solve(p, cls(mj.DenseLU(refine=refine)), 1e-4).ys[-1])
        drift[refine] = abs(y[1] - y[2] - y[3])
    assert drift[0] > 5 * drift[1], drift
    assert drift[0] > 1e-22, drift  # more than the final y2 itself: a wrong answer


def test_rodas4p2_dense_output_order_on_hires():
    """Constant steps on HIRES, t in [0, 5] (its fast transient): the interpolant's error at
    mid-step times shrinks by at least 2^2.8 per halving (3rd order), against scipy Radau
    at rtol 1e-13."""
    p = testset.HIRES
    t1 = 5.0
    ns = [20, 40, 80]
    mids = {n: (np.arange(n) + 0.5) * t1 / n for n in ns}
    all_mids = np.unique(np.concatenate(list(mids.values())))
    ref = scipy.integrate.solve_ivp(
        p.rhs, (0.0, t1), p.y0, method="Radau", jac=p.jacobian, rtol=1e-13, atol=1e-17,
        t_eval=all_mids,
    )  # fmt: skip
    errors = []
    for n in ns:
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(p.vector_field), mj.Rodas4P2(mj.DenseLU()), 0.0, t1, t1 / n,
            jnp.asarray(p.y0), saveat=diffrax.SaveAt(ts=jnp.asarray(mids[n])), max_steps=n + 1,
        )  # fmt: skip
        exact = ref.y[:, np.searchsorted(all_mids, mids[n])].T
        errors.append(float(np.max(np.abs(np.asarray(sol.ys) - exact))))
    order = np.polyfit(np.log(t1 / np.array(ns)), np.log(errors), 1)[0]
    assert order > 2.8, (order, errors)


def test_gradient_through_refined_solves():
    """jax.grad through Rodas4P2 with the refined DenseLU solves (constant steps, so that
    the discrete map is smooth) equals a central difference, on HIRES w.r.t. y0. (Steps of
    0.5 on HIRES's transient blow up: a Rosenbrock step has no Newton iteration to notice a
    linearisation that is no good, only the step-size controller, absent here.)"""
    p = testset.HIRES
    weights = jnp.asarray(np.linspace(1.0, 2.0, 8))

    def loss(y0):
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(p.vector_field), mj.Rodas4P2(mj.DenseLU()), 0.0, 5.0, 0.1, y0,
            max_steps=51,
        )  # fmt: skip
        return jnp.sum(weights * sol.ys[-1])

    y0 = jnp.asarray(p.y0)
    grad = np.asarray(jax.jit(jax.grad(loss))(y0))
    loss_jit = jax.jit(loss)
    for i in (0, 7):
        e = jnp.zeros(8).at[i].set(1e-6)
        fd = (float(loss_jit(y0 + e)) - float(loss_jit(y0 - e))) / 2e-6
        assert grad[i] == pytest.approx(fd, rel=1e-6), (i, grad[i], fd)
