"""The options of a fit as objects, as optimistix and optax take solvers: the optimiser
(`LevenbergMarquardt`, `LBFGS`, `Adam`, each with its step budget and convergence rule),
a robust fit (`Robust`), a multi-start fit (`MultiStart`) and profile likelihoods
(`ProfileLikelihood`). `calibrate` takes them; a study file's ``[fit]`` keys build them
(`_study`). Each checks its fields when it is made: a bad value raises `OptionError`
(a `ConfigError`) naming the class, the field and what is allowed.

Their values are not structure of a compiled program: a new step budget, tolerance,
learning rate, robust scale, seed or profile range reuses the compiled residuals,
Jacobian and gradient (`_problem`). `Robust.loss` is structure of the reverse-mode
gradient (L-BFGS's and Adam's with ``gradient="reverse"``; Levenberg-Marquardt and the
forward-mode gradient apply the loss on the host), and
`MultiStart.starts` above 16 is a batch size (a new one compiles the batch's program;
up to 16 starts, and the profiles' grid points, run on the fit's one-point program).
"""

import math
from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx

from .._errors import ConfigError
from ._checks import check_choice, check_integer, check_positive, is_number
from ._convergence import Convergence

#: Adam's learning-rate schedules (`_optimisers.learning_rate_schedule`).
SCHEDULES = ("cosine", "exponential", "constant")
#: Where L-BFGS's gradient comes from (`LBFGS.gradient`).
GRADIENTS = ("forward", "reverse")
#: The robust losses (`_loss.rho`): Huber's and Cauchy's.
ROBUST_LOSSES = ("huber", "cauchy")
#: `ProfileLikelihood.parameters` values that name a rule rather than keys.
PROFILE_RULES = ("poor", "all")


class OptionError(ConfigError):
    """A field of an option object is out of range: ``owner.field[sub] requirement``
    (``sub``: where inside the field, e.g. a table's entry). The study loader names the
    file's key instead (`field`, `sub`, `requirement`)."""

    def __init__(self, owner: str, field: str, requirement: str, sub: str = ""):
        super().__init__(f"{owner}.{field}{sub} {requirement}")
        self.owner, self.field, self.requirement, self.sub = owner, field, requirement, sub


def _check(owner: str, field: str, check: Callable, value: Any, *args, **kwargs) -> None:
    """``check(field, value, ...)`` of `_checks`, its error as an `OptionError`."""
    try:
        check(field, value, *args, **kwargs)
    except ConfigError as e:
        raise OptionError(owner, field, str(e)[len(field) + 1 :]) from None


def _check_factor(owner: str, field: str, value: Any) -> None:
    """A finite number > 1."""
    if not (is_number(value) and math.isfinite(value) and value > 1):
        raise OptionError(owner, field, f"must be a finite factor > 1, got {value!r}")


class _Solver(eqx.Module):
    """The step budget and convergence rule every optimiser has (`Convergence`)."""

    steps: int = 500
    ftol: float = 1e-8
    gtol: float = 1e-6
    patience: int = 5

    def __check_init__(self):
        owner = type(self).__name__
        _check(owner, "steps", check_integer, self.steps, minimum=0)
        _check(owner, "ftol", check_positive, self.ftol)
        _check(owner, "gtol", check_positive, self.gtol)
        _check(owner, "patience", check_integer, self.patience, minimum=1)

    @property
    def convergence(self) -> Convergence:
        return Convergence(ftol=self.ftol, gtol=self.gtol, patience=self.patience)


class LevenbergMarquardt(_Solver):
    """Levenberg-Marquardt on the forward-mode Jacobian through the solve (`_lm`): the
    default optimiser, and the only one for robust refits (`Robust` with ``scale =
    None``) and multi-start fits.

    - `steps`: the iteration budget (0 only evaluates the start).
    - `ftol`, `gtol`, `patience`: converged when the Gauss-Newton decrement or, for
      `patience` accepted steps in a row, the relative loss change is below `ftol`, or
      ``max |dL/du| < gtol L`` (`_convergence`).
    """


class LBFGS(_Solver):
    """L-BFGS (``optax.scale_by_lbfgs``) in coordinates whitened by the Gauss-Newton
    Hessian, refreshed where it stalls, with a strong-Wolfe line search on the host
    (`_optimisers`).

    - `steps`, `ftol`, `gtol`, `patience`: as `LevenbergMarquardt`'s; where L-BFGS stalls
      at a freshly whitened point, it has converged if a Gauss-Newton step would lower
      the loss by less than 0.1 % (`LevenbergMarquardt`'s stall rule).
    - `first_step`: the line search's first trial moves no component of ``u`` (the
      transformed parameters, `_transforms`) by more than this (1: a factor ``e`` of a
      log-transformed parameter).
    - `gradient`: ``"forward"`` (default): the loss and gradient ``2 J^T W r`` from the
      forward-mode Jacobian program that Levenberg-Marquardt and the statistics use (one
      compiled program; one tangent per parameter each evaluation); ``"reverse"``: from
      the reverse-mode value-and-gradient (one backward pass whatever the number of
      parameters, a second program to compile), the Jacobian evaluated only where the
      whitening is computed.
    """

    first_step: float = 1.0
    gradient: str = "forward"

    def __check_init__(self):
        _check("LBFGS", "first_step", check_positive, self.first_step)
        _check("LBFGS", "gradient", check_choice, self.gradient, GRADIENTS)


class Adam(_Solver):
    """Adam with a decaying learning rate (`_optimisers`); a step whose run fails is
    undone and the rate halved. For noisy or stochastic objectives (where a line search
    cannot work), very many parameters, and a robust first phase from far off; on
    least-squares fits `LevenbergMarquardt` and `LBFGS` converge where Adam's budget ends
    short of the minimum.

    - `steps`, `ftol`, `gtol`, `patience`: as `LevenbergMarquardt`'s.
    - `learning_rate`: the initial rate in ``u`` (0.05: about 5 % relative change per
      step of a log-transformed parameter).
    - `schedule`: ``"cosine"`` (to 1 % of the rate over `steps`), ``"exponential"``
      (halving every quarter of `steps`) or ``"constant"``.
    - `gradient`: as `LBFGS`'s: ``"forward"`` (default, ``2 J^T W r`` from the
      forward-mode Jacobian program) or ``"reverse"`` (the reverse-mode
      value-and-gradient: cheaper only for many parameters).
    """

    learning_rate: float = 0.05
    schedule: str = "cosine"
    gradient: str = "forward"

    def __check_init__(self):
        _check("Adam", "learning_rate", check_positive, self.learning_rate)
        _check("Adam", "schedule", check_choice, self.schedule, SCHEDULES)
        _check("Adam", "gradient", check_choice, self.gradient, GRADIENTS)


#: The optimisers `calibrate` takes, by their study-file name (``optimizer = ...``), the
#: default first.
OPTIMIZERS = {"lm": LevenbergMarquardt, "adam": Adam, "lbfgs": LBFGS}


class Robust(eqx.Module):
    """A robust fit: a loss that grows slower than the square for large residuals, so
    that outliers pull the fit less (`_loss`, `_outliers`).

    - `loss`: ``"huber"`` (``r^2`` for ``|r| <= delta``, ``2 delta |r| - delta^2``
      beyond) or ``"cauchy"`` (``delta^2 log(1 + r^2/delta^2)``).
    - `scale`: ``delta`` in channel scales (the residuals are scaled by each channel's
      scale); None (default): estimated from the residuals, per reference and channel,
      as the loss's efficiency constant (1.345 for Huber's) times their robust standard
      deviation (MAD), re-estimated by refits until it settles (needs
      `LevenbergMarquardt`).
    """

    loss: str = "huber"
    scale: float | None = None

    def __check_init__(self):
        _check("Robust", "loss", check_choice, self.loss, ROBUST_LOSSES)
        if self.scale is not None:
            _check("Robust", "scale", check_positive, self.scale, finite=True)


class MultiStart(eqx.Module):
    """Fit from several starting points (`_multistart`; needs `LevenbergMarquardt`), and
    report the distinct optima. Up to 16 starts are evaluated one after another on the
    program of one point (the single start's, compiled once per structure); more run as
    one batch, whose program compiles for that batch size.

    - `starts`: the number of points; the first is the configured start.
    - `spread`: the others are drawn log-uniformly within this factor of the start for
      unbounded parameters (uniformly in ``u`` between finite bounds).
    - `seed`: of the draws.
    """

    starts: int = 8
    spread: float = 10.0
    seed: int = 0

    def __check_init__(self):
        _check("MultiStart", "starts", check_integer, self.starts, minimum=1)
        _check_factor("MultiStart", "spread", self.spread)
        _check("MultiStart", "seed", check_integer, self.seed, minimum=0)


def _keys(value):
    """A list of keys as a tuple (the rule names pass as they are)."""
    return tuple(value) if isinstance(value, list | tuple) else value


class ProfileLikelihood(eqx.Module):
    """Profile likelihoods (`_profile`): for each profiled parameter, the noise model's
    chi-square minimised over the others along a grid of its values, and the 95 %
    interval read off it.

    - `parameters`: ``"poor"`` (default: those whose relative standard error exceeds 1
      or is undetermined), ``"all"``, or a sequence of keys.
    - `points`: grid values per parameter (at least 3).
    - `range`: the grid stays within this factor of the fitted value either way.
    """

    parameters: str | tuple[str, ...] = eqx.field(default="poor", converter=_keys)
    points: int = 9
    range: float = 30.0

    def __check_init__(self):
        from ._parameters import parse_key

        p = self.parameters
        if isinstance(p, str):
            _check("ProfileLikelihood", "parameters", check_choice, p, PROFILE_RULES)
        elif not (isinstance(p, tuple) and p and all(isinstance(k, str) for k in p)):
            raise OptionError(
                "ProfileLikelihood",
                "parameters",
                f"must be one of {PROFILE_RULES} or a sequence of keys, got {p!r}",
            )
        else:
            for k in p:
                parse_key(k)
        _check("ProfileLikelihood", "points", check_integer, self.points, minimum=3)
        _check_factor("Profile", "range", self.range)


def check_option(name: str, value: Any, allowed: Sequence[type], optional: bool) -> None:
    """``value`` is an instance of one of ``allowed`` (or None, if ``optional``)."""
    if (optional and value is None) or isinstance(value, tuple(allowed)):
        return
    names = " | ".join(f"mj.{c.__name__}(...)" for c in allowed)
    raise ConfigError(f"{name} must be {names}{' or None' if optional else ''}, got {value!r}")
