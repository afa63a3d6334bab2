"""The optimisers, on the transformed parameters ``u`` (`_transforms`): Adam and L-BFGS as
step functions over `typing.NamedTuple` states, driven by one loop (`optimise`) with one
convergence rule (`Convergence`). Each evaluation is one call of the compiled
value-and-gradient (parameters as data), on the host.

- ``"adam"`` (default): ``optax.scale_by_adam`` times a learning rate with a cosine decay
  from ``learning_rate`` (default 0.05, i.e. about 5 % relative change per step in log
  space) to 1 % of it over the step budget (``optax.cosine_decay_schedule``; ``schedule =
  "exponential"``: ``optax.exponential_decay``, halving every quarter of the budget;
  ``"constant"``). A step whose run fails is undone and the learning rate halved.
- ``"lbfgs"``: the L-BFGS direction of ``optax.scale_by_lbfgs`` (memory 10) with a
  line search for the strong Wolfe conditions on the host (bracketing, then zoom by
  safeguarded cubic interpolation: Nocedal & Wright, *Numerical Optimization*, Algorithms
  3.5-3.6), each trial reusing the compiled value-and-gradient, whose gradient the
  curvature condition reads at no extra cost (``optax.lbfgs``'s in-graph zoom line search
  would compile the solve and its gradient a second time). The curvature condition keeps
  every pair L-BFGS stores positive definite (``s.y > 0``); where the search ends on a
  point that only decreases the loss, the memory is cleared before the next direction.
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

#: The optimisers, the default first: Levenberg-Marquardt (`_lm`), Adam, L-BFGS.
OPTIMIZERS = ("lm", "adam", "lbfgs")
SCHEDULES = ("cosine", "exponential", "constant")
#: Default `learning_rate` per optimiser: Adam's initial rate, L-BFGS's first trial step.
DEFAULT_LEARNING_RATE = {"adam": 0.05, "lbfgs": 1.0}

Evaluate = Callable[[np.ndarray], tuple[float, np.ndarray, bool]]  # u -> (L, dL/du, ok)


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
class Adam:
    """Adam with a learning-rate schedule; a failed run halves the rate."""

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


class LBFGSState(NamedTuple):
    point: Point
    opt_state: optax.OptState
    #: Clear the L-BFGS memory before the next direction: the last step's pair has
    #: ``s.y <= 0`` (its line search ended without the curvature condition).
    reset: bool = False


#: Strong Wolfe constants: sufficient decrease and curvature (Nocedal & Wright's for
#: quasi-Newton methods); at most this many evaluations per line search.
WOLFE_C1, WOLFE_C2, LINE_SEARCH_EVALS = 1e-4, 0.9, 30


@dataclasses.dataclass(frozen=True)
class LBFGS:
    """The L-BFGS direction with a backtracking Armijo line search from ``first_step``."""

    evaluate: Evaluate
    rule: Convergence
    first_step: float = 1.0

    def init(self, start: Point) -> LBFGSState:
        return LBFGSState(start, _LBFGS.init(jnp.asarray(start.u)))

    def step(self, state: LBFGSState, k: int) -> tuple[LBFGSState, Outcome]:
        u, value, grad = state.point
        if self.rule.small_gradient(value, grad):
            return state, Outcome.stopped("gradient below gtol", True)
        opt_state = _LBFGS.init(jnp.asarray(u)) if state.reset else state.opt_state
        d, opt_state = _lbfgs_update(jnp.asarray(grad), opt_state, jnp.asarray(u))
        d, slope = _descent(grad, np.asarray(d))
        # Predicted decrease of a full quasi-Newton step: converged when negligible.
        if self.rule.small_decrease(0.5 * slope, value):
            return state, Outcome.stopped("predicted decrease below ftol", True)
        found = self._line_search(state.point, d, slope)
        if found is None:
            # At the loss's noise floor no step decreases it: converged if little was
            # left to gain.
            at_floor = 0.5 * slope < NOISE_FLOOR * value
            reason = "line search found no decrease" + (
                " (predicted decrease < 1e-6 of the loss: at its noise floor)" if at_floor else ""
            )
            return state, Outcome.stopped(reason, at_floor)
        s_, y_ = found.u - u, found.grad - grad
        reset = not float(s_ @ y_) > 1e-12 * np.linalg.norm(s_) * np.linalg.norm(y_)
        return LBFGSState(found, opt_state, reset), Outcome(True)

    def _line_search(self, point: Point, d: np.ndarray, slope: float) -> Point | None:
        """A point ``u - eta d`` satisfying the strong Wolfe conditions along
        ``phi(eta) = L(u - eta d)``: ``phi(eta) <= phi(0) + c1 eta phi'(0)`` and
        ``|phi'(eta)| <= c2 |phi'(0)|``, with ``phi'(0) = -g.d < 0``; from ``first_step``,
        doubling while the loss still falls steeply, then zooming. A trial whose run fails
        is treated as too long a step. Returns the lowest point with sufficient decrease
        if the evaluations run out before the curvature condition holds, None if none
        decreased the loss enough."""
        search = _WolfeSearch(self.evaluate, point, d, -slope)
        return search.run(self.first_step)


class _WolfeSearch:
    """One strong-Wolfe line search (Nocedal & Wright, Algorithms 3.5 and 3.6)."""

    def __init__(self, evaluate: Evaluate, point: Point, d: np.ndarray, dphi0: float):
        self.evaluate, self.point, self.d, self.dphi0 = evaluate, point, d, dphi0
        self.evals = 0
        self.best: Point | None = None  # the lowest point with sufficient decrease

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
        return value, -float(grad @ self.d), p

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
        while self.evals < LINE_SEARCH_EVALS:
            eta = _cubic_min(lo, hi)
            phi, dphi, p = self._at(eta)
            if p is None or not self._armijo(eta, phi) or phi >= lo[1]:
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


def make_optimiser(name: str, evaluate: Evaluate, learning_rate: float, schedule: str,
                   steps: int, rule: Convergence) -> Adam | LBFGS:  # fmt: skip
    if name == "adam":
        return Adam(evaluate, learning_rate_schedule(schedule, learning_rate, steps))
    return LBFGS(evaluate, rule, learning_rate)


class Fit(NamedTuple):
    """What the optimiser found: the last accepted point, the loss per step (the first
    is the start), the verdict and its reason, the steps taken, warnings."""

    point: Point
    history: list[float]
    converged: bool
    reason: str
    steps: int
    warnings: list[str]


def optimise(optimiser: Adam | LBFGS, start: Point, steps: int, rule: Convergence,
             meter: AbstractProgressMeter, callback: Callable | None = None) -> Fit:  # fmt: skip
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
