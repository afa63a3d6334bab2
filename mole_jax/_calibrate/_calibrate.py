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

import numpy as np

from .._errors import ConfigError
from .._progress import AbstractProgressMeter, QuietProgressMeter, progress_meter
from .._simulate import SimulationError
from ._checks import check_choice, check_integer, check_positive
from ._convergence import Convergence, confirm
from ._lm import (
    Evaluation,
    LeastSquares,
    evaluate_one_at_a_time,
    gn_decrement,
    levenberg_marquardt,
)
from ._multistart import optima, starting_points
from ._optimisers import (
    DEFAULT_LEARNING_RATE,
    OPTIMIZERS,
    SCHEDULES,
    Fit,
    Point,
    make_optimiser,
    optimise,
)
from ._outliers import EFFICIENCY_CONSTANT, OUTLIER_THRESHOLD, find_outliers, robust_sigma
from ._parameters import by_key, parse_key
from ._problem import LOSSES, CalibrationProblem, build_problem
from ._profile import (
    PROFILE_RANGE,
    grid as profile_grid,
    summarise as summarise_profile,
)
from ._references import CHANNEL_UNITS, CHANNELS, Reference
from ._result import CalibrationResult
from ._statistics import (
    RELATIVE_ERROR_WARN,
    Statistics,
    bound_warnings,
    residual_sigma,
    rms,
    statistics,
)

#: ``profile`` values that name a rule rather than keys.
PROFILE_RULES = ("poor", "all", "none")


def calibrate(
    references: Sequence[Reference],
    parameters: Sequence[str],
    *,
    optimizer: str = "lm",
    steps: int = 500,
    learning_rate: float | None = None,
    schedule: str = "cosine",
    loss: str = "l2",
    robust_scale: float = 0.1,
    robust: bool = False,
    outlier_threshold: float = OUTLIER_THRESHOLD,
    transform: str | dict = "log",
    bounds: dict | None = None,
    frozen: Sequence[str] = (),
    starts: int = 1,
    start_spread: float = 10.0,
    seed: int = 0,
    profile: str | Sequence[str] = "poor",
    profile_points: int = 9,
    profile_range: float = PROFILE_RANGE,
    ftol: float = 1e-8,
    gtol: float = 1e-6,
    patience: int = 5,
    checkpoints: int | None = None,
    progress: bool | AbstractProgressMeter | Callable = True,
) -> CalibrationResult:
    """Fit `parameters` (dotted keys, `FITTABLE`) to `references` jointly.

    **Arguments:**

    - `references`: `Reference` objects (each its own run configuration and data).
    - `parameters`: keys; a list key fits every component, ``"control.kp[1]"`` one.
    - `optimizer`: ``"lm"`` (default: Levenberg-Marquardt on the forward-mode Jacobian,
      `_lm`), ``"adam"`` or ``"lbfgs"`` (on the reverse-mode gradient).
    - `steps`: the step budget (optimizer iterations; 0 only evaluates the start).
    - `learning_rate`: adam's initial rate in ``u`` (default 0.05); L-BFGS's first trial
      step (default 1); unused by ``"lm"``.
    - `schedule`: adam's decay, ``"cosine"`` (default), ``"exponential"``, ``"constant"``.
    - `loss`: ``"l2"``, ``"huber"`` or ``"cauchy"``; `robust_scale` is ``delta`` in
      channel scales.
    - `robust`: fit with Huber's loss (Cauchy's if `loss` is ``"cauchy"``) whose
      ``delta`` is estimated from the residuals (MAD, `_outliers`), per reference and
      channel; `robust_scale` is then unused. Needs ``"lm"``.
    - `outlier_threshold`: samples whose residual exceeds this many robust standard
      deviations are reported (`_outliers`).
    - `transform`: ``"log"`` or ``"softplus"``, or a dict by key.
    - `bounds`: ``{key: [lower, upper]}`` (natural units; upper may be ``inf``).
    - `frozen`: keys or components held at their starting value.
    - `starts`: fit from this many starting points at once (`_multistart`; the first is
      the configured one), ``start_spread`` the factor around unbounded starts, `seed`
      the draws'. Needs ``"lm"``.
    - `profile`: profile likelihoods (`_profile`) of ``"poor"`` (default: the
      parameters whose relative standard error exceeds 1 or is undetermined),
      ``"all"``, ``"none"``, or a list of keys; `profile_points` grid values each,
      within a factor `profile_range` (default 30) of the fitted value either way.
    - `ftol`, `gtol`, `patience`: convergence criteria (`Convergence`).
    - `checkpoints`: ``diffrax.RecursiveCheckpointAdjoint(checkpoints=...)``.
    - `progress`: True (a text meter on stderr), False (quiet), an
      `AbstractProgressMeter`, or a callable ``f(step, loss, max |dL/du|)`` called after
      each accepted step.

    Raises `ConfigError` on bad input (before any compilation) and `SimulationError` if
    the run fails at the starting values. Once there is a fit, nothing after it raises:
    a secondary analysis that fails (the statistics, outliers, multi-start bookkeeping,
    a profile, the sensor report) is left out, with its name and reason in
    ``analysis_errors`` and in the warnings, and everything else is returned.
    """
    start_time = time.perf_counter()
    _check_options(optimizer, loss, schedule, steps, ftol, gtol, learning_rate, patience)
    _check_extras(optimizer, robust, outlier_threshold, starts, start_spread, seed, profile,
                  profile_points, profile_range)  # fmt: skip
    problem = build_problem(
        references, parameters, loss=loss, robust_scale=robust_scale, transform=transform,
        bounds=bounds, frozen=frozen, checkpoints=checkpoints,
    )  # fmt: skip
    profiled = _profiled_names(profile, problem)
    meter, callback = _meter(progress)
    rule = Convergence(ftol=ftol, gtol=gtol, patience=patience)
    what = f"({len(problem.refs)} reference(s), {len(problem.free)} parameter(s))"
    lsq = LeastSquares(problem.row_weights(), loss, robust_scale)
    multistart = None
    failures = _Failures(meter)
    if optimizer == "lm":
        p_starts = starting_points(problem.free, problem.p0, starts, start_spread, seed)
        u_starts = np.stack([problem.to_transformed(p) for p in p_starts])
        with meter.phase(f"compiling the residuals and their Jacobian {what}"):
            first = problem.evaluate(u_starts)
        _check_start(bool(first.ok[0]))
        trace, lsq, rounds, earlier = _lm_fits(problem, u_starts, first, lsq, robust, steps,
                                               rule, meter, callback)  # fmt: skip
        best = _best(trace) if starts > 1 else 0
        fit = _lm_fit(trace, best, steps, earlier)
        evaluations = sum(t.evaluations for t in (*earlier, trace)) + 1 + rounds
        start, final = first.member(0), trace.evaluation.member(best)
        lr0 = None
        if starts > 1:
            multistart = failures.run(
                "multistart", lambda: _multistart_report(problem, trace, p_starts, best, lsq)
            )
    else:
        evaluate = _Counted(problem.loss_and_grad)
        with meter.phase(f"compiling the loss and its gradient {what}"):
            value, grad, good = evaluate(problem.u0)
        _check_start(good)
        lr0 = learning_rate or DEFAULT_LEARNING_RATE[optimizer]
        opt = make_optimiser(optimizer, evaluate, lr0, schedule, steps, rule)
        fit = optimise(opt, Point(problem.u0.copy(), value, grad), steps, rule, meter, callback)
        with meter.phase("Gauss-Newton statistics (forward-mode Jacobian through the solve)"):
            # Two calls of one point each: the program a Levenberg-Marquardt fit uses.
            start, final = problem.evaluate(problem.u0), problem.evaluate(fit.point.u)
        evaluations = evaluate.calls
    p_fit = problem.to_natural(fit.point.u)
    # From here on the fit exists: every analysis of it is isolated (`_Failures`), so
    # that one failing (a stiff solve, a non-finite Jacobian) leaves the others and the
    # fit reported.
    res, preds = final.res[0], [x[0] for x in final.preds]
    t_fit = time.perf_counter()
    with meter.phase("statistics (Gauss-Newton covariance, identifiability) and outliers"):
        stats = failures.run("statistics", lambda: _fit_statistics(problem, final, lsq, p_fit))
        outliers = failures.run(
            "outliers", lambda: find_outliers(res, preds, problem.refs, outlier_threshold)
        ) or []  # fmt: skip
    if stats is None:
        stats = _no_statistics(len(problem.names))
    converged, overturned = confirm(fit.converged, fit.reason, stats.decrement)
    t_stats = time.perf_counter()
    if "statistics" in failures.errors:
        if profiled:
            failures.skip("profiles", "not run: they need the statistics, which failed")
        profiled = []
    elif profiled == "poor":
        profiled = _poorly_determined(problem, stats)
    profiles = _profiles(problem, final, fit.point.u, p_fit, stats, profiled, profile_points,
                         profile_range, steps, rule, meter, failures)  # fmt: skip
    t_profiles = time.perf_counter()
    warnings = [*problem.warnings, *fit.warnings, *stats.warnings, *overturned,
                *bound_warnings(problem.free, p_fit), *_outlier_warnings(outliers, robust,
                                                                         outlier_threshold),
                *_profile_warnings(profiles)]  # fmt: skip
    settings = _settings(problem, optimizer=optimizer, step_budget=steps, learning_rate=lr0,
                         schedule=schedule if optimizer == "adam" else None, loss=lsq.loss,
                         robust_scale=None if robust else robust_scale, robust=robust,
                         outlier_threshold=outlier_threshold, starts=starts,
                         start_spread=start_spread if starts > 1 else None,
                         seed=seed if starts > 1 else None, profile=profile,
                         profile_points=profile_points, profile_range=profile_range,
                         ftol=ftol, gtol=gtol,
                         patience=patience, checkpoints=checkpoints)  # fmt: skip
    if robust:
        settings["robust_delta"] = _delta_report(problem, lsq.delta)
    extras = {
        "outliers": outliers,
        "jump_samples": [{"reference": r.name, **e} for r in problem.refs for e in r.jump_samples],
        "multistart": multistart,
        "profiles": profiles,
        "sensor": failures.run("sensor", lambda: _sensor_report(problem, p_fit, stats)) or {},
    }
    extras["analysis_errors"] = dict(failures.errors)
    extras["phase_wall_s"] = {"fit": t_fit - start_time, "statistics": t_stats - t_fit,
                              "profiles": t_profiles - t_stats}  # fmt: skip
    warnings += failures.warnings()
    preds0 = [x[0] for x in start.preds]
    return _result(problem, parameters, fit, stats, p_fit, (preds0, preds),
                   converged=converged, warnings=warnings, evaluations=evaluations,
                   settings=settings, wall_time_s=time.perf_counter() - start_time,
                   extras=extras)  # fmt: skip


def _lm_fits(problem, u_starts, first, lsq, robust, steps, rule, meter, callback):
    """The Levenberg-Marquardt fit(s); with `robust`, refits with a robust loss whose
    delta follows the residuals' MAD until it settles (`_outliers`). Returns the trace,
    the objective of the last fit, the extra evaluations of the refits' starts, and the
    traces of the rounds before the last (the least-squares fit and earlier refits)."""
    trace = levenberg_marquardt(problem.evaluate, u_starts, lsq, steps, rule, meter,
                                first=first, callback=callback)  # fmt: skip
    if not robust:
        return trace, lsq, 0, []
    earlier = []
    kind = lsq.loss if lsq.loss in EFFICIENCY_CONSTANT else "huber"
    delta, rounds = None, 0
    for _ in range(4):
        best = _best(trace)
        sigma = robust_sigma(trace.evaluation.res[best], problem.refs)
        new = EFFICIENCY_CONSTANT[kind] * sigma
        if delta is not None and np.all(np.abs(new - delta) <= 0.1 * delta):
            break
        delta = new
        lsq = dataclasses.replace(lsq, loss=kind, delta=delta)
        earlier.append(trace)
        trace = levenberg_marquardt(problem.evaluate, trace.u, lsq, steps, rule, meter,
                                    label="optimising (robust refit)", first=trace.evaluation,
                                    callback=callback)  # fmt: skip
    return trace, lsq, rounds, earlier


def _best(trace) -> int:
    ok = trace.feasible & trace.evaluation.ok & np.isfinite(trace.value)
    return int(np.argmin(np.where(ok, trace.value, np.inf)))


def _multistart_report(problem, trace, p_starts, best, lsq) -> dict:
    ok = trace.feasible & trace.evaluation.ok & np.isfinite(trace.value)
    params = np.stack([problem.to_natural(u) for u in trace.u])
    h, _ = lsq.model(trace.evaluation.res, trace.evaluation.jac)
    found = optima(trace.value, ok, trace.converged, params, problem.names, trace.u, h)
    return {
        "starts": int(len(trace.value)),
        "best_start": best,
        "reached_best": found[0]["starts"] if found else 0,
        "failed": int(np.sum(~ok)),
        "optima": found,
        "starting_points": [
            dict(zip(problem.names, map(float, p), strict=True)) for p in p_starts
        ],  # fmt: skip
        "final_loss": [float(v) if np.isfinite(v) else None for v in trace.value],
    }


def _profiled_names(profile, problem: CalibrationProblem):
    """The component names to profile, or ``"poor"`` (decided after the fit)."""
    if isinstance(profile, str):
        if profile == "none":
            return []
        if profile == "all":
            return [c.name for c in problem.free if not c.signed]
        return "poor"
    names = []
    for spec in profile:
        hits = [c.name for c in problem.free if not c.signed and c.matches(spec)]
        if not hits:
            raise ConfigError(f"profile: {spec} is not among the fitted (free) parameters")
        names += [n for n in hits if n not in names]
    return names


def _poorly_determined(problem, stats: Statistics) -> list[str]:
    rows = zip(problem.free, stats.errors, stats.relative, strict=True)
    return [c.name for c, e, v in rows
            if not c.signed and (e is None or v > RELATIVE_ERROR_WARN)]  # fmt: skip


def _profiles(problem, final: Evaluation, u_fit, p_fit, stats, names, points, max_factor,
              steps, rule, meter, failures) -> list[dict]:  # fmt: skip
    """Each named parameter's profile likelihood: one batched fit per parameter, each
    isolated (a failed one is recorded in ``failures`` and left out). Where the fit's
    program of one point is compiled and the batch's is not, the grid points are
    evaluated one at a time on the fit's (a second program would compile as long as the
    fit's, and its batch runs as long as its slowest member)."""

    def one(name):
        sigma = residual_sigma(final.res[0], problem.refs, problem.counts, len(problem.names))
        weights = np.where(problem.row_weights() > 0, 1.0 / sigma**2, 0.0)
        chi2 = LeastSquares(weights)
        chi2_fit = float(chi2.value(final.res)[0])
        jq = final.jac_log[0]
        h = jq.T @ (jq * weights[:, None])  # Gauss-Newton Hessian in q (log p)
        q_fit = problem.coordinates(u_fit)[0]
        j = problem.names.index(name)
        c = problem.free[j]
        sd = stats.relative[j] if stats.errors[j] is not None else None
        values = profile_grid(float(p_fit[j]), sd, c.lo, c.hi, points, max_factor)
        u_grid = np.stack([_conditional_start(problem, h, q_fit, j, v) for v in values])
        held = np.zeros(u_grid.shape, bool)
        held[:, j] = True
        # Where the fit compiled the program for one point, the profile's tail uses it.
        single = problem.evaluate if 1 in problem.batches else None
        n = len(values)
        one_by_one = single is not None and n not in problem.batches
        if one_by_one:
            with meter.phase(f"profile of {name}: its {n} grid starts, one at a time on the "
                             "fit's program"):  # fmt: skip
                first = evaluate_one_at_a_time(single, u_grid)
        else:
            # Its own line: the first profile's batch program compiles here.
            new = "" if n in problem.batches else f" (the program for a batch of {n} compiles)"
            with meter.phase(f"profile of {name}: its {n} grid starts{new}"):
                first = problem.evaluate(u_grid)
        trace = levenberg_marquardt(problem.evaluate, u_grid, dataclasses.replace(chi2, held=held),
                                    steps, rule, meter, label=f"profile of {name}",
                                    first=first, single=single,
                                    one_at_a_time=one_by_one)  # fmt: skip
        ok = trace.feasible & trace.evaluation.ok & np.isfinite(trace.value)
        return summarise_profile(name, values, trace.value, ok, float(p_fit[j]), sd, chi2_fit)

    found = [failures.run(f"profile of {name}", lambda n=name: one(n)) for name in names]
    return [pr for pr in found if pr is not None]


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
        self.meter.message(f"warning: {name} failed ({reason}); the fit and the other "
                           "results are kept")  # fmt: skip

    def warnings(self) -> list[str]:
        return [f"{name} failed, and is not in this result: {reason} (analysis_errors)"
                for name, reason in self.errors.items()]  # fmt: skip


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
    stats = statistics(final.jac_log[0], final.res[0], problem.refs, problem.counts, lsq.loss,
                       lsq.delta, p_fit, problem.names, signed)  # fmt: skip
    h, g = lsq.model(final.res, final.jac)
    return stats._replace(decrement=float(gn_decrement(h, g, lsq.value(final.res))[0]))


def _no_statistics(n: int) -> Statistics:
    """What stands for failed statistics: no errors, correlations or directions."""
    return Statistics(errors=[None] * n, correlation=np.full((n, n), np.nan), directions=[],
                      decrement=math.nan, warnings=[], relative=[math.inf] * n)  # fmt: skip


def _conditional_start(problem, h, q_fit, j, value) -> np.ndarray:
    """Where the profile's fit at ``p_j = value`` starts: the others moved as the
    Gauss-Newton model says they compensate (``dq_o = -H_oo^+ H_oj dq_j``: along a
    valley, the valley), kept inside their bounds."""
    free = problem.free
    q = q_fit.copy()
    q[j] = value if free[j].signed else np.log(value)
    others = np.array([k for k in range(len(free)) if k != j], dtype=int)
    if others.size:
        dq = (
            -np.linalg.pinv(h[np.ix_(others, others)], rcond=1e-10)
            @ h[others, j]
            * (q[j] - q_fit[j])
        )
        q[others] += dq
    p = np.array([q[k] if c.signed else np.exp(q[k]) for k, c in enumerate(free)])
    for k, c in enumerate(free):
        if k != j and math.isfinite(c.hi):
            span = c.hi - c.lo
            p[k] = min(max(p[k], c.lo + 1e-3 * span), c.hi - 1e-3 * span)
        elif k != j:
            p[k] = max(p[k], c.lo + 1e-3 * abs(p[k])) if not c.signed else p[k]
    return problem.to_transformed(p)


def _outlier_warnings(outliers, robust, threshold) -> list[str]:
    if not outliers:
        return []
    shown = "; ".join(f"{o['reference']} t = {o['t']:g} s {o['channel']}: data {o['data']:.6g}, "
                      f"model {o['model']:.6g} {o['unit']} ({o['z']:+.1f} sd)"
                      for o in outliers[:5])  # fmt: skip
    more = f" (and {len(outliers) - 5} more, in fit.json)" if len(outliers) > 5 else ""
    advice = "" if robust else "; robust = true keeps them from pulling the fit"
    return [f"{len(outliers)} outlier(s) beyond {threshold:g} robust standard deviations: "
            f"{shown}{more}{advice}"]  # fmt: skip


#: A profile whose minimum lies this far (chi2) below the fit's gets a warning.
PROFILE_BELOW_FIT = 1.0


def _profile_warnings(profiles) -> list[str]:
    out = []
    for pr in profiles:
        lo, hi = pr["interval_95"]
        below = pr.get("fit_delta_chi2", 0.0)
        if below > PROFILE_BELOW_FIT:
            out.append(
                f"{pr['parameter']}: its profile reaches a chi2 {below:.3g} below the fit's, at "
                f"{pr['profile_minimum']:.4g}: the noise model's optimum along it is not the "
                "fitted value (the fit minimises the study's weighted loss); the interval is "
                "the profile's"
            )
        bad = pr.get("infeasible") or []
        if bad:
            out.append(
                f"{pr['parameter']}: {len(bad)} of the {len(pr['values'])} grid values of its "
                f"profile could not be solved ({', '.join(f'{v:.4g}' for v in bad)}): left out "
                "of the profile (infeasible)"
            )
        if lo is not None and hi is not None:
            continue
        side = {(True, False): "below", (False, True): "above"}.get(
            (lo is None, hi is None), "on either side"
        )
        shown = [("open" if v is None else f"{v:.4g}") for v in (lo, hi)]
        a, b = ("none" if v is None else f"{v:.4g}" for v in pr["explored"])
        out.append(
            f"{pr['parameter']}: the profile likelihood does not bound it {side} within "
            f"[{a}, {b}] (95 % interval [{shown[0]}, {shown[1]}])"
        )
    return out


def _delta_report(problem, delta) -> dict:
    """The robust fit's delta per reference and channel, in channel units."""
    out, offset = {}, 0
    for r in problem.refs:
        block = np.asarray(delta)[offset : offset + r.ts.size * 6].reshape(r.ts.size, 6)
        out[r.name] = {c: float(block[0, CHANNELS.index(c)] * r.scale[CHANNELS.index(c)])
                       for c in r.channels}  # fmt: skip
        offset += r.ts.size * 6
    return out


def _sensor_report(problem, p_fit, stats) -> dict:
    """The fitted time offsets (s) and channel biases (channel units), by reference."""
    out: dict = {}
    for c, v, e in zip(problem.free, p_fit, stats.errors, strict=True):
        if not c.signed:
            continue
        entry = out.setdefault(problem.refs[c.reference].name, {})
        item = {"value": float(v), "std_error": e}
        if c.kind == "offset":
            entry["offset"] = {**item, "unit": "s"}
        else:
            entry.setdefault("bias", {})[c.channel] = {**item, "unit": CHANNEL_UNITS[c.channel]}
    return out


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


def _check_extras(optimizer, robust, threshold, starts, spread, seed, profile, points,
                  max_factor):  # fmt: skip
    if not isinstance(robust, bool):
        raise ConfigError(f"robust must be true or false, got {robust!r}")
    check_positive("outlier_threshold", threshold, finite=True)
    check_integer("starts", starts, minimum=1)
    check_positive("start_spread", spread, finite=True)
    if not spread > 1:
        raise ConfigError(f"start_spread must be a factor > 1, got {spread!r}")
    check_integer("seed", seed, minimum=0)
    check_integer("profile_points", points, minimum=3)
    check_positive("profile_range", max_factor, finite=True)
    if not max_factor > 1:
        raise ConfigError(f"profile_range must be a factor > 1, got {max_factor!r}")
    if isinstance(profile, str):
        check_choice("profile", profile, PROFILE_RULES)
    elif not all(isinstance(k, str) for k in profile):
        raise ConfigError(f"profile must be one of {PROFILE_RULES} or a list of keys")
    else:
        for k in profile:
            parse_key(k)
    if optimizer != "lm" and (robust or starts > 1):
        what = "robust = true" if robust else "starts > 1"
        raise ConfigError(f"{what} needs optimizer = 'lm' (got {optimizer!r})")


def _check_options(optimizer, loss, schedule, steps, ftol, gtol, learning_rate, patience):
    check_choice("optimizer", optimizer, OPTIMIZERS)
    check_choice("loss", loss, LOSSES)
    check_choice("schedule", schedule, SCHEDULES)
    check_integer("steps", steps, minimum=0)
    check_positive("ftol", ftol)
    check_positive("gtol", gtol)
    if learning_rate is not None:
        check_positive("learning_rate", learning_rate)
    check_integer("patience", patience, minimum=1)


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


def _settings(problem: CalibrationProblem, **options) -> dict:
    """The fit's options as reported, with what the problem resolved."""
    free, comps = problem.free, problem.components
    return {
        **options,
        "transforms": dict(zip(problem.names, problem.objective.kinds, strict=True)),
        "bounds": {
            c.name: [c.lo if math.isfinite(c.lo) else None, c.hi if math.isfinite(c.hi) else None]
            for c in free
        },  # fmt: skip
        "frozen": [c.name for c in comps if c.frozen],
        "starting_values": {c.name: c.start for c in comps},
        "scales": {
            r.name: {c: float(r.scale[CHANNELS.index(c)]) for c in r.channels} for r in problem.refs
        },
    }


def _result(problem: CalibrationProblem, parameters, fit: Fit, stats: Statistics, p_fit,
            predictions, *, converged, warnings, evaluations, settings,
            wall_time_s, extras) -> CalibrationResult:  # fmt: skip
    """Values and errors by requested key, losses, RMS and curves before and after."""
    comps, names = problem.components, problem.names
    fitted = {n: float(v) for n, v in zip(names, p_fit, strict=True)}
    errs = dict(zip(names, stats.errors, strict=True))

    def relative(c):
        return None if errs.get(c.name) is None else errs[c.name] / abs(fitted[c.name])

    preds0, preds = predictions
    return CalibrationResult(
        parameters=by_key(parameters, comps, lambda c: fitted.get(c.name, c.start)),
        std_error=by_key(parameters, comps, lambda c: errs.get(c.name)),
        relative_std_error=by_key(parameters, comps, relative),
        names=names, values=p_fit, errors=stats.errors, correlation=stats.correlation,
        loss_initial=fit.history[0], loss_final=fit.point.value, loss_history=fit.history,
        converged=bool(converged), stop_reason=fit.reason,
        gauss_newton_decrement=stats.decrement, steps=fit.steps, evaluations=evaluations,
        warnings=warnings, rms_before=rms(problem.refs, preds0),
        rms_after=rms(problem.refs, preds), identifiability=stats.directions,
        settings=settings, wall_time_s=wall_time_s,
        references=[_curves(r, p0, p1) for r, p0, p1 in zip(problem.refs, preds0, preds,
                                                             strict=True)],
        **extras,
    )  # fmt: skip


def _curves(r, before, after) -> dict:
    """A reference's data and the model's channels before and after the fit."""

    def columns(a):
        return {c: np.asarray(a)[:, CHANNELS.index(c)] for c in r.channels}

    data = np.where(r.mask > 0, r.obs, np.nan)  # left-out samples are not drawn as data
    return {"name": r.name, "t": r.ts, "channels": r.channels, "data": columns(data),
            "before": columns(before), "after": columns(after)}  # fmt: skip
