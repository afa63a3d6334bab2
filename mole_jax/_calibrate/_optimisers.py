"""The optimisers, on the transformed parameters ``u`` (`_transforms`): Adam and L-BFGS as
step functions over `typing.NamedTuple` states, driven by one loop (`optimise`) with one
convergence rule (`Convergence`). Each evaluation is one call of the compiled
value-and-gradient (parameters as data), on the host.

- `Adam`: ``optax.scale_by_adam`` times a learning rate with a cosine decay
  from ``learning_rate`` (default 0.05, i.e. about 5 % relative change per step in log
  space) to 1 % of it over the step budget (``optax.cosine_decay_schedule``; ``schedule =
  "exponential"``: ``optax.exponential_decay``, halving every quarter of the budget;
  ``"constant"``). A step whose run fails is undone and the learning rate halved.
- `LBFGS`: the L-BFGS direction of ``optax.scale_by_lbfgs`` (memory 10), first in ``u``
  itself and, from where that stalls, in coordinates whitened by the Gauss-Newton Hessian
  ``H = 2 J^T W J`` of the loss (``u = u_s + C z``, ``C^T H C = I`` over the directions
  the data determine, `Whitening`), with a line search for the strong Wolfe conditions on
  the host (bracketing, then zoom by safeguarded cubic interpolation: Nocedal & Wright,
  *Numerical Optimization*, Algorithms 3.5-3.6; stopped early where the loss is rough at
  the scale of its trials, `_WolfeSearch`), each trial one call of the compiled
  program that gives the loss and gradient, whose gradient the curvature condition reads
  at no extra cost (``optax.lbfgs``'s in-graph zoom line search would compile the solve
  and its gradient a second time). The curvature condition keeps every pair L-BFGS
  stores positive definite (``s.y > 0``); where the search ends on a point that only
  decreases the loss, the memory is cleared before the next direction.
  By default (`LBFGS.gradient` ``"forward"``) the loss and gradient ``2 J^T W r`` come from
  the forward-mode Jacobian program that the statistics need anyway (`GaussNewton`), so
  that the fit compiles one program; ``"reverse"`` takes them from the reverse-mode
  gradient and evaluates the Jacobian only where the preconditioner is refreshed.

  Why the whitening: the loss's curvature spans ten decades along the directions the data
  barely determine (``calibration/joint.toml``: Gauss-Newton eigenvalues from 1e-9 to 4 at
  the start), and the plain L-BFGS model of it, built from ten gradient differences,
  underestimates the steps along the valley floor so far that their predicted gain sinks
  into the loss's roughness (1e-6 relative): there it stopped 1.4 % above the minimum,
  with the line search finding no decrease and the Gauss-Newton decrement at 1 %. In the
  whitened coordinates the first direction is the Gauss-Newton step, and L-BFGS corrects
  the Gauss-Newton model from its gradient differences. Where L-BFGS stalls (no decrease,
  a predicted decrease below ``ftol``, or a step that gains less than the loss's
  roughness, `NOISE_FLOOR`) the whitening is computed at the current point and the memory
  cleared; where it stalls again at the point it was computed at, the fit stops, converged
  if a Gauss-Newton step would gain less than `STALL_DECREMENT` (0.1 %)
  of the loss (`_lm`'s rule). The first trial of each line search moves no component of
  ``u`` by more than `LBFGS.first_step` (1: a factor ``e`` of a log-transformed
  parameter), as `_lm` caps its steps: along an undetermined direction the whitened step
  would otherwise throw the parameter to a bound and the fit into another basin.
"""

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._progress import AbstractProgressMeter
from ._convergence import NOISE_FLOOR, Convergence
from ._lm import DECREMENT_RCOND, STALL_DECREMENT, LeastSquares, finite_members, gn_decrement
from ._options import LBFGS, Adam

Evaluate = Callable[[np.ndarray], tuple[float, np.ndarray, bool]]  # u -> (L, dL/du, ok)
Hessian = Callable[[np.ndarray], np.ndarray | None]  # u -> Gauss-Newton d2L/du2


def _standard_promotion(fn):
    """Run ``fn`` under JAX's standard dtype promotion: optax's L-BFGS mixes int32 and
    int64 indices, which strict promotion (the test suite's setting) rejects."""

    def wrapped(*args):
        with jax.numpy_dtype_promotion("standard"):
            return fn(*args)

    return wrapped


_ADAM = optax.scale_by_adam()
_LBFGS = optax.scale_by_lbfgs()
_adam_update = _standard_promotion(jax.jit(_ADAM.update))
_lbfgs_update = _standard_promotion(jax.jit(_LBFGS.update))


class Point(NamedTuple):
    """An evaluated point: ``u``, the loss ``L(u)`` and ``dL/du``."""

    u: np.ndarray
    value: float
    grad: np.ndarray


class Outcome(NamedTuple):
    """What one step did.

    - `moved`: it went to a new point (the state's).
    - `counted`: it counts in the step budget and the loss history (False: the optimiser
      stopped before stepping).
    - `stop`: why the fit ends here (None: it goes on); `converged`: whether that is
      convergence.
    - `warning`: a line for the result's warnings.
    """

    moved: bool = False
    counted: bool = True
    stop: str | None = None
    converged: bool = False
    warning: str | None = None

    @classmethod
    def stopped(cls, reason: str, converged: bool) -> "Outcome":
        """The optimiser stops before stepping."""
        return cls(counted=False, stop=reason, converged=converged)


def learning_rate_schedule(kind: str, lr0: float, steps: int) -> optax.Schedule:
    """Adam's learning rate by step: cosine from ``lr0`` to ``lr0/100`` over ``steps``,
    exponential halving every ``steps/4``, or constant."""
    n = max(steps, 1)
    if kind == "cosine":
        return optax.cosine_decay_schedule(lr0, n, alpha=0.01)
    if kind == "exponential":
        return optax.exponential_decay(lr0, n / 4, 0.5)
    return optax.constant_schedule(lr0)


class AdamState(NamedTuple):
    point: Point
    opt_state: optax.OptState
    factor: float  # on the scheduled learning rate: halved after each failed run


@dataclasses.dataclass(frozen=True)
class AdamStepper:
    """`Adam`'s steps: a learning-rate schedule; a failed run halves the rate."""

    evaluate: Evaluate
    learning_rate: optax.Schedule

    def init(self, start: Point) -> AdamState:
        return AdamState(start, _ADAM.init(jnp.asarray(start.u)), 1.0)

    def step(self, state: AdamState, k: int) -> tuple[AdamState, Outcome]:
        lr = float(self.learning_rate(k - 1)) * state.factor
        d, opt_state = _adam_update(jnp.asarray(state.point.grad), state.opt_state)
        trial = state.point.u - lr * np.asarray(d)
        value, grad, ok = self.evaluate(trial)
        if ok:
            return AdamState(Point(trial, value, grad), opt_state, state.factor), Outcome(True)
        factor = state.factor * 0.5
        gave_up = "the run fails near the current parameters" if factor < 1e-6 else None
        warning = f"step {k}: the run failed; step undone, learning rate halved"
        return state._replace(factor=factor), Outcome(stop=gave_up, warning=warning)


class Whitening(NamedTuple):
    """The coordinates L-BFGS works in: ``u = origin + C z``."""

    origin: np.ndarray
    c: np.ndarray

    @classmethod
    def identity(cls, u: np.ndarray) -> "Whitening":
        return cls(u.copy(), np.eye(u.size))

    @classmethod
    def at(cls, u: np.ndarray, hessian: np.ndarray | None) -> "Whitening":
        """``C = V diag(1 / sqrt(w))`` from the eigen-decomposition ``V diag(w) V^T`` of the
        Gauss-Newton ``hessian`` at ``u``, each ``w`` at least `DECREMENT_RCOND` of the
        largest (the directions the data do not determine keep a finite scale); the
        identity where there is no usable Hessian."""
        if hessian is None or not np.all(np.isfinite(hessian)):
            return cls.identity(u)
        w, v = np.linalg.eigh(0.5 * (hessian + hessian.T))
        top = float(np.max(w)) if w.size else 0.0
        if not top > 0:
            return cls.identity(u)
        return cls(u.copy(), v / np.sqrt(np.maximum(w, DECREMENT_RCOND * top)))

    def z(self, u: np.ndarray) -> np.ndarray:
        return np.linalg.solve(self.c, u - self.origin)


class LBFGSState(NamedTuple):
    point: Point
    opt_state: optax.OptState
    whitening: Whitening
    #: Clear the L-BFGS memory before the next direction: the last step's pair has
    #: ``s.y <= 0`` (its line search ended without the curvature condition).
    reset: bool = False
    #: The whitening was computed at this point (a stall here ends the fit).
    fresh: bool = True
    #: The last step gained less than the loss's roughness (`NOISE_FLOOR`).
    tiny: bool = False


#: Strong Wolfe constants: sufficient decrease and curvature (Nocedal & Wright's for
#: quasi-Newton methods); at most this many evaluations per line search (in a flat valley
#: the curvature condition is seldom met within the loss's roughness: a longer search
#: spends evaluations on gains of 1e-6 of the loss, and then its lowest point is taken).
WOLFE_C1, WOLFE_C2, LINE_SEARCH_EVALS = 1e-4, 0.9, 15
#: Once a trial decreases the loss enough, at most this many more trials seek the
#: curvature condition before that point is taken (`_WolfeSearch`).
CURVATURE_TRIALS = 3


@dataclasses.dataclass(frozen=True)
class LBFGSStepper:
    """`LBFGS`'s steps: the L-BFGS direction in coordinates whitened by ``hessian`` (the
    identity without one), with a strong-Wolfe line search whose first trial moves no
    component of ``u`` by more than ``first_step``."""

    evaluate: Evaluate
    rule: Convergence
    first_step: float = 1.0
    hessian: Hessian | None = None

    def init(self, start: Point) -> LBFGSState:
        # Plain L-BFGS first: far from the minimum the start's Hessian misleads (whitened
        # from the start, the fits ended in other local minima, up to 19 % higher).
        return LBFGSState(
            start, _LBFGS.init(jnp.zeros_like(start.u)), Whitening.identity(start.u), fresh=False
        )

    def _whitening(self, u: np.ndarray) -> Whitening:
        if self.hessian is None:
            return Whitening.identity(u)
        return Whitening.at(u, self.hessian(u))

    def step(self, state: LBFGSState, k: int) -> tuple[LBFGSState, Outcome]:
        if self.hessian is not None and state.tiny:
            # A step within the loss's roughness: a stall, after the whitening is fresh.
            if state.fresh:
                return state, self._stalled(state, "steps gain less than the loss's roughness")
            state = self._refreshed(state)
        while True:
            out = self._step(state)
            if isinstance(out[1], Outcome) or self.hessian is None:
                return out
            # Stalled (``out[1]`` the reason): refresh the whitening here and retry, or
            # stop where it was refreshed already.
            state, reason = out
            if state.fresh:
                return state, self._stalled(state, reason)
            state = self._refreshed(state)

    def _refreshed(self, state: LBFGSState) -> LBFGSState:
        """The whitening at the current point, the memory cleared."""
        w = self._whitening(state.point.u)
        return LBFGSState(state.point, _LBFGS.init(jnp.asarray(w.z(state.point.u))), w)

    def _stalled(self, state: LBFGSState, reason: str) -> Outcome:
        """Stopped at the point the whitening was refreshed at: converged if a
        Gauss-Newton step would gain less than `STALL_DECREMENT` of the loss."""
        u, value, grad = state.point
        h = self.hessian(u)
        decrement = (
            np.nan
            if h is None
            else float(gn_decrement(0.5 * h[None], 0.5 * grad[None], np.array([value]))[0])
        )
        good = bool(decrement < STALL_DECREMENT)
        return Outcome.stopped(f"{reason}; Gauss-Newton decrement {decrement:.2g}", good)

    def _step(self, state: LBFGSState):
        """One L-BFGS step: ``(state, Outcome)``, or ``(state, reason)`` where it stalls
        (a whitening to refresh)."""
        u, value, grad = state.point
        if self.rule.small_gradient(value, grad):
            return state, Outcome.stopped("gradient below gtol", True)
        c = state.whitening.c
        z = state.whitening.z(u)
        opt_state = _LBFGS.init(jnp.asarray(z)) if state.reset else state.opt_state
        gz = c.T @ grad
        dz, opt_state = _lbfgs_update(jnp.asarray(gz), opt_state, jnp.asarray(z))
        dz, slope = _descent(gz, np.asarray(dz))
        d = c @ dz
        # Predicted decrease of a full quasi-Newton step: converged when negligible.
        if self.rule.small_decrease(0.5 * slope, value):
            if self.hessian is None:
                return state, Outcome.stopped("predicted decrease below ftol", True)
            return state, "predicted decrease below ftol"
        found = self._line_search(state.point, d, slope)
        if found is None:
            # At the loss's noise floor no step decreases it: converged if little was
            # left to gain.
            at_floor = 0.5 * slope < NOISE_FLOOR * value
            reason = "line search found no decrease" + (
                " (predicted decrease < 1e-6 of the loss: at its noise floor)" if at_floor else ""
            )
            if self.hessian is None:
                return state, Outcome.stopped(reason, at_floor)
            return state, reason
        s_, y_ = state.whitening.z(found.u) - z, c.T @ (found.grad - grad)
        reset = not float(s_ @ y_) > 1e-12 * np.linalg.norm(s_) * np.linalg.norm(y_)
        tiny = value - found.value < NOISE_FLOOR * value
        # A point reached from a fresh whitening by a step within the loss's roughness
        # counts as that point (a second such step there ends the fit).
        fresh = state.fresh and tiny
        moved = LBFGSState(found, opt_state, state.whitening, reset, fresh, tiny)
        return moved, Outcome(True)

    def _line_search(self, point: Point, d: np.ndarray, slope: float) -> Point | None:
        """A point ``u - eta d`` satisfying the strong Wolfe conditions along
        ``phi(eta) = L(u - eta d)``: ``phi(eta) <= phi(0) + c1 eta phi'(0)`` and
        ``|phi'(eta)| <= c2 |phi'(0)|``, with ``phi'(0) = -g.d < 0``; from ``eta = 1``
        (shortened so that no component of ``u`` moves more than ``first_step``),
        doubling while the loss still falls steeply, then zooming. A trial whose run fails
        is treated as too long a step. Returns the lowest point with sufficient decrease
        if the evaluations run out before the curvature condition holds, None if none
        decreased the loss enough."""
        search = _WolfeSearch(self.evaluate, point, d, -slope)
        longest = float(np.max(np.abs(d))) if d.size else 0.0
        eta = min(1.0, self.first_step / longest) if longest > 0 else 1.0
        return search.run(eta)


class _WolfeSearch:
    """One strong-Wolfe line search (Nocedal & Wright, Algorithms 3.5 and 3.6), which
    stops early where the loss is rough at the scale of its trials.

    The loss is a solve's output under adaptive step sizes: along a direction it is
    smooth down to a roughness (on ``calibration/joint.toml`` near its minimum, about 1e-5
    to 1e-4 of the loss), below which bisecting a bracket only samples that roughness.
    There a search used to spend its whole budget: 11 of 60 searches of an L-BFGS fit
    took 15 trials each, 165 of its 235 evaluations, for gains of at most 3e-5 of the
    loss or none. So:

    - shrinking the step from a trial that failed sufficient decrease, a shorter trial
      that is no lower than it means the values no longer follow ``phi(0) + eta phi'(0)
      + O(eta^2)`` (on a smooth ``phi`` with ``phi'(0) < 0`` the excess over ``phi(0)``
      falls toward ``eta phi'(0)`` as ``eta`` shrinks): the search stops, returning its
      lowest point with sufficient decrease if any (None: no decrease, which the caller
      treats as a stall);
    - with a point of sufficient decrease in hand, at most `CURVATURE_TRIALS` more trials
      seek the curvature condition, then that point is taken (as when the budget ends).
    """

    def __init__(self, evaluate: Evaluate, point: Point, d: np.ndarray, dphi0: float):
        self.evaluate, self.point, self.d, self.dphi0 = evaluate, point, d, dphi0
        self.evals = 0
        self.best: Point | None = None  # the lowest point with sufficient decrease
        self._found_at: int | None = None  # evaluations when `best` was first set

    def _at(self, eta: float) -> tuple[float, float, Point | None]:
        """``phi(eta)``, ``phi'(eta)`` and the point (``inf``, 0, None if the run fails)."""
        self.evals += 1
        trial = self.point.u - eta * self.d
        value, grad, ok = self.evaluate(trial)
        if not (ok and np.isfinite(value) and np.all(np.isfinite(grad))):
            return np.inf, 0.0, None
        p = Point(trial, value, grad)
        if self._armijo(eta, value) and (self.best is None or value < self.best.value):
            self.best = p
            if self._found_at is None:
                self._found_at = self.evals
        return value, -float(grad @ self.d), p

    def _spent(self) -> bool:
        """The budget is used up, or the curvature trials after a sufficient decrease."""
        return self.evals >= LINE_SEARCH_EVALS or (
            self._found_at is not None and self.evals - self._found_at >= CURVATURE_TRIALS
        )

    def _armijo(self, eta: float, value: float) -> bool:
        return value <= self.point.value + WOLFE_C1 * eta * self.dphi0

    def _curvature(self, dphi: float) -> bool:
        return abs(dphi) <= -WOLFE_C2 * self.dphi0

    def run(self, eta: float) -> Point | None:
        lo = (0.0, self.point.value, self.dphi0)
        while self.evals < LINE_SEARCH_EVALS:
            phi, dphi, p = self._at(eta)
            if p is None:
                eta = 0.5 * (lo[0] + eta)  # a failed run: too far, come back
                continue
            if not self._armijo(eta, phi) or (lo[0] > 0 and phi >= lo[1]):
                return self._zoom(lo, (eta, phi, dphi))
            if self._curvature(dphi):
                return p
            if dphi >= 0:
                return self._zoom((eta, phi, dphi), lo)
            lo, eta = (eta, phi, dphi), 2.0 * eta
        return self.best

    def _zoom(self, lo, hi) -> Point | None:
        """Shrink the bracket ``[lo, hi]`` (``lo`` with sufficient decrease and the lower
        loss) until a trial satisfies both conditions."""
        while not self._spent():
            eta = _cubic_min(lo, hi)
            phi, dphi, p = self._at(eta)
            if p is None or not self._armijo(eta, phi) or phi >= lo[1]:
                if p is not None and eta < hi[0] and phi >= hi[1] and lo[0] == 0.0:
                    return self.best  # no lower than the longer trial: the roughness
                hi = (eta, phi if p is not None else np.inf, dphi)
                continue
            if self._curvature(dphi):
                return p
            if dphi * (hi[0] - lo[0]) >= 0:
                hi = lo
            lo = (eta, phi, dphi)
        return self.best


def _cubic_min(a, b) -> float:
    """The minimiser of the cubic through ``(eta, phi, phi')`` at ``a`` and ``b``,
    safeguarded to the middle 80 % of the interval (bisection where the cubic has no
    minimum there, or ``b``'s values are not finite)."""
    (x0, f0, g0), (x1, f1, g1) = a, b
    lo, hi = min(x0, x1), max(x0, x1)
    mid = 0.5 * (x0 + x1)
    if not np.isfinite(f1):
        return mid
    d1 = g0 + g1 - 3 * (f0 - f1) / (x0 - x1)
    disc = d1 * d1 - g0 * g1
    if disc < 0:
        return mid
    d2 = np.sign(x1 - x0) * np.sqrt(disc)
    denom = g1 - g0 + 2 * d2
    if denom == 0:
        return mid
    x = x1 - (x1 - x0) * (g1 + d2 - d1) / denom
    width = hi - lo
    if not (np.isfinite(x) and lo + 0.1 * width <= x <= hi - 0.1 * width):
        return mid
    return float(x)


def _descent(grad: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, float]:
    """``d`` and ``g.d``; the normalised gradient where ``d`` is not a descent direction
    (L-BFGS restarts from it)."""
    slope = float(grad @ d)
    if slope > 0:
        return d, slope
    norm = max(np.linalg.norm(grad), 1e-300)
    return grad / norm, float(grad @ grad) / norm


class GaussNewton:
    """The loss, its gradient ``dL/du = 2 J^T W r`` and its Gauss-Newton Hessian ``2 J^T W
    J`` (IRLS-weighted for a robust loss, `LeastSquares.model`) from one call of the
    residuals' forward-mode Jacobian program (``evaluate``: `CalibrationProblem.evaluate`),
    as an `Evaluate`; the Hessian of the last few points is kept for `hessian`. Where the
    run is ok and its residuals finite but the Jacobian is not (tangents that overflow in
    a stiff region), the point's loss and gradient come from ``fallback`` (the
    reverse-mode value-and-gradient), if given, and it has no Hessian."""

    def __init__(
        self, evaluate: Callable, objective: LeastSquares, fallback: Evaluate | None = None
    ):
        self._evaluate, self._objective, self._fallback = evaluate, objective, fallback
        self._kept: dict[bytes, np.ndarray | None] = {}

    def _model(self, u: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, bool]:
        u = np.asarray(u, dtype=float)
        ev = self._evaluate(u)
        value = self._objective.value(ev.res)
        h, g = self._objective.model(ev.res, ev.jac)
        ok = bool(finite_members(ev, value, h, g)[0])
        if len(self._kept) > 64:
            self._kept.clear()
        self._kept[u.tobytes()] = 2.0 * h[0] if ok else None
        if not ok and self._fallback is not None and bool(ev.ok[0]):
            if np.all(np.isfinite(ev.res[0])):
                value, grad, ok = self._fallback(u)
                return value, grad, np.full_like(h[0], np.nan), ok
        return float(value[0]), 2.0 * g[0], 2.0 * h[0], ok

    def __call__(self, u: np.ndarray) -> tuple[float, np.ndarray, bool]:
        value, grad, _, ok = self._model(u)
        return value, grad, ok

    def hessian(self, u: np.ndarray) -> np.ndarray | None:
        """``2 J^T W J`` at ``u`` (None where the run fails)."""
        u = np.asarray(u, dtype=float)
        key = u.tobytes()
        if key not in self._kept:
            self._model(u)
        return self._kept.get(key)


def gradient_source(solver: Adam | LBFGS, problem) -> tuple[Evaluate, Hessian | None]:
    """What the optimiser evaluates, and the Gauss-Newton Hessian for `LBFGS`'s whitening:
    with ``gradient = "forward"``, the loss and gradient from the forward-mode Jacobian
    program (`GaussNewton`, falling back on the reverse-mode gradient where only the
    Jacobian is not finite); otherwise the reverse-mode value-and-gradient (the Hessian,
    for L-BFGS, from the Jacobian program where the whitening is computed). Adam needs no
    Hessian."""
    o = problem.objective
    lsq = LeastSquares(problem.row_weights(), o.loss, float(o.delta))
    model = GaussNewton(problem.evaluate, lsq, problem.loss_and_grad)
    hessian = model.hessian if isinstance(solver, LBFGS) else None
    if solver.gradient == "forward":
        return model, hessian
    return problem.loss_and_grad, hessian


def make_optimiser(
    solver: Adam | LBFGS, evaluate: Evaluate, hessian: Hessian | None = None
) -> AdamStepper | LBFGSStepper:
    """The stepper of `solver` on ``evaluate`` (L-BFGS whitened by ``hessian``)."""
    if isinstance(solver, Adam):
        schedule = learning_rate_schedule(solver.schedule, solver.learning_rate, solver.steps)
        return AdamStepper(evaluate, schedule)
    return LBFGSStepper(evaluate, solver.convergence, solver.first_step, hessian)


class Fit(NamedTuple):
    """What the optimiser found: the last accepted point, the loss per step (the first
    is the start), the verdict and its reason, the steps taken, warnings."""

    point: Point
    history: list[float]
    converged: bool
    reason: str
    steps: int
    warnings: list[str]


def optimise(
    optimiser: AdamStepper | LBFGSStepper,
    start: Point,
    steps: int,
    rule: Convergence,
    meter: AbstractProgressMeter,
    callback: Callable | None = None,
) -> Fit:
    """Step from ``start`` until `rule` says converged, the optimiser stops, or the
    budget of ``steps`` ends. ``callback(k, L, max |dL/du|)`` after each accepted step."""
    state = optimiser.init(start)
    history, warnings, quiet, done = [start.value], [], 0, 0
    reason = "step budget" if steps else "steps = 0: evaluated at the start"
    converged = False
    if steps:
        meter.init("optimising", total=steps, unit="steps")
    try:
        for k in range(1, steps + 1):
            old = state.point.value
            state, out = optimiser.step(state, k)
            if out.warning is not None:
                warnings.append(out.warning)
            if out.counted:
                done = k
                history.append(state.point.value)
            if out.moved:
                p = state.point
                meter.step(k, f"loss {p.value:.4g}")
                if callback is not None:
                    callback(k, p.value, float(np.max(np.abs(p.grad))))
                quiet, stop = rule.after_step(quiet, old, p.value, p.grad)
                out = out._replace(stop=stop, converged=stop is not None)
            if out.stop is not None:
                reason, converged = out.stop, out.converged
                break
    finally:
        if steps:
            meter.close(f"{done} steps, loss {state.point.value:.4g}: {reason}")
    if not converged and steps:
        warnings.append(
            f"the fit did not converge ({reason}, {done} steps); the values and errors "
            "below are at the last step"
        )
    return Fit(state.point, history, converged, reason, done, warnings)
