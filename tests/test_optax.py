"""The optax path of calibration (issue 20): L-BFGS in coordinates whitened by the
Gauss-Newton Hessian reaches the minimum of an ill-conditioned least-squares loss whose
value is rough at 1e-6 relative (as adaptive solver steps make the calibration's), where
plain L-BFGS stops short of it while its line search sees no decrease. Pure numpy: the
simulator's case is `tests/test_calibrate.py::test_lbfgs_reaches_levenberg_marquardts_loss`.
"""

import numpy as np
import pytest

import mole_jax as mj
from mole_jax._calibrate._convergence import Convergence
from mole_jax._calibrate._optimisers import LBFGSStepper, Point, Whitening, optimise
from mole_jax._progress import QuietProgressMeter

FLOOR = 1e-4  # the loss at the minimum (the data's noise)


def _valley(seed: int, n: int = 6):
    """Residuals ``A (u - 1)`` plus a quadratic term, the curvature of ``A^T A`` spanning
    eight decades; the loss ``|r|^2 + FLOOR`` with a deterministic roughness of 1e-6 of
    it. Returns ``evaluate`` (loss, gradient, ok) and the Gauss-Newton Hessian."""
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    a = q @ np.diag(np.logspace(0, -4, n)) @ q.T
    target = np.ones(n)

    def jac(u):
        j = a.copy()
        j[:, 0] += 0.2 * (u[0] - target[0]) * a[:, -1]
        return j

    def evaluate(u):
        r = a @ (u - target) + 0.1 * (u[0] - target[0]) ** 2 * a[:, -1]
        value = float(r @ r) + FLOOR
        return value * (1 + 1e-6 * np.sin(1e6 * np.sum(u))), 2 * jac(u).T @ r, True

    return evaluate, lambda u: 2 * jac(u).T @ jac(u)


def _fit(evaluate, hessian):
    u0 = np.zeros(6)
    value, grad, _ = evaluate(u0)
    rule = Convergence()
    stepper = LBFGSStepper(evaluate, rule, 1.0, hessian)
    return optimise(stepper, Point(u0, value, grad), 500, rule, QuietProgressMeter())


@pytest.mark.parametrize("seed", [0, 1])
def test_whitened_lbfgs_reaches_the_minimum_where_plain_lbfgs_stops_short(seed):
    evaluate, hessian = _valley(seed)
    whitened = _fit(evaluate, hessian)
    assert whitened.converged, whitened.reason
    assert whitened.point.value < FLOOR * (1 + 1e-3), whitened.point.value
    # Without the Gauss-Newton whitening the same search stops more than 0.1 % above it
    # (0.8 and 1.4 %): its predicted gains along the valley sink into the roughness.
    plain = _fit(evaluate, None)
    assert plain.point.value > FLOOR * (1 + 1e-3), plain.point.value


def test_whitening_makes_the_gauss_newton_hessian_the_identity():
    # Over the directions the data determine; an undetermined one keeps a finite scale.
    q, _ = np.linalg.qr(np.random.default_rng(3).standard_normal((6, 6)))
    h = q @ np.diag(np.logspace(0, -6, 6)) @ q.T
    u = np.full(6, 0.5)
    w = Whitening.at(u, h)
    np.testing.assert_allclose(w.c.T @ h @ w.c, np.eye(6), atol=1e-8)
    np.testing.assert_allclose(w.z(u + w.c @ np.arange(6.0)), np.arange(6.0), atol=1e-8)
    singular = Whitening.at(np.zeros(2), np.diag([1.0, 0.0])).c
    # The zero-curvature direction's scale is that of curvature 1e-8 of the largest.
    assert np.allclose(np.sort(np.linalg.norm(singular, axis=0)), [1.0, 1e4])
    assert np.array_equal(Whitening.at(np.zeros(2), np.full((2, 2), np.nan)).c, np.eye(2))


def test_lbfgs_gradient_option_is_checked():
    assert mj.LBFGS().gradient == "forward"
    with pytest.raises(mj.ConfigError, match=r"LBFGS\.gradient must be one of"):
        mj.LBFGS(gradient="backward")


def _search(phi, dphi):
    """A line search along ``phi(eta)`` (its derivative ``dphi``) from ``eta = 0``: the
    point ``u = [0]``, the direction ``d = [-1]`` (a trial ``u - eta d`` is ``[eta]``)."""
    from mole_jax._calibrate._optimisers import _WolfeSearch

    def evaluate(u):
        return phi(u[0]), np.array([dphi(u[0])]), True

    start = Point(np.zeros(1), phi(0.0), np.array([dphi(0.0)]))
    return _WolfeSearch(evaluate, start, np.array([-1.0]), dphi(0.0))


def test_line_search_backtracks_as_far_as_a_smooth_loss_needs():
    # A parabola with its minimum at 1e-4: from eta = 1 the search shrinks the step
    # over several trials, each lower than the last, to a point of sufficient decrease.
    search = _search(lambda e: (e - 1e-4) ** 2, lambda e: 2 * (e - 1e-4))
    found = search.run(1.0)
    assert found is not None and found.value < 1e-8
    assert 3 < search.evals < 15


def test_line_search_stops_where_the_loss_is_rough_at_its_scale():
    # A descent of slope -1e-6 under a roughness of 1e-3: no trial above eta ~ 1e-3 can
    # show the decrease, and a shorter trial no lower than a longer one says so.
    rough = [5e-4, 9e-4, 2e-4, 7e-4, 3e-4, 8e-4, 1e-4, 6e-4, 4e-4, 9e-4, 5e-4, 2e-4, 8e-4]
    seen = []

    def phi(e):
        if e == 0.0:
            return 1.0
        seen.append(e)
        return 1.0 - 1e-6 * e + rough[len(seen) % len(rough)]

    search = _search(phi, lambda e: -1e-6)
    assert search.run(1.0) is None
    assert search.evals <= 3  # the budget is 15


def test_line_search_takes_a_decrease_when_curvature_is_not_met_soon():
    # Sufficient decrease at every trial, but a derivative (as a rough loss's gradient
    # can be) that never meets the curvature condition: the bracket is zoomed for
    # `CURVATURE_TRIALS` more trials, then the lowest point is taken.
    from mole_jax._calibrate._optimisers import CURVATURE_TRIALS

    search = _search(lambda e: 1.0 - e, lambda e: -1.0 if e == 0.0 else 5.0)
    found = search.run(1e-3)
    assert found is not None and found.value == pytest.approx(1.0 - 1e-3)
    assert search.evals == 1 + CURVATURE_TRIALS
