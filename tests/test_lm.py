"""The batched Levenberg-Marquardt optimiser, profile intervals, multi-start grouping
(on problems with known answers, without compiling a solve), and a multi-start fit of
the model that has two minima."""

import math
import types

import numpy as np
import pytest

import mole_jax as mj
from mole_jax._calibrate import _lm, _multistart, _profile, _statistics
from mole_jax._calibrate._convergence import Convergence
from mole_jax._progress import QuietProgressMeter

#: Compiles or runs long: left out of the quick tier (tests/conftest.py).
pytestmark = pytest.mark.slow


def _rosenbrock(u: np.ndarray) -> _lm.Evaluation:
    """Residuals ``(10 (y - x^2), 1 - x)``: the minimum 0 at (1, 1) in a curved valley."""
    x, y = u[:, 0], u[:, 1]
    res = np.stack([10 * (y - x**2), 1 - x], axis=1)
    jac = np.zeros((u.shape[0], 2, 2))
    jac[:, 0, 0], jac[:, 0, 1], jac[:, 1, 0] = -20 * x, 10.0, -1.0
    return _lm.Evaluation(res, jac, [res[:, None, :]], np.ones(u.shape[0], bool), jac)


def test_lm_solves_rosenbrock_from_a_batch_of_starts():
    starts = np.array([[-1.2, 1.0], [2.0, -1.0], [0.0, 0.0], [-3.0, 4.0]])
    rule = Convergence(ftol=1e-12, gtol=1e-12)
    trace = _lm.levenberg_marquardt(_rosenbrock, starts, _lm.LeastSquares(np.ones(2)), 200,
                                    rule, QuietProgressMeter())  # fmt: skip
    np.testing.assert_allclose(trace.u, np.ones((4, 2)), atol=1e-6)
    assert trace.converged.all(), trace.reasons
    assert trace.steps.max() < 60
    # Each member's loss never increases (only decreasing steps are accepted).
    for h in trace.history:
        assert np.all(np.diff(h) <= 0)


def test_lm_tail_one_member_at_a_time_is_the_same_fit():
    """With ``single``, members still active late (few: `_lm._few`) are evaluated one by
    one: the fit is the same, member for member, and the batch is called less often."""
    starts = np.array([[0.9, 0.8], [1.1, 1.2], [-1.2, 1.0], [-3.0, 4.0], [2.0, -1.0]])
    rule = Convergence(ftol=1e-12, gtol=1e-12)
    calls = {"batch": 0, "single": 0}

    def counted(kind):
        def evaluate(u):
            calls[kind] += 1
            assert kind == "batch" or u.shape[0] == 1
            return _rosenbrock(u)

        return evaluate

    args = (_lm.LeastSquares(np.ones(2)), 200, rule, QuietProgressMeter())
    plain = _lm.levenberg_marquardt(_rosenbrock, starts, *args)
    tail = _lm.levenberg_marquardt(counted("batch"), starts, *args, single=counted("single"))
    np.testing.assert_array_equal(tail.u, plain.u)
    assert tail.reasons == plain.reasons and tail.history == plain.history
    assert calls["single"] > 0 and calls["batch"] < plain.evaluations
    assert plain.steps.min() < plain.steps.max()  # the members do finish apart


def test_lm_holds_parameters_per_member():
    # Member 0 holds x at 0.5 (the profile's use), member 1 holds nothing: the held
    # minimum is y = x^2 = 0.25 with x untouched.
    starts = np.array([[0.5, 3.0], [0.5, 3.0]])
    held = np.array([[True, False], [False, False]])
    objective = _lm.LeastSquares(np.ones(2), held=held)
    trace = _lm.levenberg_marquardt(_rosenbrock, starts, objective, 200, Convergence(),
                                    QuietProgressMeter())  # fmt: skip
    assert trace.u[0, 0] == 0.5 and abs(trace.u[0, 1] - 0.25) < 1e-6
    np.testing.assert_allclose(trace.u[1], [1.0, 1.0], atol=1e-5)


def test_lm_steps_back_from_failed_runs():
    # The run "fails" (ok False) for x > 1.5: trials there are rejected like a loss
    # increase, and the fit still converges.
    def failing(u):
        ev = _rosenbrock(u)
        return ev._replace(ok=u[:, 0] <= 1.5)

    trace = _lm.levenberg_marquardt(failing, np.array([[1.4, -2.0]]), _lm.LeastSquares(np.ones(2)),
                                    200, Convergence(), QuietProgressMeter())  # fmt: skip
    np.testing.assert_allclose(trace.u[0], [1.0, 1.0], atol=1e-5)


@pytest.mark.parametrize("bad", [np.nan, 1e200])
def test_lm_rejects_trials_with_a_non_finite_jacobian(bad):
    # Trials at 1.05 < x < 1.15 (between the start and the minimum, at a lower loss) have
    # a NaN Jacobian row, or one so large that J^T J overflows, although their run
    # reports ok and their loss is finite (a stiff solve whose tangents blew up): they
    # are rejected like a failed run, nothing raises, and the fit never stands on such a
    # point.
    def nan_row(u):
        ev = _rosenbrock(u)
        jac = ev.jac.copy()
        jac[(u[:, 0] > 1.05) & (u[:, 0] < 1.15), 0, :] = bad
        return ev._replace(jac=jac, jac_log=jac)

    starts = np.array([[1.3, 1.69], [1.3, 1.69]])
    trace = _lm.levenberg_marquardt(nan_row, starts, _lm.LeastSquares(np.ones(2)), 200,
                                    Convergence(), QuietProgressMeter())  # fmt: skip
    assert np.all(np.abs(trace.evaluation.jac) < 1e100) and np.all(np.isfinite(trace.value))
    assert not np.any((trace.u[:, 0] > 1.05) & (trace.u[:, 0] < 1.15)), trace.u
    assert trace.value[0] < 0.09  # it did move from the start (loss 0.09)
    assert np.all(np.diff(trace.history[0]) <= 0)


def test_lm_member_failing_at_its_start_is_reported_not_stepped():
    # A profile grid point whose solve fails: its residuals and Jacobian are NaN (or inf)
    # and its ok flag false. Its NaN Gauss-Newton model must not reach LAPACK (the SVD
    # of np.linalg.lstsq does not converge on it: the crash of issue 21); the other
    # members are fitted as if it were not there.
    starts = np.array([[-1.2, 1.0], [5.0, 5.0], [2.0, -1.0], [7.0, 7.0]])

    def failing(u):
        ev = _rosenbrock(u)
        bad, huge = (u[:, 0] > 4.0) & (u[:, 0] < 6.0), u[:, 0] > 6.0
        res, jac = ev.res.copy(), ev.jac.copy()
        res[bad] = np.nan
        jac[bad] = np.inf
        jac[huge] = 1e200  # finite, and reported ok, but J^T J overflows
        return ev._replace(res=res, jac=jac, jac_log=jac, ok=~bad)

    rule = Convergence(ftol=1e-12, gtol=1e-12)
    trace = _lm.levenberg_marquardt(failing, starts, _lm.LeastSquares(np.ones(2)), 200, rule,
                                    QuietProgressMeter())  # fmt: skip
    np.testing.assert_allclose(trace.u[[0, 2]], np.ones((2, 2)), atol=1e-6)
    np.testing.assert_array_equal(trace.u[[1, 3]], starts[[1, 3]])
    assert trace.reasons[1] == trace.reasons[3] == _lm.START_FAILED
    assert trace.converged[[0, 2]].all() and not trace.converged[[1, 3]].any()
    assert trace.feasible.tolist() == [True, False, True, False]


def test_gn_decrement_and_step_of_a_non_finite_model_do_not_raise():
    h = np.stack([np.eye(2), np.full((2, 2), np.nan), np.where(np.eye(2) > 0, np.inf, 0.0)])
    g = np.array([[1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    dec = _lm.gn_decrement(h, g, np.array([2.0, 1.0, 1.0]))
    assert dec[0] == pytest.approx(0.5) and np.isnan(dec[1:]).all()
    # No Gauss-Newton model: not below any tolerance, so never "converged" on it.
    assert not np.any(dec[1:] < 1.0)
    dec = _lm.gn_decrement(h[:1], g[:1], np.array([np.nan]))
    assert np.isnan(dec).all()
    # The damped step of such a member is zero: its trial is its current point, which
    # does not lower the loss (a rejection).
    d = np.ones((3, 2))
    step = _lm._solve(h, d, np.ones(3), g)
    assert np.all(np.isfinite(step)) and np.all(step[1:] == 0.0) and np.any(step[0] != 0.0)


def test_statistics_refuse_a_non_finite_jacobian_row():
    # One reference of 4 times, all six channels used: a NaN in one Jacobian row (its
    # theta at the third time) raises `NonFiniteError` naming the reference and channel,
    # before anything reaches LAPACK; the same point without it has statistics.
    ref = types.SimpleNamespace(name="push", ts=np.arange(4.0), weight=1.0, mask=np.ones((4, 6)))
    rng = np.random.default_rng(0)
    jac, res = rng.standard_normal((24, 2)), 0.01 * rng.standard_normal(24)
    args = ([ref], [24.0], "l2", 0.1, np.array([1.0, 2.0]), ["a", "b"])
    stats = _statistics.statistics(jac, res, *args)
    assert all(e is not None and math.isfinite(e) for e in stats.errors)
    jac[2 * 6 + 2, 1] = np.nan
    with pytest.raises(_statistics.NonFiniteError, match=r"1 residual row.*push\.theta"):
        _statistics.statistics(jac, res, *args)
    assert issubclass(_statistics.NonFiniteError, mj.SimulationError)


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_lm_robust_losses_decrease_and_converge(loss):
    # Line fit with one gross outlier: the robust fit stays near the clean line.
    t = np.linspace(0, 1, 21)
    data = 2 * t + 1
    data[10] += 50.0

    def line(u):
        res = u[:, :1] * t + u[:, 1:] - data
        jac = np.stack([np.broadcast_to(t, res.shape), np.ones_like(res)], axis=2)
        return _lm.Evaluation(res, jac, [res[:, None]], np.ones(len(u), bool), jac)

    objective = _lm.LeastSquares(np.ones(t.size), loss, 0.5)
    trace = _lm.levenberg_marquardt(line, np.zeros((1, 2)), objective, 200, Convergence(),
                                    QuietProgressMeter())  # fmt: skip
    assert trace.converged[0]
    np.testing.assert_allclose(trace.u[0], [2.0, 1.0], atol=0.2 if loss == "huber" else 0.02)
    assert np.all(np.diff(trace.history[0]) <= 0)


def test_initial_damping_relative_to_the_scaling_takes_gauss_newton_steps():
    """On a loss of large scale (a profile's chi2 is about 1e7 times the fit's loss) the
    default initial lambda, ``TAU max diag(H)``, damps the first steps by that scale;
    ``damping=TAU`` (relative to ``D = diag(H)``) takes nearly Gauss-Newton steps from a
    point near the optimum, as a profile's grid point is."""
    t = np.linspace(0, 1, 21)
    data = 3e3 * (2 * t + 1 + 0.01 * np.sin(7 * t))

    def line(u):
        res = 3e3 * (u[:, :1] * t + u[:, 1:]) - data
        jac = 3e3 * np.stack([np.broadcast_to(t, res.shape), np.ones_like(res)], axis=2)
        return _lm.Evaluation(res, jac, [res[:, None]], np.ones(len(u), bool), jac)

    objective = _lm.LeastSquares(np.ones(t.size))
    start = np.array([[1.9, 1.1]])
    rule = Convergence(ftol=1e-10)
    default = _lm.levenberg_marquardt(line, start, objective, 100, rule, QuietProgressMeter())
    small = _lm.levenberg_marquardt(line, start, objective, 100, rule, QuietProgressMeter(),
                                    damping=_lm.TAU)  # fmt: skip
    exact = np.linalg.lstsq(np.stack([t, np.ones_like(t)], 1), data / 3e3, rcond=None)[0]
    for trace in (default, small):
        assert trace.converged[0], trace.reasons
        np.testing.assert_allclose(trace.u[0], exact, rtol=1e-6)
    assert small.iterations <= 3 < 10 <= default.iterations, (small.iterations, default.iterations)


def test_profile_interval_of_a_parabola_is_the_wald_interval():
    # delta chi2 = (log p - log p0)^2 / s^2: the 95 % interval is p0 exp(+-1.96 s).
    p0, s = 3.0, 0.2
    values = _profile.grid(p0, s, 0.0, math.inf, 41)
    assert np.any(values == p0) and np.all(np.diff(values) > 0)
    delta = (np.log(values / p0) / s) ** 2
    lo, hi = _profile.interval(values, delta, p0)
    expected = p0 * np.exp(np.array([-1, 1]) * math.sqrt(_profile.CHI2_95) * s)
    np.testing.assert_allclose([lo, hi], expected, rtol=1e-12)
    # A profile that never rises past the threshold on one side is open there.
    lo, hi = _profile.interval(values, np.where(values > p0, 0.5, delta), p0)
    assert hi is None and lo == pytest.approx(expected[0], rel=1e-12)
    # Measured from the profile's own minimum, not the fit: the same parabola centred at
    # p1, read with the fit at p0 (where delta is 2.1), gives p1's interval.
    p1 = p0 * math.exp(math.sqrt(2.1) * s)
    values = np.sort(np.append(p0 * np.exp(np.linspace(-6 * s, 6 * s, 121)), p0))
    delta = (np.log(values / p0) / s) ** 2
    delta1 = (np.log(values / p1) / s) ** 2
    delta1 -= delta1.min()
    lo, hi = _profile.interval(values, delta1, p0)
    assert lo < p0 < p1 < hi
    np.testing.assert_allclose(
        [lo, hi], p1 * np.exp(np.array([-1, 1]) * math.sqrt(_profile.CHI2_95) * s), rtol=2e-3
    )
    # The fit inside (delta 2) but cut off by a bump (5) from the profile's minimum (0),
    # as found on calibration/all_gains.toml: the interval spans both regions, where
    # reading outward from the fit stopped at the bump.
    x = np.log(values / p0) / s
    two = np.select([np.abs(x) <= 1, (x > 1) & (x < 2), (x >= 2) & (x <= 4)], [2.0, 5.0, 0.0], 10.0)
    lo2, hi2 = _profile.interval(values, two, p0)
    assert p0 * math.exp(-1.1 * s) < lo2 < p0 * math.exp(-s)
    assert p0 * math.exp(3.9 * s) < hi2 < p0 * math.exp(4.1 * s)  # x = 4 is on the grid


def test_grid_respects_bounds():
    values = _profile.grid(99.0, None, 10.0, 100.0, 9)
    assert values.min() > 10.0 and values.max() < 100.0 and 99.0 in values


def test_grid_stays_within_the_plausible_range():
    # +-3 standard errors of a gain with relative error 2.4 span a factor 1,000 either
    # way; the grid stops at the plausible range (30 by default, or the study's).
    values = _profile.grid(50.0, 2.4, 0.0, math.inf, 9)
    assert values.min() == pytest.approx(50.0 / _profile.PROFILE_RANGE)
    assert values.max() == pytest.approx(50.0 * _profile.PROFILE_RANGE)
    assert _profile.PROFILE_RANGE == 30.0
    values = _profile.grid(50.0, None, 0.0, math.inf, 9, max_factor=5.0)
    assert values.min() == pytest.approx(10.0) and values.max() == pytest.approx(250.0)
    # A well-determined parameter keeps its +-3 sd grid.
    values = _profile.grid(50.0, 0.01, 0.0, math.inf, 9)
    assert values.max() == pytest.approx(50.0 * math.exp(0.03))


def test_profile_marks_infeasible_grid_points():
    # Grid points whose run failed have no chi2: marked, left out of the interval, and
    # the explored range is that of the points that were solved.
    values = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    chi2 = np.array([np.nan, 10.0, 0.0, 10.0, 7457.0])
    ok = np.array([False, True, True, True, False])
    pr = _profile.summarise("k", values, chi2, ok, 3.0, 0.1, 0.0)
    assert pr["infeasible"] == [1.0, 5.0] and pr["explored"] == [2.0, 4.0]
    assert pr["delta_chi2"][0] is None and pr["delta_chi2"][-1] is None
    assert pr["bounded"]


def test_optima_of_equal_loss_are_told_apart_by_the_gauss_newton_model():
    values = np.array([1.0, 1.0, 1.0])
    u = np.array([[0.0], [3.0], [0.01]])
    h = np.full((3, 1, 1), 10.0)  # a 1 % rise of the loss at |du| = 0.03
    found = _multistart.optima(values, np.ones(3, bool), np.ones(3, bool), u, ["a"], u, h)
    assert [o["members"] for o in found] == [[0, 2], [1]]


def test_optima_grouping():
    values = np.array([1.0, 1.0005, 5.0, 5.001, np.inf, 1.0001])
    ok = np.array([True, True, True, True, False, True])
    conv = np.array([True, True, True, False, False, True])
    params = np.arange(12.0).reshape(6, 2)
    found = _multistart.optima(values, ok, conv, params, ["a", "b"])
    assert [o["starts"] for o in found] == [3, 2]
    assert found[0]["members"] == [0, 5, 1] and found[1]["converged"] == 1


def test_starting_points_cover_the_bounds():
    comps = [mj._calibrate._parameters.Component("a", "a", None, 5.0, lo=1.0, hi=100.0),
             mj._calibrate._parameters.Component("b", "b", None, 2.0)]  # fmt: skip
    pts = _multistart.starting_points(comps, np.array([5.0, 2.0]), 400, 10.0, seed=1)
    assert pts[0].tolist() == [5.0, 2.0]
    a, b = np.log(pts[1:, 0]), np.log(pts[1:, 1])
    assert a.min() > 0 and a.max() < math.log(100)
    # log-uniform: the quartiles of log a are near those of U(0, log 100)
    np.testing.assert_allclose(np.quantile(a, [0.25, 0.75]), [0.25 * 4.605, 0.75 * 4.605], atol=0.4)
    assert b.min() >= math.log(0.2) - 1e-12 and b.max() <= math.log(20) + 1e-12


# --------------------------------------------------------------------------------------
# A model fit with two minima
# --------------------------------------------------------------------------------------

PUSH = {"drive": {"thrust": 20.0, "lateral": 0.05, "torque": 0.02, "duration": 4.0},
        "soil": {"model": "constant", "k1": 10.0, "k2": 5.0}}  # fmt: skip


def _push(cx):
    return {**PUSH, "damping": {"cx": cx, "cy": 10.0, "ctheta": 100.0}}


def test_multistart_finds_both_minima():
    # Two logs of one push that disagree about the axial damping (C_x = 4 and 40 kg/s):
    # with Cauchy's redescending loss each log's value is a minimum (the other log's
    # residuals are discounted there). From 6 starts in [1, 200] both are found.
    refs = []
    for cx in (4.0, 40.0):
        run = mj.load_run(_push(cx))
        ts = np.linspace(0.0, 4.0, 21)[1:]
        out = mj.outputs(run.model, mj.simulate(run.model, ts, run.solver))
        data = {"t": ts, "x": np.asarray(out["x"])}
        refs.append(mj.Reference(_push(10.0), data, name=f"cx{cx:g}", scales={"x": 0.01}))
    bounds = {"damping.cx": [1.0, 200.0]}
    r = mj.calibrate(refs, ["damping.cx"], robust=mj.Robust("cauchy", scale=0.05),
                     multistart=mj.MultiStart(starts=6), bounds=bounds, progress=False,
                     profile=None)  # fmt: skip
    ms = r.multistart
    assert ms["starts"] == 6 and ms["failed"] == 0 and len(ms["optima"]) >= 2
    found = [o["parameters"]["damping.cx"] for o in ms["optima"]]
    # Both minima, of equal loss (the two logs are equally weighted), the best two.
    assert sorted(found[:2]) == pytest.approx([4.0, 40.0], rel=0.01), found
    assert ms["optima"][1]["loss"] <= ms["optima"][0]["loss"] * (1 + 1e-3)
    assert sum(o["starts"] for o in ms["optima"]) == 6
    assert ms["reached_best"] == ms["optima"][0]["starts"] >= 1
    assert r.values[0] == pytest.approx(ms["optima"][0]["parameters"]["damping.cx"])


def test_sensor_time_offset_and_bias_are_recovered():
    # A push log whose clock runs 0.15 s behind (data at t show the run at t + 0.15 s)
    # and whose x sensor reads 2 mm high; noise 0.5 % of each channel's spread. Fitting
    # C_x with the log's offset and x bias recovers all three within 3 standard errors,
    # and the report names them.
    truth = _push(10.0)
    run = mj.load_run(truth)
    delay, bias = 0.15, 2e-3
    ts = np.linspace(0.2, 4.0, 39)
    out = mj.outputs(run.model, mj.simulate(run.model, ts + delay, run.solver))
    rng = np.random.default_rng(7)
    data = {"t": ts}
    for c in ("x", "y", "theta"):
        clean = np.asarray(out[c])
        data[c] = clean + 0.005 * np.std(clean) * rng.standard_normal(ts.size)
    data["x"] = data["x"] + bias
    ref = mj.Reference(_push(20.0), data, name="log", offset=[-0.5, 0.5], bias=["x"])
    r = mj.calibrate([ref], ["damping.cx"], progress=False, profile=None)
    assert r.converged, r.stop_reason
    assert r.names == ["damping.cx", "log.offset", "log.bias.x"]
    fitted = dict(zip(r.names, zip(r.values, r.errors, strict=True), strict=True))
    for name, value in [("damping.cx", 10.0), ("log.offset", delay), ("log.bias.x", bias)]:
        v, e = fitted[name]
        assert e is not None and abs(v - value) < 3 * e, (name, v, e, value)
    assert r.sensor["log"]["offset"]["unit"] == "s"
    assert r.sensor["log"]["bias"]["x"]["value"] == pytest.approx(fitted["log.bias.x"][0])


def test_sensor_options_are_checked():
    data = {"t": np.linspace(0.2, 4.0, 20), "x": np.linspace(0.0, 1.0, 20)}
    with pytest.raises(mj.ConfigError, match=r"reference r: bias: 'P' is not a fitted channel"):
        mj.build_problem([mj.Reference(_push(20.0), data, name="r", bias=["P"])], ["damping.cx"])
    with pytest.raises(mj.ConfigError, match=r"offset must be true, false or \[lower, upper\]"):
        mj.build_problem([mj.Reference(_push(20.0), data, name="r", offset=[0.1, 0.2])],
                         ["damping.cx"])  # fmt: skip
    problem = mj.build_problem([mj.Reference(_push(20.0), data, name="r", offset=[-0.5, 0.3])],
                               ["damping.cx"], bounds={"r.offset": [-0.1, 0.2]})  # fmt: skip
    (offset,) = [c for c in problem.free if c.kind == "offset"]
    assert (offset.lo, offset.hi, problem.objective.kinds[1]) == (-0.1, 0.2, "logistic")


def _rosenbrock_scalar(n):
    """The n-dimensional Rosenbrock function (minimum 0 at all ones), plus 1 so that the
    relative convergence rule has a nonzero loss to compare with."""

    def evaluate(u):
        u = np.asarray(u, float)
        value = 1.0 + np.sum(100 * (u[1:] - u[:-1] ** 2) ** 2 + (1 - u[:-1]) ** 2)
        grad = np.zeros_like(u)
        grad[:-1] = -400 * u[:-1] * (u[1:] - u[:-1] ** 2) - 2 * (1 - u[:-1])
        grad[1:] += 200 * (u[1:] - u[:-1] ** 2)
        return float(value), grad, True

    return evaluate


@pytest.mark.parametrize("n", [2, 6])
def test_lbfgs_wolfe_search_converges_on_rosenbrock(n):
    """L-BFGS with the strong-Wolfe line search reaches the minimum of Rosenbrock's
    function from the classic start, and says it converged; every accepted step keeps the
    curvature pair positive (the search's curvature condition)."""
    from mole_jax._calibrate._convergence import Convergence
    from mole_jax._calibrate._optimisers import LBFGSStepper, Point, optimise
    from mole_jax._progress import QuietProgressMeter

    evaluate = _rosenbrock_scalar(n)
    u0 = np.tile([-1.2, 1.0], n)[:n]
    value, grad, _ = evaluate(u0)
    rule = Convergence(ftol=1e-14, gtol=1e-10)
    fit = optimise(LBFGSStepper(evaluate, rule), Point(u0, value, grad), 500, rule,
                   QuietProgressMeter())  # fmt: skip
    assert fit.converged, fit.reason
    np.testing.assert_allclose(fit.point.u, np.ones(n), atol=1e-5)
    assert fit.point.value == pytest.approx(1.0, abs=1e-10)
    assert fit.steps < 100, fit.steps


def test_wolfe_search_satisfies_both_conditions_and_survives_failed_runs():
    """On a quadratic with failing runs beyond a wall, the search comes back inside the
    wall and returns a point meeting the strong Wolfe conditions."""
    from mole_jax._calibrate._optimisers import WOLFE_C1, WOLFE_C2, Point, _WolfeSearch

    def evaluate(u):
        if u[0] > 3.0:  # beyond the wall the run fails
            return np.nan, np.full(1, np.nan), False
        return float((u[0] - 2.0) ** 2 + 1.0), np.array([2 * (u[0] - 2.0)]), True

    start = Point(np.zeros(1), *evaluate(np.zeros(1))[:2])
    d = start.grad / np.linalg.norm(start.grad)  # g.d > 0: the step u - eta d goes to +u
    dphi0 = -float(start.grad @ d)
    found = _WolfeSearch(evaluate, start, d, dphi0).run(8.0)
    eta = float((start.u - found.u)[0] / d[0])
    assert found.value <= start.value + WOLFE_C1 * eta * dphi0
    assert abs(float(found.grad @ d)) <= WOLFE_C2 * abs(dphi0)
    assert found.u[0] <= 3.0
