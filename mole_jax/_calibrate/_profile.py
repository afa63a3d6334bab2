"""Profile likelihood: a confidence interval that need not be symmetric, or bounded.

For a parameter ``theta_j``, the profile is the Gaussian noise model's chi-square

    chi2(theta_j) = min over the other parameters of  sum_k (res_k / sigma_k)^2

along a grid of ``theta_j`` values, where ``res_k`` are the scaled residuals (`_problem`)
and ``sigma_k`` their (reference, channel) group's residual standard deviation at the
fit (`_statistics`), held fixed. The 95 % interval is where ``chi2(theta_j) - chi2_min <=
3.84`` (the chi-square quantile for one degree of freedom), read off the grid by linear
interpolation; a side where the profile never rises that far within the explored range
(the bounds, or the plausible range) is open (``None``): the data do not bound the parameter
on that side. For a well-determined parameter the profile is the parabola of the
Gauss-Newton standard error and the interval is ``p exp(+-1.96 sigma_log p)``.

The grid is in ``log p`` around the fit, ``+-3`` Gauss-Newton standard deviations, kept
inside the bounds and inside the plausible range, a factor `PROFILE_RANGE` (30; the
study's ``profile_range``) either way of the fit (the whole range where undetermined):
``points - 1`` values evenly spaced in ``log p`` and the fit itself. The range keeps the
grid where the model can be solved: +-3 standard errors of a poorly determined gain
(relative error 2.4) span a factor 1,000, where solves are stiff or fail. Only
parameters with a log grid are profiled (sensor offsets and biases, which may have
either sign, are not). Each grid point is a Levenberg-Marquardt fit with the parameter
held (`_lm`) on the fit's compiled program of one point, by continuation: the point at
the fit first, from the fit, then outward on each side, each from its inner neighbour's
optimum, the others moved as the Gauss-Newton model there says they compensate (along a
valley, the valley), inside their bounds. Each grid point's fit starts with a small
damping (``lambda`` = `_lm.TAU`, relative to ``diag(H)``: it starts near its conditional
optimum, and the fit's own rule, ``TAU max diag(H)``, grows with the scale of the loss:
on the chi2 scale, about 1e7 times the fit's loss, its first steps crawled), and stops
once its chi2 is resolved to `CHI2_RESOLUTION` (0.01). A side stops at its first
point whose chi2 is more than `CHI2_95` above the lowest found so far (the interval's
end lies inside it, and it only rises against a lower minimum found later); the points
beyond it are left off the reported grid. A grid point whose run fails (or whose
Jacobian is not finite) at its start is infeasible: it is not fitted, its ``delta_chi2``
is ``None`` and it is listed in ``infeasible``, and the next point starts from the last
optimum; the interval and the explored range are read off the feasible points.
"""

import dataclasses
import math

import numpy as np

from .._errors import ConfigError
from .._progress import QuietProgressMeter
from ._lm import TAU, Evaluation, LeastSquares, levenberg_marquardt
from ._options import ProfileLikelihood
from ._statistics import RELATIVE_ERROR_WARN, Statistics, residual_sigma

#: chi-square quantile (1 degree of freedom) of the 95 % profile interval.
CHI2_95 = 3.841458820694124
#: How closely each grid point's fit resolves its chi2 (the convergence rule's ``ftol``
#: is this over the fit's chi2): 0.26 % of `CHI2_95`, far below what moves an interval.
CHI2_RESOLUTION = 0.01
#: The default plausible range of a profile (`ProfileLikelihood.range`, the study's
#: ``profile_range``): its grid stays within this factor of the fitted value either way.
PROFILE_RANGE = ProfileLikelihood().range


def grid(
    p: float,
    sd_log: float | None,
    lo: float,
    hi: float,
    points: int,
    max_factor: float = PROFILE_RANGE,
) -> np.ndarray:
    """``points`` natural values of a parameter around its fitted value ``p``, within a
    factor ``max_factor`` of it and inside ``(lo, hi)``."""
    max_span = math.log(max_factor)
    span = max_span if sd_log is None or not math.isfinite(sd_log) else 3 * sd_log
    span = min(max(span, 1e-9), max_span)
    log_lo = math.log(lo + 1e-6 * (p - lo)) if lo > 0 else -math.inf
    log_hi = math.log(hi - 1e-6 * (hi - p)) if math.isfinite(hi) else math.inf
    a = max(math.log(p) - span, log_lo) if lo > 0 else math.log(p) - span
    b = min(math.log(p) + span, log_hi)
    # Evenly spaced in log p over the explored range, with the fit itself among them (a
    # fit at a bound explores one side only).
    values = np.exp(np.linspace(a, b, points - 1))
    return np.sort(np.append(values, p))


def interval(values: np.ndarray, delta: np.ndarray, p: float) -> list[float | None]:
    """The 95 % interval ``[lower, upper]`` from the profile ``delta`` (chi2 - chi2_min)
    on ``values`` (sorted): from the lowest to the highest grid value whose ``delta`` is
    below `CHI2_95`, each end interpolated with its outer neighbour (``sqrt(delta)``
    linear in ``log p``: exact for a parabola); None on a side where the last explored
    value is still inside (open). Measured from the profile's own minimum, not from the
    fit ``p`` (unused; kept for the callers): the fit minimises the study's weighted loss,
    the profile the noise model's chi2, and along a valley the data barely see the two
    minima can lie apart (found on ``calibration/all_gains.toml``, where reading outward
    from the fit left out the profile's minimum and the truth). A profile with two
    separate regions below the threshold gets the interval spanning both."""
    ok = np.isfinite(delta)
    values, delta = values[ok], delta[ok]
    inside = np.flatnonzero(delta < CHI2_95)
    if inside.size == 0:
        return [None, None]

    def crossing(i_in: int, i_out: int) -> float:
        a, b = math.sqrt(max(delta[i_in], 0.0)), math.sqrt(delta[i_out])
        f = (math.sqrt(CHI2_95) - a) / (b - a)
        log_in, log_out = np.log(values[i_in]), np.log(values[i_out])
        return float(np.exp(log_in + f * (log_out - log_in)))

    first, last = int(inside[0]), int(inside[-1])
    lower = crossing(first, first - 1) if first > 0 else None
    upper = crossing(last, last + 1) if last < len(values) - 1 else None
    return [lower, upper]


def summarise(
    name: str,
    values: np.ndarray,
    chi2: np.ndarray,
    ok: np.ndarray,
    p: float,
    sd_log: float | None,
    chi2_fit: float,
) -> dict:
    """A parameter's profile as reported in ``fit.json`` (``profiles``)."""
    chi2 = np.where(ok, chi2, np.nan)
    best = float(np.nanmin(np.append(chi2, chi2_fit)))
    delta = chi2 - best
    wald = (
        None
        if sd_log is None
        else [p * math.exp(-1.959964 * sd_log), p * math.exp(1.959964 * sd_log)]
    )
    lo, hi = interval(values, delta, p)
    i_min = int(np.nanargmin(chi2)) if np.isfinite(chi2).any() else None
    explored = values[np.isfinite(chi2)]
    return {
        "parameter": name,
        "values": [float(v) for v in values],
        "delta_chi2": [None if not np.isfinite(d) else float(d) for d in delta],
        # Where the profile is lowest, and by how much the fit's own chi2 lies above it.
        "profile_minimum": None if i_min is None else float(values[i_min]),
        "fit_delta_chi2": float(chi2_fit - best),
        "interval_95": [lo, hi],
        "explored": (
            [float(explored.min()), float(explored.max())] if explored.size else [None, None]
        ),
        # Grid values whose run failed at the start (not fitted: no chi2).
        "infeasible": [float(v) for v, c in zip(values, chi2, strict=True) if not np.isfinite(c)],
        "gauss_newton_95": wald,
        "bounded": lo is not None and hi is not None,
    }


# --------------------------------------------------------------------------------------
# Running the profiles of a fit
# --------------------------------------------------------------------------------------


def profiled_names(options: ProfileLikelihood | None, problem) -> list[str] | str:
    """The component names to profile, or ``"poor"`` (decided after the fit)."""
    if options is None:
        return []
    if options.parameters == "all":
        return [c.name for c in problem.free if not c.signed]
    if options.parameters == "poor":
        return "poor"
    names: list[str] = []
    for spec in options.parameters:
        hits = [c.name for c in problem.free if not c.signed and c.matches(spec)]
        if not hits:
            raise ConfigError(f"profile: {spec} is not among the fitted (free) parameters")
        names += [n for n in hits if n not in names]
    return names


def poorly_determined(problem, stats: Statistics) -> list[str]:
    """The free, log-gridded parameters whose relative standard error exceeds
    `RELATIVE_ERROR_WARN` or is undetermined."""
    rows = zip(problem.free, stats.errors, stats.relative, strict=True)
    return [c.name for c, e, v in rows if not c.signed and (e is None or v > RELATIVE_ERROR_WARN)]


def run_profiles(
    problem,
    final: Evaluation,
    u_fit,
    p_fit,
    stats: Statistics,
    names: list[str],
    options: ProfileLikelihood,
    solver,
    meter,
    failures,
) -> list[dict]:
    """Each named parameter's profile likelihood (`_one_profile`), with `solver`'s budget
    and rule for each grid point's fit, each profile isolated (a failed one is recorded
    in ``failures``, `_calibrate._Failures`, and left out). The meter shows each
    profile's chi2 (the noise model's, module docstring), not the fit's loss."""
    found = [
        failures.run(
            f"profile of {name}",
            lambda n=name: _one_profile(
                problem, final, u_fit, p_fit, stats, n, options, solver, meter
            ),
        )
        for name in names
    ]
    return [pr for pr in found if pr is not None]


def _one_profile(problem, final, u_fit, p_fit, stats, name, options, solver, meter) -> dict:
    """One profile, by continuation on the fit's program of one point: the grid point at
    the fit first (from the fit), then outward on each side, each point started from its
    inner neighbour's optimum moved along the valley by the Gauss-Newton model there
    (`conditional_start`), and fitted with `solver`'s budget and rule. A side ends at
    its first point whose chi2 lies more than `CHI2_95` above the lowest found so far:
    the interval's end lies inside it, and the points beyond it are left off the
    reported grid."""
    sigma = residual_sigma(final.res[0], problem.refs, problem.counts, len(problem.names))
    weights = np.where(problem.row_weights() > 0, 1.0 / sigma**2, 0.0)
    chi2 = LeastSquares(weights)
    chi2_fit = float(chi2.value(final.res)[0])
    j = problem.names.index(name)
    c = problem.free[j]
    sd = stats.relative[j] if stats.errors[j] is not None else None
    values = grid(float(p_fit[j]), sd, c.lo, c.hi, options.points, options.range)
    held = np.zeros((1, len(problem.names)), bool)
    held[0, j] = True
    objective = dataclasses.replace(chi2, held=held)
    # A grid point's fit needs its chi2 to CHI2_RESOLUTION, not to the fit's ftol.
    rule = dataclasses.replace(solver.convergence, ftol=CHI2_RESOLUTION / max(chi2_fit, 1.0))
    n = len(values)
    i_fit = int(np.argmin(np.abs(np.log(values) - math.log(p_fit[j]))))
    found = np.full(n, np.nan)
    done = np.zeros(n, bool)
    quiet = QuietProgressMeter()

    def solve(i, anchor):
        """Fit grid point ``i`` from ``anchor`` (``(u, d res / d log p)`` of an optimum)."""
        u_from, jq = anchor
        h = jq.T @ (jq * weights[:, None])  # Gauss-Newton Hessian in q (log p)
        u0 = conditional_start(problem, h, problem.coordinates(u_from)[0], j, values[i])
        trace = levenberg_marquardt(
            problem.evaluate, u0[None], objective, solver.steps, rule, quiet, damping=TAU
        )
        done[i] = True
        if not (trace.feasible[0] and trace.evaluation.ok[0] and np.isfinite(trace.value[0])):
            return anchor  # infeasible: the next point starts from the last optimum
        found[i] = trace.value[0]
        return trace.u[0], trace.evaluation.jac_log[0]

    compiles = "" if 1 in problem.batches else " (the program for one point compiles)"
    meter.init(
        f"profile of {name} (chi2 = sum (res/sigma)^2): {n} grid points outward from "
        f"the fit{compiles}",
        total=n,
        unit="points",
    )
    try:
        at_fit = solve(i_fit, (np.asarray(u_fit, dtype=float), final.jac_log[0]))
        meter.step(1, f"chi2 {found[i_fit]:.4g}")
        for side in (range(i_fit + 1, n), range(i_fit - 1, -1, -1)):
            anchor = at_fit
            for i in side:
                anchor = solve(i, anchor)
                meter.step(int(done.sum()), f"chi2 {found[i]:.4g} at {values[i]:.4g}")
                best = np.nanmin(np.append(found, chi2_fit))
                if np.isfinite(found[i]) and found[i] - best > CHI2_95:
                    break
    finally:
        meter.close(f"{int(done.sum())} of {n} grid points fitted")
    ok = np.isfinite(found)
    return summarise(name, values[done], found[done], ok[done], float(p_fit[j]), sd, chi2_fit)


def conditional_start(problem, h, q_fit, j, value) -> np.ndarray:
    """Where the profile's fit at ``p_j = value`` starts, from the point ``q_fit`` (the
    statistics' coordinates, `_problem`) with Gauss-Newton Hessian ``h``: the others
    moved as the model says they compensate (``dq_o = -H_oo^+ H_oj dq_j``: along a
    valley, the valley), kept inside their bounds, and no closer to a bound than 0.1 %
    of their distance from it at ``q_fit`` (a parameter that sits near its bound stays
    there, rather than being pushed off it)."""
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
    p_from = np.array([q_fit[k] if c.signed else np.exp(q_fit[k]) for k, c in enumerate(free)])
    for k, c in enumerate(free):
        if k == j or (c.signed and not math.isfinite(c.hi)):
            continue  # unbounded
        # A margin of at least a relative 1e-9: the bound itself has no finite u.
        tiny = 1e-9 * max(abs(p_from[k]), 1e-300)
        p[k] = max(p[k], c.lo + max(1e-3 * (p_from[k] - c.lo), tiny))
        if math.isfinite(c.hi):
            p[k] = min(p[k], c.hi - max(1e-3 * (c.hi - p_from[k]), tiny))
    return problem.to_transformed(p)


#: A profile whose minimum lies this far (chi2) below the fit's gets a warning.
PROFILE_BELOW_FIT = 1.0


def profile_warnings(profiles) -> list[str]:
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
