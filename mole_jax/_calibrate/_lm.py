"""Levenberg-Marquardt on a batch of fits at once: the default optimiser.

The loss is a sum of (robust) squares of residuals (`_problem`), so the forward-mode
Jacobian ``J = d res / d u`` that the statistics need anyway gives a Gauss-Newton model
of it for free, and one compiled program (residuals and Jacobian, `_problem`) serves the
fit, the statistics, multi-start fits and profiles. Each iteration is one call of that
program for every member of the batch (the starting points of a multi-start fit, the
grid points of a profile; one member for a plain fit).

**Step.** With row weights ``a_k`` (``w_r / N_r``, `_problem`) and IRLS weights
``omega_k = rho'(r_k) / (2 r_k)`` (1 for ``"l2"``; Huber's and Cauchy's quadratic
majorisers otherwise, so a step that lowers the model lowers the loss)::

    H = J^T diag(a omega) J,   g = J^T diag(a omega) r      (dL/du = 2 g)
    (H + lambda D) delta = -g

``D`` is the running maximum of ``diag(H)`` (Moré's scaling: invariant to the units of
``u``). Each component of a step is clipped to `MAX_STEP` (a factor ``e`` in a
log-transformed parameter): where the data hardly determine a parameter, ``H`` barely
damps it, and an early Gauss-Newton step would throw it to a bound and the fit into
another basin (measured on ``calibration/all_gains.toml``:
without the cap the lateral gains went to their bounds and the fit ended in a local
minimum with a 30 % higher loss). The step is accepted
if the loss decreases; ``lambda`` then shrinks by ``max(1/3, 1 - (2 rho - 1)^3)`` with
``rho`` the ratio of actual to predicted decrease (Nielsen's rule), and otherwise grows
by ``nu`` (2, doubling on each rejection in a row). A trial whose run fails (solver
failure, non-finite state) or whose residuals or Jacobian are not finite counts as a
rejection; a member whose start is such a point is reported and not stepped. Non-finite
values never reach LAPACK: such members get a zero step and a NaN decrement.

**Convergence** (`Convergence` options, the same as the other optimisers'): a member has
converged when, after an accepted step, the Gauss-Newton decrement ``g^T H^+ g / L``
(the relative decrease a full Gauss-Newton step would still bring) is below ``ftol``, or
the gradient is below ``gtol L``, or the relative loss change stays below ``ftol`` for
``patience`` steps; when a step is rejected while the decrement is below the loss's
roughness (`NOISE_FLOOR`, 1e-6: below it, rejected steps only spend evaluations, as
on ``calibration/joint.toml`` at its minimum); and when no step decreases the loss
(``lambda`` past `LAMBDA_MAX`) while a full Gauss-Newton step would gain less than
`STALL_DECREMENT` of the loss (0.1 %, the final check's `GN_DECREMENT_TOL`): adaptive
solver steps make the loss rough at about 1e-6 relative, and along directions the data
barely determine, the Gauss-Newton model's small predicted gains are not resolvable (on
``calibration/all_gains.toml`` the fit stalls with a predicted gain of 1e-3 to 1e-5, at
the same loss). Otherwise the step budget ends it.
"""

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from .._progress import AbstractProgressMeter
from ._convergence import GN_DECREMENT_TOL, NOISE_FLOOR, Convergence
from ._loss import irls_weights, rho

#: Initial ``lambda`` relative to the largest diagonal entry of ``H`` (Nielsen's tau).
TAU = 1e-3
#: A member whose ``lambda`` grows past this without an accepted step has stalled.
LAMBDA_MAX = 1e12
#: The longest step in any component of ``u``.
MAX_STEP = 1.0
#: A stalled member (no step decreases the loss) has converged if a full Gauss-Newton
#: step would gain less than this fraction of the loss: the final check's.
STALL_DECREMENT = GN_DECREMENT_TOL


class Evaluation(NamedTuple):
    """A batch of evaluated points: residuals ``(B, M)``, ``d res / d u`` ``(B, M, P)``,
    per-reference predictions ``(B, n_r, 6)``, the run's ok flag ``(B,)``, and
    ``d res / d log p`` (the statistics' Jacobian)."""

    res: np.ndarray
    jac: np.ndarray
    preds: list
    ok: np.ndarray
    jac_log: np.ndarray

    def select(self, other: "Evaluation", sel: np.ndarray) -> "Evaluation":
        """Members ``sel`` from ``other``, the rest from this one."""

        def pick(a, b):
            return np.where(sel.reshape((-1,) + (1,) * (a.ndim - 1)), b, a)

        return Evaluation(
            pick(self.res, other.res),
            pick(self.jac, other.jac),
            [pick(a, b) for a, b in zip(self.preds, other.preds, strict=True)],
            pick(self.ok, other.ok),
            pick(self.jac_log, other.jac_log),
        )

    def member(self, b: int) -> "Evaluation":
        """Member ``b`` as a batch of one."""
        return Evaluation(
            self.res[b : b + 1],
            self.jac[b : b + 1],
            [p[b : b + 1] for p in self.preds],
            self.ok[b : b + 1],
            self.jac_log[b : b + 1],
        )


Evaluate = Callable[[np.ndarray], Evaluation]


@dataclasses.dataclass(frozen=True)
class LeastSquares:
    """The batch's objective: row weights ``a`` (``(M,)`` or ``(B, M)``), the robust loss
    and its ``delta`` (a scalar or per row), and per member which parameters are held
    (``(B, P)`` booleans; a profile holds its parameter at each grid value)."""

    weights: np.ndarray
    loss: str = "l2"
    delta: float | np.ndarray = 0.1
    held: np.ndarray | None = None

    def value(self, res: np.ndarray) -> np.ndarray:
        """``L`` per member."""
        return np.sum(self.weights * rho(np, res, self.loss, self.delta), axis=-1)

    def model(self, res: np.ndarray, jac: np.ndarray):
        """``(H, g)`` per member (held parameters' rows and columns removed, as
        identity rows: their step is 0)."""
        w = self.weights * irls_weights(np, res, self.loss, self.delta)
        h = np.einsum("bmi,bm,bmj->bij", jac, w, jac)
        g = np.einsum("bmi,bm,bm->bi", jac, w, res)
        if self.held is not None:
            held = self.held
            keep = (~held).astype(float)
            h = h * keep[:, :, None] * keep[:, None, :]
            g = g * keep
            idx = np.arange(h.shape[-1])
            h[:, idx, idx] += held.astype(float)
        return h, g


class Trace(NamedTuple):
    """What a batch fit found, per member: the final point and its evaluation, the loss
    per iteration (the first is the start), the verdicts, reasons and accepted steps;
    and the program calls made."""

    u: np.ndarray
    value: np.ndarray
    evaluation: Evaluation
    history: list[list[float]]
    converged: np.ndarray
    reasons: list[str]
    steps: np.ndarray
    iterations: int
    evaluations: int
    warnings: list[str]
    #: Whether each member's start could be stepped from (`finite_members`): the
    #: others are reported (`START_FAILED`), not fitted.
    feasible: np.ndarray


#: The reason of a member that cannot be stepped from its start.
START_FAILED = "the run fails at the starting values (or its Jacobian is not finite)"

#: Directions of ``H`` whose curvature is below this fraction of the largest are left out
#: of the Gauss-Newton decrement: the data do not determine them (their relative
#: standard error is above ~1e4 that of the best determined), and the gradient's noise
#: (adaptive solver steps) along them would pass for a predicted decrease.
DECREMENT_RCOND = 1e-8


def gn_decrement(h: np.ndarray, g: np.ndarray, value: np.ndarray) -> np.ndarray:
    """``g^T H^+ g / L`` per member (the relative decrease of a full Gauss-Newton step),
    over the directions `DECREMENT_RCOND` keeps; NaN for a member whose ``H``, ``g`` or
    ``L`` is not finite (a failed run: no Gauss-Newton model), which no convergence test
    passes."""
    out = np.full(len(value), np.nan)
    for b in range(len(value)):
        if not _finite_model(h[b], g[b], value[b]):
            continue  # LAPACK's SVD does not converge on NaN (and prints DLASCL errors)
        try:
            step = np.linalg.lstsq(h[b], g[b], rcond=DECREMENT_RCOND)[0]
        except np.linalg.LinAlgError:
            continue
        out[b] = float(g[b] @ step) / max(float(value[b]), 1e-300)
    return out


def _finite_model(h, g, value) -> bool:
    return bool(np.all(np.isfinite(h)) and np.all(np.isfinite(g)) and np.all(np.isfinite(value)))


def finite_members(ev: Evaluation, value: np.ndarray, h: np.ndarray, g: np.ndarray) -> np.ndarray:
    """``(B,)``: the members whose run is ok and whose loss, residuals, Jacobian and
    Gauss-Newton model ``(H, g)`` are all finite (only these may be stepped from, or
    accepted as a trial). ``H`` is checked too: the finite but huge tangents of a stiff
    solve overflow ``J^T J``."""
    rows = np.all(np.isfinite(ev.res), axis=1) & np.all(np.isfinite(ev.jac), axis=(1, 2))
    model = np.all(np.isfinite(h), axis=(1, 2)) & np.all(np.isfinite(g), axis=1)
    return np.asarray(ev.ok, bool) & np.isfinite(value) & rows & model


def _sanitised(h, g, good):
    """``H`` and ``g`` with the members not ``good`` replaced by ``(I, 0)``: a zero step,
    so that no NaN or inf reaches LAPACK (those members are not stepped anyway)."""
    h, g = h.copy(), g.copy()
    bad = ~good
    h[bad] = np.eye(h.shape[-1])
    g[bad] = 0.0
    return h, g


def _solve(h: np.ndarray, d: np.ndarray, lam: np.ndarray, g: np.ndarray) -> np.ndarray:
    """``(H + lambda diag(D)) delta = -g`` per member; a zero step where the system is
    not finite or cannot be solved (the trial is then the current point, not a
    decrease: a rejection)."""
    a = h + lam[:, None, None] * (d[:, :, None] * np.eye(h.shape[-1]))
    out = np.zeros_like(g)
    for b in range(len(g)):
        if not _finite_model(a[b], g[b], 0.0):
            continue
        try:
            out[b] = -np.linalg.solve(a[b], g[b])
        except np.linalg.LinAlgError:
            try:
                out[b] = -np.linalg.lstsq(a[b], g[b], rcond=None)[0]
            except np.linalg.LinAlgError:
                continue
    out[~np.isfinite(out)] = 0.0
    return out


def _model(objective: LeastSquares, ev: Evaluation):
    """`LeastSquares.model`, quietly: members whose run failed give NaN, left unused."""
    with np.errstate(invalid="ignore", over="ignore"):
        return objective.model(ev.res, ev.jac)


def _few(active: int, batch: int) -> bool:
    """Whether ``active`` members of a batch of ``batch`` are cheaper one at a time: a
    batch's call costs about as much as single calls for half its members, so up to
    about half the batch."""
    return batch > 1 and 0 < active <= batch // 2


def evaluate_one_at_a_time(single: Evaluate, u: np.ndarray) -> Evaluation:
    """The evaluation of the batch ``u`` by ``single``, one point after another."""
    parts = [single(u[b : b + 1]) for b in range(u.shape[0])]

    def cat(rows):
        return np.concatenate(rows, axis=0)

    return Evaluation(
        cat([p.res for p in parts]),
        cat([p.jac for p in parts]),
        [cat([p.preds[i] for p in parts]) for i in range(len(parts[0].preds))],
        cat([p.ok for p in parts]),
        cat([p.jac_log for p in parts]),
    )


def _evaluate_members(
    single: Evaluate, u: np.ndarray, active: np.ndarray, current: Evaluation
) -> Evaluation:
    """`current` with the rows of the ``active`` members replaced by ``single`` at their
    points ``u`` (the inactive members' ``u`` are the points `current` holds)."""
    res, jac, jac_log = current.res.copy(), current.jac.copy(), current.jac_log.copy()
    preds, ok = [p.copy() for p in current.preds], current.ok.copy()
    for b in np.flatnonzero(active):
        one = single(u[b : b + 1])
        res[b], jac[b], jac_log[b], ok[b] = one.res[0], one.jac[0], one.jac_log[0], one.ok[0]
        for p, q in zip(preds, one.preds, strict=True):
            p[b] = q[0]
    return Evaluation(res, jac, preds, ok, jac_log)


def levenberg_marquardt(
    evaluate: Evaluate,
    u0: np.ndarray,
    objective: LeastSquares,
    steps: int,
    rule: Convergence,
    meter: AbstractProgressMeter,
    *,
    label: str = "optimising (Levenberg-Marquardt)",
    measure: str = "loss",
    first: Evaluation | None = None,
    callback: Callable | None = None,
    single: Evaluate | None = None,
    one_at_a_time: bool = False,
    damping: float | None = None,
) -> Trace:
    """Minimise `objective` from each row of ``u0`` ``(B, P)`` (see the module docstring).

    ``label`` names the meter's task, ``measure`` the objective's value on it (``"loss"``:
    the fit's, ``L``; a profile's is the noise model's ``"chi2"``, on another scale).
    ``first``: the evaluation at ``u0`` if already made. Members whose run fails at the
    start are reported (``reasons``) and not stepped. ``callback(k, L, max |dL/du|)``
    after each iteration (the best member's). ``single``: an `Evaluate` of one point
    (a batch of one) that is cheap to call, e.g. already compiled: once few members are
    still active (`_few`), they are evaluated one by one with it, not as the whole batch
    (the others' trials are their current points, whose evaluation is known). A batch
    fit ends when its slowest member does, and a profile's last members creep on alone.
    ``one_at_a_time``: evaluate the active members with ``single`` from the first
    iteration (where the batch's own program is not compiled: it never is then).
    ``damping``: the initial ``lambda`` of every member (default: ``TAU max diag(H)``).
    """
    u = np.array(u0, dtype=float, copy=True)
    n_b = u.shape[0]
    ev = first if first is not None else evaluate(u)
    calls = 0 if first is not None else 1
    value = objective.value(ev.res)
    h, g = _model(objective, ev)
    ok = finite_members(ev, value, h, g)
    h, g = _sanitised(h, g, ok)
    feasible = ok.copy()
    m = _Members(n_b, np.maximum(np.diagonal(h, axis1=1, axis2=2), 1e-300), ok, steps, damping)
    history = [[float(v)] for v in value]
    k = 0
    if steps:
        meter.init(label, total=steps, unit="steps")
    try:
        for k in range(1, steps + 1):
            if not m.active.any():
                k -= 1
                break
            delta = _solve(h, m.d, m.lam, g)
            # Clipped per component: shortening the whole step instead would let one
            # parameter sliding into a saturated transform stall all the others.
            delta = np.clip(delta, -MAX_STEP, MAX_STEP)
            delta[~m.active] = 0.0
            # Predicted decrease of the (majorising) Gauss-Newton model.
            predicted = -(
                2 * np.einsum("bi,bi->b", g, delta) + np.einsum("bi,bij,bj->b", delta, h, delta)
            )
            trial = u + delta
            if single is not None and (one_at_a_time or _few(int(m.active.sum()), n_b)):
                tev = _evaluate_members(single, trial, m.active, ev)
            else:
                tev = evaluate(trial)
            calls += 1
            tvalue = objective.value(tev.res)
            # A trial whose run failed, or whose residuals or Jacobian are not finite,
            # is a rejection like a loss increase: no NaN enters the model.
            th, tg = _model(objective, tev)
            better = m.active & finite_members(tev, tvalue, th, tg) & (tvalue < value)
            m.damp(better, value, tvalue, predicted, rule)
            if better.any():
                sel = better
                u[sel] = trial[sel]
                value[sel] = tvalue[sel]
                ev = ev.select(tev, sel)
                h[sel], g[sel] = th[sel], tg[sel]
                m.d[sel] = np.maximum(m.d[sel], np.diagonal(h[sel], axis1=1, axis2=2))
            for b in np.flatnonzero(m.active):
                history[b].append(float(value[b]))
            m.judge(better, gn_decrement(h, g, value), g, value, rule)
            best = int(np.argmin(np.where(ok, value, np.inf)))
            meter.step(k, f"{measure} {value[best]:.4g}")
            if callback is not None:
                callback(k, float(value[best]), float(np.max(np.abs(2 * g[best]))))
    finally:
        if steps:
            best = int(np.argmin(np.where(ok, value, np.inf)))
            meter.close(f"{k} iterations, {measure} {value[best]:.4g}: {m.reasons[best]}")
    return Trace(u, value, ev, history, m.converged, m.reasons, m.accepted, k, calls, [], feasible)


class _Members:
    """Each member's damping (``lambda``, its growth ``nu``, the scaling ``D``), its
    count of accepted steps and of quiet ones in a row, and its verdict (active,
    converged, the reason)."""

    def __init__(self, n_b, d, ok, steps, damping=None):
        self.d = d
        self.lam = TAU * d.max(axis=1) if damping is None else np.full(n_b, float(damping))
        self.nu = np.full(n_b, 2.0)
        self.active = ok.copy()
        self.converged = np.zeros(n_b, bool)
        self.reasons = ["step budget" if steps else "steps = 0: evaluated at the start"] * n_b
        for b in np.flatnonzero(~ok):
            self.reasons[b] = START_FAILED
        self.quiet = np.zeros(n_b, int)
        self.accepted = np.zeros(n_b, int)

    def damp(self, better, value, tvalue, predicted, rule: Convergence) -> None:
        """After a trial: an accepted member's ``lambda`` shrinks by Nielsen's rule, a
        rejected one's grows by ``nu`` (doubling on each rejection in a row)."""
        for b in np.flatnonzero(self.active):
            if better[b]:
                # Capped at 1 (a decrease beyond the model's: the same 1/3), so that a
                # tiny predicted decrease cannot overflow the cube.
                ratio = min((value[b] - tvalue[b]) / max(predicted[b], 1e-300), 1.0)
                self.lam[b] *= max(1 / 3, 1 - (2 * ratio - 1) ** 3)
                self.nu[b] = 2.0
                rel = (value[b] - tvalue[b]) / max(tvalue[b], 1e-300)
                self.quiet[b] = self.quiet[b] + 1 if rel < rule.ftol else 0
                self.accepted[b] += 1
            else:
                self.lam[b] *= self.nu[b]
                self.nu[b] *= 2

    def judge(self, better, decrement, g, value, rule: Convergence) -> None:
        """Stop the members that have converged or stalled (module docstring)."""
        for b in np.flatnonzero(self.active):
            stop, converged = self._stop(b, better[b], decrement[b], g[b], value[b], rule)
            if stop is not None:
                self.reasons[b], self.converged[b] = stop, converged
                self.active[b] = False

    def _stop(self, b, better, decrement, g, value, rule) -> tuple[str | None, bool]:
        if better:
            if decrement < rule.ftol:
                return "Gauss-Newton decrement below ftol", True
            if np.max(np.abs(2 * g)) < rule.gtol * value:
                return "gradient below gtol", True
            if self.quiet[b] >= rule.patience:
                return f"relative loss change < ftol for {rule.patience} steps", True
            return None, False
        if decrement < NOISE_FLOOR:
            # A rejected step where a full Gauss-Newton step would gain less than the
            # loss's roughness: nothing left to resolve (growing lambda to LAMBDA_MAX
            # would only spend about ten more evaluations).
            return (
                f"no step decreases the loss (a Gauss-Newton step would gain "
                f"{decrement:.1e} of it: below the loss's resolution)"
            ), True
        if self.lam[b] > LAMBDA_MAX * max(self.d[b].max(), 1e-300):
            at_floor = decrement < STALL_DECREMENT
            gain = (
                f" (a Gauss-Newton step would gain {decrement:.1e} of it: at the loss's resolution)"
                if at_floor
                else f" (a Gauss-Newton step would still gain {decrement:.1e} of it)"
            )
            return "no step decreases the loss" + gain, bool(at_floor)
        return None, False
