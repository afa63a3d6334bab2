"""`calibrate`: check the options, build the problem, run the optimiser (from one start
or many), compute the statistics, find outliers, profile poorly determined parameters,
assemble the result. Everything after the fit is a secondary analysis, isolated from the
fit and from the others (`_Failures`): one that fails is named in ``analysis_errors``
with its reason, and the rest is returned."""

import dataclasses
import math
import pathlib
import time
import traceback
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np

from .._progress import AbstractProgressMeter, QuietProgressMeter, progress_meter
from .._simulate import SimulationError
from ._checks import check_integer, check_positive
from ._convergence import confirm
from ._lm import (
    Evaluation,
    LeastSquares,
    evaluate_one_at_a_time,
    gn_decrement,
    levenberg_marquardt,
)
from ._multistart import starting_points
from ._optimisers import Fit, Point, gradient_source, make_optimiser, optimise
from ._options import (
    LBFGS,
    OPTIMIZERS,
    Adam,
    LevenbergMarquardt,
    MultiStart,
    OptionError,
    ProfileLikelihood,
    Robust,
    check_option,
)
from ._outliers import EFFICIENCY_CONSTANT, OUTLIER_THRESHOLD, find_outliers, robust_sigma
from ._problem import CalibrationProblem, build_problem
from ._profile import (
    poorly_determined,
    profile_warnings,
    profiled_names,
    run_profiles,
)
from ._references import Reference
from ._result import CalibrationResult
from ._result_build import (
    delta_report,
    fit_result,
    fit_settings,
    multistart_report,
    outlier_warnings,
    sensor_report,
)
from ._statistics import Statistics, bound_warnings, statistics

Solver = LevenbergMarquardt | LBFGS | Adam
#: Multi-start fits of up to this many starts evaluate them one at a time on the program
#: of one point; more starts compile the program of their batch.
ONE_POINT_STARTS = 16


def calibrate(
    references: Sequence[Reference],
    parameters: Sequence[str],
    *,
    solver: Solver = LevenbergMarquardt(),  # noqa: B008 (immutable)
    robust: Robust | None = None,
    multistart: MultiStart | None = None,
    profile: ProfileLikelihood | None = ProfileLikelihood(),  # noqa: B008 (immutable)
    transform: str | dict = "log",
    bounds: dict | None = None,
    frozen: Sequence[str] = (),
    outlier_threshold: float = OUTLIER_THRESHOLD,
    checkpoints: int | None = None,
    progress: bool | AbstractProgressMeter | Callable = True,
    on_fit: Callable[[CalibrationResult], None] | None = None,
) -> CalibrationResult:
    """Fit `parameters` (dotted keys, `FITTABLE`) to `references` jointly.

    **Arguments:**

    - `references`: `Reference` objects (each its own run configuration and data).
    - `parameters`: keys; a list key fits every component, ``"control.kp[1]"`` one.
    - `solver`: the optimiser, with its step budget and convergence rule:
      `LevenbergMarquardt` (default: on the forward-mode Jacobian, `_lm`), `LBFGS` or
      `Adam` (on the same program's gradient, or the reverse-mode one: their
      `gradient`).
    - `robust`: a `Robust` loss (Huber's or Cauchy's, its ``delta`` given or estimated
      from the residuals by refits); None: least squares.
    - `multistart`: fit from several starting points at once (`MultiStart`; the first
      is the configured one); needs `LevenbergMarquardt`.
    - `profile`: profile likelihoods (`ProfileLikelihood`; default: of the poorly
      determined parameters); None: none.
    - `transform`: ``"log"`` or ``"softplus"``, or a dict by key.
    - `bounds`: ``{key: [lower, upper]}`` (natural units; upper may be ``inf``).
    - `frozen`: keys or components held at their starting value.
    - `outlier_threshold`: samples whose residual exceeds this many robust standard
      deviations are reported (`_outliers`).
    - `checkpoints`: ``diffrax.RecursiveCheckpointAdjoint(checkpoints=...)`` of the
      reverse-mode gradient (`LBFGS`, `Adam` with ``gradient="reverse"``).
    - `progress`: True (a text meter on stderr), False (quiet), an
      `AbstractProgressMeter`, or a callable ``f(step, loss, max |dL/du|)`` called after
      each accepted step.
    - `on_fit`: called with the result of the fit and its statistics before the
      profiles run (only where some will), their names in ``profiles_pending`` (the
      command writes ``fit.json`` from it first). An exception it raises is recorded
      (``analysis_errors["on_fit"]``) and the profiles still run.

    Raises `ConfigError` on bad input (before any compilation) and `SimulationError` if
    the run fails at the starting values. Once there is a fit, nothing after it raises:
    a secondary analysis that fails (the statistics, outliers, multi-start bookkeeping,
    a profile, the sensor report) is left out, with its name and reason in
    ``analysis_errors`` and in the warnings, and everything else is returned.
    """
    start_time = time.perf_counter()
    opts = _Options(solver, robust, multistart, profile, outlier_threshold, checkpoints)
    _check_options(opts)
    problem = build_problem(
        references,
        parameters,
        robust=robust,
        transform=transform,
        bounds=bounds,
        frozen=frozen,
        checkpoints=checkpoints,
    )
    profiled = profiled_names(profile, problem)
    meter, callback = _meter(progress)
    failures = _Failures(meter)
    if isinstance(solver, LevenbergMarquardt):
        found = _fit_lm(problem, solver, robust, multistart, meter, callback, failures)
    else:
        found = _fit_gradient(problem, solver, meter, callback)
    times = [start_time, time.perf_counter()]
    stats, outliers, verdict = _analyse(problem, found, outlier_threshold, meter, failures)
    times.append(time.perf_counter())
    if "statistics" in failures.errors and profiled:
        failures.skip("profiles", "not run: they need the statistics, which failed")
        profiled = []
    elif profiled == "poor":
        profiled = poorly_determined(problem, stats)
    if profiled and on_fit is not None:
        failures.run(
            "on_fit",
            lambda: on_fit(
                _assemble(
                    problem,
                    parameters,
                    opts,
                    found,
                    stats,
                    outliers,
                    verdict,
                    [],
                    failures,
                    times,
                    pending=profiled,
                )
            ),
        )
        # Its time is its own phase, not the profiles'.
        times.append(time.perf_counter())
    u_fit = found.fit.point.u
    profiles = run_profiles(
        problem,
        found.final,
        u_fit,
        problem.to_natural(u_fit),
        stats,
        profiled,
        profile,
        solver,
        meter,
        failures,
    )
    times.append(time.perf_counter())
    return _assemble(
        problem, parameters, opts, found, stats, outliers, verdict, profiles, failures, times
    )


class _Options(NamedTuple):
    """`calibrate`'s option objects and numbers, as given."""

    solver: Solver
    robust: Robust | None
    multistart: MultiStart | None
    profile: ProfileLikelihood | None
    outlier_threshold: float
    checkpoints: int | None


def _assemble(
    problem,
    parameters,
    opts: _Options,
    found,
    stats,
    outliers,
    verdict,
    profiles,
    failures,
    times,
    pending=(),
) -> CalibrationResult:
    """The result: warnings of every part, settings, the analyses and the phases' wall
    times (`_phases`)."""
    converged, overturned = verdict
    p_fit = problem.to_natural(found.fit.point.u)
    warnings = [
        *problem.warnings,
        *found.fit.warnings,
        *stats.warnings,
        *overturned,
        *bound_warnings(problem.free, p_fit),
        *outlier_warnings(outliers, opts.robust is not None, opts.outlier_threshold),
        *profile_warnings(profiles),
    ]
    settings = fit_settings(problem, opts, found.lsq)
    if opts.robust is not None and opts.robust.scale is None:
        settings["robust_delta"] = delta_report(problem, found.lsq.delta)
    extras = {
        "outliers": outliers,
        "jump_samples": [{"reference": r.name, **e} for r in problem.refs for e in r.jump_samples],
        "multistart": found.multistart,
        "profiles": profiles,
        "profiles_pending": list(pending),
        "sensor": failures.run("sensor", lambda: sensor_report(problem, p_fit, stats)) or {},
        "analysis_errors": dict(failures.errors),
        "phase_wall_s": _phases(times, pending),
    }
    return fit_result(
        problem,
        parameters,
        found,
        stats,
        p_fit,
        converged=converged,
        warnings=warnings + failures.warnings(),
        settings=settings,
        wall_time_s=time.perf_counter() - times[0],
        extras=extras,
    )


def _phases(times, pending) -> dict:
    """Seconds per phase from ``times`` (start, fit done, statistics done, then either
    profiles done, or ``on_fit`` done and profiles done; none after the statistics in
    the result handed to ``on_fit``, whose profiles are ``pending``)."""
    names = ["fit", "statistics"]
    if not pending:
        names += ["on_fit", "profiles"] if len(times) == 5 else ["profiles"]
    return dict(zip(names, np.diff(times).tolist(), strict=True))


class _Found(NamedTuple):
    """What the optimiser found: the fit, the evaluations (residuals and Jacobian) at its
    start and its end, the objective it ended with, the program calls, and the
    multi-start report (None without one, or if it failed)."""

    fit: Fit
    start: Evaluation
    final: Evaluation
    lsq: LeastSquares
    evaluations: int
    multistart: dict | None = None


def _describe(problem: CalibrationProblem) -> str:
    return f"({len(problem.refs)} reference(s), {len(problem.free)} parameter(s))"


def _fit_lm(
    problem, solver: LevenbergMarquardt, robust, multistart, meter, callback, failures
) -> _Found:
    """The Levenberg-Marquardt fit, from one start or `multistart`'s."""
    starts, spread, seed = (
        (multistart.starts, multistart.spread, multistart.seed)
        if multistart is not None
        else (1, 10.0, 0)
    )
    p_starts = starting_points(problem.free, problem.p0, starts, spread, seed)
    u_starts = np.stack([problem.to_transformed(p) for p in p_starts])
    # A few starts run one after another on the program of one point (which the
    # profiles use too) rather than compiling a program for their batch: its first
    # compile costs several times the one-point program's, and a batch runs as long as
    # its slowest member.
    one_by_one = 1 < starts <= ONE_POINT_STARTS
    how = f"; its {starts} starts one at a time on it" if one_by_one else ""
    with meter.phase(f"compiling the residuals and their Jacobian {_describe(problem)}{how}"):
        first = (
            evaluate_one_at_a_time(problem.evaluate, u_starts)
            if one_by_one
            else problem.evaluate(u_starts)
        )
    _check_start(bool(first.ok[0]))
    lsq = _least_squares(problem, robust)
    trace, lsq, earlier = _lm_fits(
        problem, u_starts, first, lsq, robust, solver, meter, callback, one_by_one
    )
    best = _best(trace) if starts > 1 else 0
    fit = _lm_fit(trace, best, solver.steps, earlier)
    evaluations = sum(t.evaluations for t in (*earlier, trace)) + 1
    report = None
    if starts > 1:
        report = failures.run(
            "multistart", lambda: multistart_report(problem, trace, p_starts, best, lsq)
        )
    return _Found(fit, first.member(0), trace.evaluation.member(best), lsq, evaluations, report)


def _fit_gradient(problem, solver: LBFGS | Adam, meter, callback) -> _Found:
    """The L-BFGS or Adam fit on the compiled loss and gradient, then the Jacobian at its
    start and end for the statistics."""
    source, hessian = gradient_source(solver, problem)
    evaluate = _Counted(source)
    with meter.phase(f"compiling the loss and its gradient {_describe(problem)}"):
        value, grad, good = evaluate(problem.u0)
    _check_start(good)
    opt = make_optimiser(solver, evaluate, hessian)
    fit = optimise(
        opt,
        Point(problem.u0.copy(), value, grad),
        solver.steps,
        solver.convergence,
        meter,
        callback,
    )
    with meter.phase("Gauss-Newton statistics (forward-mode Jacobian through the solve)"):
        # Two calls of one point each: the program a Levenberg-Marquardt fit uses.
        start, final = problem.evaluate(problem.u0), problem.evaluate(fit.point.u)
    o = problem.objective
    lsq = LeastSquares(problem.row_weights(), o.loss, float(o.delta))
    return _Found(fit, start, final, lsq, evaluate.calls)


def _least_squares(problem, robust: Robust | None) -> LeastSquares:
    """The first fit's objective: least squares, or `robust`'s loss with its given
    scale (an estimated one starts from least squares, `_lm_fits`)."""
    if robust is None or robust.scale is None:
        return LeastSquares(problem.row_weights())
    return LeastSquares(problem.row_weights(), robust.loss, robust.scale)


def _analyse(problem, found: _Found, threshold, meter, failures):
    """The statistics and outliers at the fit, each isolated; and the verdict, checked
    against the Gauss-Newton decrement (`confirm`: converged, and the warning if it was
    overturned)."""
    final, lsq = found.final, found.lsq
    p_fit = problem.to_natural(found.fit.point.u)
    res, preds = final.res[0], [x[0] for x in final.preds]
    with meter.phase("statistics (Gauss-Newton covariance, identifiability) and outliers"):
        stats = failures.run("statistics", lambda: _fit_statistics(problem, final, lsq, p_fit))
        outliers = (
            failures.run("outliers", lambda: find_outliers(res, preds, problem.refs, threshold))
            or []
        )
    if stats is None:
        stats = _no_statistics(len(problem.names))
    return stats, outliers, confirm(found.fit.converged, found.fit.reason, stats.decrement)


def _lm_fits(problem, u_starts, first, lsq, robust, solver, meter, callback, one_by_one=False):
    """The Levenberg-Marquardt fit(s); with an estimated `Robust` scale, refits with the
    robust loss whose delta follows the residuals' MAD until it settles (`_outliers`).
    ``one_by_one``: the members are evaluated one at a time on the program of one point.
    Returns the trace, the objective of the last fit and the traces of the rounds before
    the last (the least-squares fit and earlier refits)."""
    steps, rule = solver.steps, solver.convergence
    single = problem.evaluate if one_by_one else None
    trace = levenberg_marquardt(
        problem.evaluate,
        u_starts,
        lsq,
        steps,
        rule,
        meter,
        first=first,
        callback=callback,
        single=single,
        one_at_a_time=one_by_one,
    )
    if robust is None or robust.scale is not None:
        return trace, lsq, []
    earlier = []
    kind = robust.loss
    delta = None
    for _ in range(4):
        best = _best(trace)
        sigma = robust_sigma(trace.evaluation.res[best], problem.refs)
        new = EFFICIENCY_CONSTANT[kind] * sigma
        if delta is not None and np.all(np.abs(new - delta) <= 0.1 * delta):
            break
        delta = new
        lsq = dataclasses.replace(lsq, loss=kind, delta=delta)
        earlier.append(trace)
        trace = levenberg_marquardt(
            problem.evaluate,
            trace.u,
            lsq,
            steps,
            rule,
            meter,
            label="optimising (robust refit)",
            first=trace.evaluation,
            callback=callback,
            single=single,
            one_at_a_time=one_by_one,
        )
    return trace, lsq, earlier


def _check_options(opts: _Options) -> None:
    """The option objects' types, and which need `LevenbergMarquardt`."""
    solver, robust, multistart, profile, outlier_threshold, checkpoints = opts
    check_option("solver", solver, list(OPTIMIZERS.values()), optional=False)
    check_option("robust", robust, [Robust], optional=True)
    check_option("multistart", multistart, [MultiStart], optional=True)
    check_option("profile", profile, [ProfileLikelihood], optional=True)
    check_positive("outlier_threshold", outlier_threshold, finite=True)
    if checkpoints is not None:
        check_integer("checkpoints", checkpoints, minimum=1)
    if isinstance(solver, LevenbergMarquardt):
        return
    name = type(solver).__name__
    if robust is not None and robust.scale is None:
        raise OptionError(
            "Robust",
            "scale",
            "None (estimated by refits) needs solver = "
            f"LevenbergMarquardt(...), got {name}; give a scale",
        )
    if multistart is not None and multistart.starts > 1:
        raise OptionError(
            "MultiStart", "starts", f"> 1 needs solver = LevenbergMarquardt(...), got {name}"
        )


def _best(trace) -> int:
    ok = trace.feasible & trace.evaluation.ok & np.isfinite(trace.value)
    return int(np.argmin(np.where(ok, trace.value, np.inf)))


class _Failures:
    """The secondary analyses of a fit, each run isolated: one that raises is recorded
    (name -> reason: ``analysis_errors``), announced on the meter, and its result left
    out, so that the fit and the other analyses are still reported."""

    def __init__(self, meter: AbstractProgressMeter):
        self.meter, self.errors = meter, {}

    def run(self, name: str, fn: Callable):
        """``fn()``, or None (recorded) if it raises."""
        try:
            return fn()
        except Exception as e:  # noqa: BLE001 (any failure of an analysis is reported)
            self.skip(name, failure_reason(e))
            return None

    def skip(self, name: str, reason: str) -> None:
        self.errors[name] = reason
        self.meter.message(
            f"warning: {name} failed ({reason}); the fit and the other results are kept"
        )

    def warnings(self) -> list[str]:
        return [
            f"{name} failed, and is not in this result: {reason} (analysis_errors)"
            for name, reason in self.errors.items()
        ]


def failure_reason(e: BaseException) -> str:
    """One line: the exception's type, its message's first line, and where it was
    raised (the innermost frame)."""
    text = str(e).strip().splitlines()
    message = text[0] if text else ""
    frames = traceback.extract_tb(e.__traceback__)
    where = ""
    if frames:
        f = frames[-1]
        module = pathlib.Path(f.filename).stem
        where = f" (in {module}.{f.name})"
    return f"{type(e).__name__}: {message[:300]}{where}"


def _fit_statistics(problem, final: Evaluation, lsq: LeastSquares, p_fit) -> Statistics:
    """The statistics at the fit, with the Gauss-Newton decrement in ``u``: whether a
    Gauss-Newton step could still lower the loss, within the bounds (in ``u`` a
    parameter at a bound has a vanishing column)."""
    if not final.ok[0]:
        raise SimulationError(
            "the run failed (or its residuals or Jacobian are not finite) at the fitted "
            f"values {dict(zip(problem.names, map(float, p_fit), strict=True))}"
        )
    signed = [c.signed for c in problem.free]
    stats = statistics(
        final.jac_log[0],
        final.res[0],
        problem.refs,
        problem.counts,
        lsq.loss,
        lsq.delta,
        p_fit,
        problem.names,
        signed,
    )
    h, g = lsq.model(final.res, final.jac)
    return stats._replace(decrement=float(gn_decrement(h, g, lsq.value(final.res))[0]))


def _no_statistics(n: int) -> Statistics:
    """What stands for failed statistics: no errors, correlations or directions."""
    return Statistics(
        errors=[None] * n,
        correlation=np.full((n, n), np.nan),
        directions=[],
        decrement=math.nan,
        warnings=[],
        relative=[math.inf] * n,
    )


def _check_start(good: bool) -> None:
    if not good:
        raise SimulationError(
            "the run failed at the starting values (solver failure or non-finite state); "
            "check the reference configurations"
        )


def _lm_fit(trace, b: int, steps: int, earlier=()) -> Fit:
    """Member ``b`` of a Levenberg-Marquardt trace as the optimisers' `Fit`. With the
    ``earlier`` rounds of a robust fit, the history runs through all of them (the
    least-squares fit, then each refit: the loss function changes where a round starts)
    and the steps count them all."""
    converged, reason = bool(trace.converged[b]), trace.reasons[b]
    warnings = list(trace.warnings)
    if not converged and steps:
        warnings.append(
            f"the fit did not converge ({reason}, {trace.iterations} iterations); the values "
            "and errors below are at the last step"
        )
    point = Point(trace.u[b], float(trace.value[b]), None)
    history = [v for t in earlier for v in t.history[b]] + list(trace.history[b])
    taken = sum(len(t.history[b]) - 1 for t in (*earlier, trace))
    return Fit(point, history, converged, reason, taken, warnings)


def _meter(progress) -> tuple[AbstractProgressMeter, Callable | None]:
    """The progress meter, and the per-step callback where `progress` is one."""
    if isinstance(progress, AbstractProgressMeter):
        return progress, None
    if callable(progress):
        return QuietProgressMeter(), progress
    return progress_meter(quiet=not progress), None


class _Counted:
    """``fn``, counting its calls (the fit's evaluations of the loss and gradient)."""

    def __init__(self, fn: Callable):
        self.fn, self.calls = fn, 0

    def __call__(self, u):
        self.calls += 1
        return self.fn(u)
