"""Statistics at the optimum: the Gauss-Newton covariance, correlations, identifiability
warnings, and the per-channel RMS residuals.

With the Jacobian ``J = d res / d log p`` (`_problem.jacobian`), ``a_k = w_r/N_r`` and
IRLS weights ``omega_k`` (1 for ``"l2"``), ``H = J^T diag(a omega) J`` and the covariance
of ``log p`` is the sandwich ``H^+ (J^T diag(a^2 omega^2 sigma^2) J) H^+``, where
``sigma_rc^2`` is the residual variance of channel ``c`` of reference ``r`` (``sum omega
res^2 / (n_rc (1 - n_p/N))``). It equals ``s^2 (J^T J)^{-1}`` when all scaled channels
share one noise level. Standard errors are reported in natural units (``p sigma_log p``);
the correlation matrix is the same in either. Directions of ``H`` below ``1e-12`` of its
largest eigenvalue are undetermined: parameters they involve get a ``None`` standard
error. Warnings name combinations (eigenvectors of the covariance) whose relative
standard error exceeds 1, pairs with ``|correlation| > 0.95``, parameters with relative
standard error > 1, and parameters at a bound.

A non-finite residual or Jacobian (a failed solve) has no statistics: `statistics`
raises `NonFiniteError` naming the rows' references and channels before any of it
reaches LAPACK (whose SVD does not converge on NaN), and `calibrate` reports the
statistics as a failed analysis.
"""

import math
from typing import NamedTuple

import numpy as np

from .._simulate import SimulationError
from ._loss import irls_weights
from ._parameters import Component
from ._references import CHANNELS, PreparedReference

#: Thresholds of the identifiability warnings.
CORRELATION_WARN = 0.95
RELATIVE_ERROR_WARN = 1.0
_EIG_RCOND = 1e-12


class NonFiniteError(SimulationError):
    """The residuals or the Jacobian at a point are not finite (a failed solve)."""


def _check_finite(jac, res, group, refs) -> None:
    bad = ~(np.isfinite(res) & np.all(np.isfinite(jac), axis=1))
    if not bad.any():
        return
    where = sorted({f"{refs[g // 6].name}.{CHANNELS[g % 6]}" for g in group[bad]})
    raise NonFiniteError(
        f"{int(bad.sum())} residual row(s) of {bad.size} have a non-finite residual or "
        f"Jacobian (in {', '.join(where)}): the solve failed there; no covariance"
    )


class Statistics(NamedTuple):
    """Standard errors (natural units; None: undetermined), the correlation matrix, the
    covariance's directions (least determined first), the Gauss-Newton decrement
    (relative loss decrease of a full Gauss-Newton step) and the warnings."""

    errors: list[float | None]
    correlation: np.ndarray
    directions: list[dict]
    decrement: float
    warnings: list[str]
    relative: list[float]  # standard deviation of log p (inf where undetermined)


def _weights(refs: list[PreparedReference], counts: list[float]):
    """Per residual row: ``a = w_r / N_r``, its (reference, channel) group, and whether
    the row is used."""
    a = np.concatenate(
        [np.full(r.ts.size * 6, r.weight / n) for r, n in zip(refs, counts, strict=True)]
    )
    group = np.concatenate([i * 6 + np.tile(np.arange(6), r.ts.size) for i, r in enumerate(refs)])
    used = np.concatenate([r.mask.ravel() for r in refs]) > 0
    return a, group, used


def _residual_variance(res, omega, group, n_p: int) -> np.ndarray:
    """``sigma^2`` per row: its (reference, channel) group's weighted residual variance."""
    dof = max(1.0 - n_p / res.size, 1e-3)
    sigma2 = np.empty_like(res)
    for g in np.unique(group):
        sel = group == g
        sigma2[sel] = np.sum(omega[sel] * res[sel] ** 2) / (sel.sum() * dof)
    return sigma2


def statistics(
    jac, res, refs, counts, loss: str, delta: float, p, names, signed=None
) -> Statistics:
    """Gauss-Newton sandwich covariance in log parameters (in the parameters themselves
    where ``signed``: sensor offsets and biases), and identifiability warnings."""
    n_p = len(names)
    signed = np.zeros(n_p, bool) if signed is None else np.asarray(signed, bool)
    a, group, used = _weights(refs, counts)
    jac, res, a, group = jac[used], res[used], a[used], group[used]
    _check_finite(jac, res, group, refs)
    delta = np.asarray(delta)[used] if np.ndim(delta) else delta
    omega = irls_weights(np, res, loss, delta)
    sigma2 = _residual_variance(res, omega, group, n_p)
    h = jac.T @ (jac * (a * omega)[:, None])
    score = jac.T @ (a * omega * res)
    b = jac.T @ (jac * (a**2 * omega**2 * sigma2)[:, None])
    lam, vec = np.linalg.eigh(h)
    good = lam > _EIG_RCOND * max(float(lam.max()), 1e-300)
    inv = (vec[:, good] / lam[good]) @ vec[:, good].T
    cov = inv @ b @ inv
    # Gauss-Newton decrement: the loss decrease a full Gauss-Newton step would bring.
    decrement = float(score @ inv @ score) / max(float(np.sum(a * omega * res**2)), 1e-300)
    # A parameter touched by an undetermined direction has no finite error.
    null = vec[:, ~good]
    undetermined = np.any(np.abs(null) > 1e-6, axis=1) if null.size else np.zeros(n_p, bool)
    sd_log = np.sqrt(np.maximum(np.diag(cov), 0.0))
    unit = np.where(signed, 1.0, np.abs(p))  # d p / d q
    errors = [None if undetermined[j] else float(unit[j] * sd_log[j]) for j in range(n_p)]
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(sd_log, sd_log)
    corr[~np.isfinite(corr)] = np.nan
    np.fill_diagonal(corr, 1.0)
    labels = [n if s else f"log({n})" for n, s in zip(names, signed, strict=True)]
    directions = _directions(vec[:, ~good], cov, labels, names)
    warnings = _warnings(directions, corr, errors, np.where(signed, 0.0, sd_log), names)
    relative = [math.inf if undetermined[j] else float(sd_log[j]) for j in range(n_p)]
    return Statistics(errors, corr, directions, decrement, warnings, relative)


def residual_sigma(
    res: np.ndarray, refs: list[PreparedReference], counts: list[float], n_p: int
) -> np.ndarray:
    """Per flat residual row, its (reference, channel) group's residual standard
    deviation (as in the covariance; 1 where unused)."""
    _, group, used = _weights(refs, counts)
    sigma = np.ones_like(res)
    var = _residual_variance(res[used], np.ones(int(used.sum())), group[used], n_p)
    sigma[used] = np.sqrt(np.maximum(var, 1e-300))
    return sigma


def _directions(null: np.ndarray, cov: np.ndarray, labels, names) -> list[dict]:
    """The numerically undetermined directions, then the covariance's eigenvectors
    outside them, least determined first."""
    directions = [_direction(null[:, j], math.inf, labels, names) for j in range(null.shape[1])]
    c_lam, c_vec = np.linalg.eigh(cov)
    for j in np.argsort(c_lam)[::-1]:
        if null.size and np.linalg.norm(c_vec[:, j] @ null) > 1e-6:
            continue
        directions.append(_direction(c_vec[:, j], math.sqrt(max(c_lam[j], 0.0)), labels, names))
    return directions


def _direction(v: np.ndarray, sd: float, labels, names) -> dict:
    v = v / np.linalg.norm(v)
    k = int(np.argmax(np.abs(v)))
    if v[k] < 0:
        v = -v
    order = np.argsort(-np.abs(v))
    dominant = [names[i] for i in order if abs(v[i]) >= 0.3] or [names[order[0]]]
    terms = " ".join(f"{v[i]:+.3f} {labels[i]}" for i in order if abs(v[i]) >= 0.05)
    return {
        "relative_std_error": sd if math.isfinite(sd) else None,
        "direction": {n: float(x) for n, x in zip(names, v, strict=True)},
        "combination": terms,
        "dominant": dominant,
    }


def _warnings(directions, corr, errors, sd_log, names) -> list[str]:
    out = []
    for d in directions:
        sd = d["relative_std_error"]
        if sd is None or sd > RELATIVE_ERROR_WARN:
            how = (
                "is not determined at all (a null direction of J^T J)"
                if sd is None
                else f"has relative standard error {sd:.3g}"
            )
            out.append(
                f"the data cannot determine the combination {d['combination']}: it {how}; "
                f"dominant parameters: {', '.join(d['dominant'])} (freeze some, or add data "
                "that separates them)"
            )
    n_p = len(names)
    for i in range(n_p):
        for j in range(i + 1, n_p):
            if np.isfinite(corr[i, j]) and abs(corr[i, j]) > CORRELATION_WARN:
                out.append(
                    f"{names[i]} and {names[j]} are strongly correlated "
                    f"(correlation {corr[i, j]:+.4f}): the data determine mainly a combination"
                )
    for j in range(n_p):
        if errors[j] is None:
            out.append(f"{names[j]}: not determined by the data (no finite standard error)")
        elif sd_log[j] > RELATIVE_ERROR_WARN:
            out.append(
                f"{names[j]}: relative standard error {sd_log[j]:.3g} > {RELATIVE_ERROR_WARN:g}: "
                "poorly determined by the data"
            )
    return out


def bound_warnings(free: list[Component], p: np.ndarray) -> list[str]:
    """Parameters that ended at a bound, where a standard error means nothing."""
    out = []
    for c, v in zip(free, p, strict=True):
        span = c.hi - c.lo if math.isfinite(c.hi) else abs(v)
        if abs(v - c.lo) < 1e-6 * span or (math.isfinite(c.hi) and abs(c.hi - v) < 1e-6 * span):
            out.append(
                f"{c.name} = {v:.6g} sits at its bound: its standard error is not meaningful"
            )
    return out


def rms(refs: list[PreparedReference], preds) -> dict:
    """Per reference, per channel: the RMS of model minus data over the values used by
    the fit, in channel units."""
    out = {}
    for r, pred in zip(refs, preds, strict=True):
        pred = np.asarray(pred)
        out[r.name] = {}
        for c in r.channels:
            j = CHANNELS.index(c)
            used = r.mask[:, j] > 0
            diff = pred[used, j] - r.obs[used, j]
            value = float(np.sqrt(np.mean(diff**2))) if used.any() else math.nan
            # None where unused, or where the run failed (a NaN prediction).
            out[r.name][c] = value if math.isfinite(value) else None
    return out
