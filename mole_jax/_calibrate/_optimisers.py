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
  backtracking Armijo line search on the host, each trial reusing the compiled
  value-and-gradient (``optax.lbfgs``'s in-graph zoom line search would compile the solve
  and its gradient a second time).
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
        d, opt_state = _lbfgs_update(jnp.asarray(grad), state.opt_state, jnp.asarray(u))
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
        return LBFGSState(found, opt_state), Outcome(True)

    def _line_search(self, point: Point, d: np.ndarray, slope: float) -> Point | None:
        """The first of ``u - eta d``, ``eta = first_step / 2^i``, with sufficient
        decrease ``L <= L_0 - 1e-4 eta g.d`` (None after 30 halvings)."""
        eta = self.first_step
        for _ in range(30):
            trial = point.u - eta * d
            value, grad, ok = self.evaluate(trial)
            if ok and value <= point.value - 1e-4 * eta * slope:
                return Point(trial, value, grad)
            eta *= 0.5
        return None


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
