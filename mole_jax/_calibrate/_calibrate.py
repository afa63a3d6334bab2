"""`calibrate`: check the options, build the problem, run the optimiser, compute the
statistics, assemble the result."""

import math
import time
from collections.abc import Callable, Sequence

import numpy as np

from .._progress import AbstractProgressMeter, QuietProgressMeter, progress_meter
from .._simulate import SimulationError
from ._checks import check_choice, check_integer, check_positive
from ._convergence import Convergence, confirm
from ._optimisers import (
    DEFAULT_LEARNING_RATE,
    OPTIMIZERS,
    SCHEDULES,
    Fit,
    Point,
    make_optimiser,
    optimise,
)
from ._parameters import by_key
from ._problem import LOSSES, CalibrationProblem, build_problem
from ._references import CHANNELS, Reference
from ._result import CalibrationResult
from ._statistics import Statistics, bound_warnings, rms, statistics


def calibrate(
    references: Sequence[Reference],
    parameters: Sequence[str],
    *,
    optimizer: str = "adam",
    steps: int = 500,
    learning_rate: float | None = None,
    schedule: str = "cosine",
    loss: str = "l2",
    robust_scale: float = 0.1,
    transform: str | dict = "log",
    bounds: dict | None = None,
    frozen: Sequence[str] = (),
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
    - `optimizer`: ``"adam"`` (default) or ``"lbfgs"``.
    - `steps`: the step budget (optimizer iterations; 0 only evaluates the start).
    - `learning_rate`: adam's initial rate in ``u`` (default 0.05); L-BFGS's first trial
      step (default 1).
    - `schedule`: adam's decay, ``"cosine"`` (default), ``"exponential"``, ``"constant"``.
    - `loss`: ``"l2"``, ``"huber"`` or ``"cauchy"``; `robust_scale` is ``delta`` in
      channel scales.
    - `transform`: ``"log"`` or ``"softplus"``, or a dict by key.
    - `bounds`: ``{key: [lower, upper]}`` (natural units; upper may be ``inf``).
    - `frozen`: keys or components held at their starting value.
    - `ftol`, `gtol`, `patience`: convergence criteria (`Convergence`).
    - `checkpoints`: ``diffrax.RecursiveCheckpointAdjoint(checkpoints=...)``.
    - `progress`: True (a text meter on stderr), False (quiet), an
      `AbstractProgressMeter`, or a callable ``f(step, loss, max |dL/du|)`` called after
      each accepted step.

    Raises `ConfigError` on bad input (before any compilation) and `SimulationError` if
    the run fails at the starting values.
    """
    start_time = time.perf_counter()
    _check_options(optimizer, loss, schedule, steps, ftol, gtol, learning_rate, patience)
    problem = build_problem(
        references, parameters, loss=loss, robust_scale=robust_scale, transform=transform,
        bounds=bounds, frozen=frozen, checkpoints=checkpoints,
    )  # fmt: skip
    meter, callback = _meter(progress)
    evaluate = _Counted(problem.loss_and_grad)
    with meter.phase(f"compiling the loss and its gradient ({len(problem.refs)} reference(s), "
                     f"{len(problem.free)} parameter(s))"):  # fmt: skip
        value, grad, good = evaluate(problem.u0)
    if not good:
        raise SimulationError(
            "the run failed at the starting values (solver failure or non-finite state); "
            "check the reference configurations"
        )
    rule = Convergence(ftol=ftol, gtol=gtol, patience=patience)
    lr0 = learning_rate or DEFAULT_LEARNING_RATE[optimizer]
    opt = make_optimiser(optimizer, evaluate, lr0, schedule, steps, rule)
    fit = optimise(opt, Point(problem.u0.copy(), value, grad), steps, rule, meter, callback)
    p_fit = problem.to_natural(fit.point.u)
    with meter.phase("Gauss-Newton statistics (forward-mode Jacobian through the solve)"):
        preds0 = problem.jacobian(problem.p0)[2]
        jac, res, preds, ok = problem.jacobian(p_fit)
    if not ok or not np.all(np.isfinite(jac)):
        raise SimulationError(
            "the run failed (or its Jacobian is not finite) at the fitted values "
            f"{dict(zip(problem.names, map(float, p_fit), strict=True))}"
        )
    stats = statistics(jac, res, problem.refs, problem.counts, loss, robust_scale, p_fit,
                       problem.names)  # fmt: skip
    converged, overturned = confirm(fit.converged, fit.reason, stats.decrement)
    warnings = [*problem.warnings, *fit.warnings, *stats.warnings, *overturned,
                *bound_warnings(problem.free, p_fit)]  # fmt: skip
    settings = _settings(problem, optimizer=optimizer, step_budget=steps, learning_rate=lr0,
                         schedule=schedule if optimizer == "adam" else None, loss=loss,
                         robust_scale=robust_scale, ftol=ftol, gtol=gtol, patience=patience,
                         checkpoints=checkpoints)  # fmt: skip
    return _result(problem, parameters, fit, stats, p_fit, (preds0, preds),
                   converged=converged, warnings=warnings, evaluations=evaluate.calls,
                   settings=settings, wall_time_s=time.perf_counter() - start_time)  # fmt: skip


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
        "bounds": {c.name: [c.lo, c.hi if math.isfinite(c.hi) else None] for c in free},
        "frozen": [c.name for c in comps if c.frozen],
        "starting_values": {c.name: c.start for c in comps},
        "scales": {
            r.name: {c: float(r.scale[CHANNELS.index(c)]) for c in r.channels} for r in problem.refs
        },
    }


def _result(problem: CalibrationProblem, parameters, fit: Fit, stats: Statistics, p_fit,
            predictions, *, converged, warnings, evaluations, settings,
            wall_time_s) -> CalibrationResult:  # fmt: skip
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
    )  # fmt: skip


def _curves(r, before, after) -> dict:
    """A reference's data and the model's channels before and after the fit."""

    def columns(a):
        return {c: np.asarray(a)[:, CHANNELS.index(c)] for c in r.channels}

    return {"name": r.name, "t": r.ts, "channels": r.channels, "data": columns(r.obs),
            "before": columns(before), "after": columns(after)}  # fmt: skip
