"""A fit's result as reported: its settings under the study file's key names
(`fit_settings`), and the `CalibrationResult` with values and errors by key, losses, RMS
and each reference's curves before and after the fit (`fit_result`)."""

import math

import numpy as np

from ._lm import LeastSquares
from ._multistart import optima
from ._options import OPTIMIZERS
from ._parameters import by_key
from ._problem import CalibrationProblem
from ._references import CHANNEL_UNITS, CHANNELS, NUM_CHANNELS
from ._result import CalibrationResult
from ._statistics import Statistics, rms


def fit_settings(problem: CalibrationProblem, opts, lsq: LeastSquares) -> dict:
    """The fit's options as reported (``fit.json``: the study file's key names), with
    what the problem resolved. ``opts``: `_calibrate._Options`."""
    solver, robust, multistart, profile, outlier_threshold, checkpoints = opts
    name = next(k for k, cls in OPTIMIZERS.items() if isinstance(solver, cls))
    free, comps = problem.free, problem.components
    rate = {
        "adam": getattr(solver, "learning_rate", None),
        "lbfgs": getattr(solver, "first_step", None),
    }.get(name)
    ms = multistart is not None and multistart.starts > 1
    prof = "none" if profile is None else profile.parameters
    return {
        "optimizer": name,
        "step_budget": solver.steps,
        "learning_rate": rate,
        "schedule": getattr(solver, "schedule", None),
        "loss": lsq.loss,
        "robust_scale": None if robust is None else robust.scale,
        "robust": robust is not None and robust.scale is None,
        "outlier_threshold": outlier_threshold,
        "starts": multistart.starts if ms else 1,
        "start_spread": multistart.spread if ms else None,
        "seed": multistart.seed if ms else None,
        "profile": prof if isinstance(prof, str) else list(prof),
        "profile_points": None if profile is None else profile.points,
        "profile_range": None if profile is None else profile.range,
        "ftol": solver.ftol,
        "gtol": solver.gtol,
        "patience": solver.patience,
        "checkpoints": checkpoints,
        "transforms": dict(zip(problem.names, problem.objective.kinds, strict=True)),
        "bounds": {
            c.name: [c.lo if math.isfinite(c.lo) else None, c.hi if math.isfinite(c.hi) else None]
            for c in free
        },
        "frozen": [c.name for c in comps if c.frozen],
        "starting_values": {c.name: c.start for c in comps},
        "scales": {
            r.name: {c: float(r.scale[CHANNELS.index(c)]) for c in r.channels} for r in problem.refs
        },
    }


def fit_result(
    problem: CalibrationProblem,
    parameters,
    found,
    stats: Statistics,
    p_fit,
    *,
    converged,
    warnings,
    settings,
    wall_time_s,
    extras,
) -> CalibrationResult:
    """Values and errors by requested key, losses, RMS and curves before and after.
    ``found``: the fit (`_calibrate._Found`)."""
    comps, names, fit = problem.components, problem.names, found.fit
    fitted = {n: float(v) for n, v in zip(names, p_fit, strict=True)}
    errs = dict(zip(names, stats.errors, strict=True))

    def relative(c):
        return None if errs.get(c.name) is None else errs[c.name] / abs(fitted[c.name])

    preds0, preds = ([x[0] for x in ev.preds] for ev in (found.start, found.final))
    return CalibrationResult(
        parameters=by_key(parameters, comps, lambda c: fitted.get(c.name, c.start)),
        std_error=by_key(parameters, comps, lambda c: errs.get(c.name)),
        relative_std_error=by_key(parameters, comps, relative),
        names=names,
        values=p_fit,
        errors=stats.errors,
        correlation=stats.correlation,
        loss_initial=fit.history[0],
        loss_final=fit.point.value,
        loss_history=fit.history,
        converged=bool(converged),
        stop_reason=fit.reason,
        gauss_newton_decrement=stats.decrement,
        steps=fit.steps,
        evaluations=found.evaluations,
        warnings=warnings,
        rms_before=rms(problem.refs, preds0),
        rms_after=rms(problem.refs, preds),
        identifiability=stats.directions,
        settings=settings,
        wall_time_s=wall_time_s,
        references=[
            _curves(r, p0, p1) for r, p0, p1 in zip(problem.refs, preds0, preds, strict=True)
        ],
        **extras,
    )


def _curves(r, before, after) -> dict:
    """A reference's data and the model's channels before and after the fit."""

    def columns(a):
        return {c: np.asarray(a)[:, CHANNELS.index(c)] for c in r.channels}

    data = np.where(r.mask > 0, r.obs, np.nan)  # left-out samples are not drawn as data
    return {
        "name": r.name,
        "t": r.ts,
        "channels": r.channels,
        "data": columns(data),
        "before": columns(before),
        "after": columns(after),
    }


def multistart_report(problem, trace, p_starts, best, lsq) -> dict:
    """Every start's outcome and the distinct optima they reached (``fit.json``)."""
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
        "starting_points": [dict(zip(problem.names, map(float, p), strict=True)) for p in p_starts],
        "final_loss": [float(v) if np.isfinite(v) else None for v in trace.value],
    }


def outlier_warnings(outliers, robust, threshold) -> list[str]:
    """One warning listing the first outliers found (`find_outliers`), if any."""
    if not outliers:
        return []
    shown = "; ".join(
        f"{o['reference']} t = {o['t']:g} s {o['channel']}: data {o['data']:.6g}, "
        f"model {o['model']:.6g} {o['unit']} ({o['z']:+.1f} sd)"
        for o in outliers[:5]
    )
    more = f" (and {len(outliers) - 5} more, in fit.json)" if len(outliers) > 5 else ""
    advice = "" if robust else "; robust = true keeps them from pulling the fit"
    return [
        f"{len(outliers)} outlier(s) beyond {threshold:g} robust standard deviations: "
        f"{shown}{more}{advice}"
    ]


def delta_report(problem, delta) -> dict:
    """The robust fit's delta per reference and channel, in channel units."""
    out, offset = {}, 0
    for r in problem.refs:
        rows = np.asarray(delta)[offset : offset + r.ts.size * NUM_CHANNELS]
        block = rows.reshape(r.ts.size, NUM_CHANNELS)
        out[r.name] = {
            c: float(block[0, CHANNELS.index(c)] * r.scale[CHANNELS.index(c)]) for c in r.channels
        }
        offset += r.ts.size * NUM_CHANNELS
    return out


def sensor_report(problem, p_fit, stats) -> dict:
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
