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
either sign, are not). The other parameters start where
the fit's Gauss-Newton model says they compensate (along a valley, the valley), inside
their bounds. Every grid point is one member of a batched Levenberg-Marquardt fit with
the parameter held (`_lm`): one compiled program for the whole profile. A grid point
whose run fails (or whose Jacobian is not finite) at its start is infeasible: it is not
fitted, its ``delta_chi2`` is ``None`` and it is listed in ``infeasible``; the interval
and the explored range are read off the feasible points.
"""

import math

import numpy as np

#: chi-square quantile (1 degree of freedom) of the 95 % profile interval.
CHI2_95 = 3.841458820694124
#: The default plausible range of a profile (the study's ``profile_range``): its grid
#: stays within this factor of the fitted value either way.
PROFILE_RANGE = 30.0


def grid(p: float, sd_log: float | None, lo: float, hi: float, points: int,
         max_factor: float = PROFILE_RANGE) -> np.ndarray:  # fmt: skip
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


def summarise(name: str, values: np.ndarray, chi2: np.ndarray, ok: np.ndarray, p: float,
              sd_log: float | None, chi2_fit: float) -> dict:  # fmt: skip
    """A parameter's profile as reported in ``fit.json`` (``profiles``)."""
    chi2 = np.where(ok, chi2, np.nan)
    best = float(np.nanmin(np.append(chi2, chi2_fit)))
    delta = chi2 - best
    wald = (None if sd_log is None else
            [p * math.exp(-1.959964 * sd_log), p * math.exp(1.959964 * sd_log)])  # fmt: skip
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
