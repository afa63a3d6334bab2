"""The traced fit: the loss, its gradient and the residuals' Jacobian, with the
parameters and data as arrays and the structure static (`Objective`), and the host-side
`CalibrationProblem` that `calibrate` drives.

**Loss.** Each residual of channel ``c`` of reference ``r`` at time ``t_i`` is scaled by
the channel's scale ``s_rc`` (`_references`)::

    res_rci = (model_c(t_i) - data_c(t_i)) / s_rc
    L = sum_r  w_r / N_r  sum_{c,i} rho(res_rci)

``w_r`` is the reference's weight and ``N_r`` its number of (time, channel) values, so
that a reference's weight does not depend on how densely it is sampled. ``rho(r) = r^2``
(``"l2"``), or a robust ``"huber"`` (``r^2`` for ``|r| <= delta``, ``2 delta |r| -
delta^2`` beyond) or ``"cauchy"`` (``delta^2 log(1 + r^2/delta^2)``); ``delta`` is
``robust_scale`` (in channel scales, default 0.1).

**Gradients** use reverse mode through the solve with ``diffrax.RecursiveCheckpointAdjoint``
(exact gradient of the discretised solve, never the backsolve adjoint). Its ``checkpoints``
(default None: diffrax's own binomial schedule for ``max_steps``) set the memory: about
``checkpoints x`` the solver's loop state (a few hundred float64s here) plus the saved
trajectory, against recomputing steps in the reverse pass. Measured for the Table 2 case
(5,003 s, 294 solver steps, 200 saved times; ``benchmarks/bench_calibration.py``): XLA
temporaries of the value-and-gradient 0.1 MB with 64 checkpoints, 0.2 MB by default,
0.9 MB with 2,048, at the same ~0.07 s per gradient; the process peak (~1.3 GB) is XLA's
compilation, not the checkpoints.

The **Jacobian** ``J = d res / d log p`` of the statistics (`_statistics`) is computed by
``jax.jacfwd`` through the solve (``diffrax.ForwardMode``).

`loss_and_grad` and `jacobian` are compiled once per structure (transforms, loss, solver
configurations, model structure): new values, starting points, tolerances or data of the
same shapes reuse them. ``eqx.debug.get_num_traces`` counts their compilations.
"""

import dataclasses
import math
from collections.abc import Sequence

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from .._dynamics import Model
from .._errors import ConfigError
from .._simulate import SolverConfig, solve
from ._checks import check_choice, check_integer, check_positive
from ._parameters import Component, apply_options, assignments, expand, flat_leaves
from ._references import PreparedReference, Reference, prepare_reference
from ._transforms import from_natural, resolved_kind, to_natural

LOSSES = ("l2", "huber", "cauchy")


def rho(res, loss: str, delta):
    """The loss of scaled residuals ``res``: ``"l2"``, ``"huber"`` or ``"cauchy"``."""
    if loss == "huber":
        a = jnp.abs(res)
        return jnp.where(a <= delta, res**2, 2 * delta * a - delta**2)
    if loss == "cauchy":
        return delta**2 * jnp.log1p((res / delta) ** 2)
    return res**2


def _predict(model: Model, ts, solver: SolverConfig):
    """``(n, 6)`` predictions of ``x, y, theta, P, F, M`` at ``ts`` and the run's ok flag."""
    sol = solve(model, ts, solver)
    ys = sol.ys
    p, f, m = jax.vmap(lambda t, z: model.driver.forces(t, z, model.robot))(ts, ys)
    pred = jnp.concatenate([ys[:, :3], jnp.stack([p, f, m], axis=1)], axis=1)
    return pred, sol.ok


class Term(eqx.Module):
    """One reference's part of the loss: its model (leaves ``keep * flat + A p``), data
    and weight ``a_r = w_r / N_r``. Tolerances are data; the solver is structure."""

    model: Model
    assign: Float[Array, "leaves params"]
    keep: Float[Array, " leaves"]
    ts: Float[Array, " times"]
    obs: Float[Array, "times 6"]
    mask: Float[Array, "times 6"]
    scale: Float[Array, " 6"]
    weight: Float[Array, ""]
    rtol: Float[Array, ""]
    atol: Float[Array, ""]
    solver: SolverConfig = eqx.field(static=True)

    def model_at(self, p) -> Model:
        """The model with the natural parameters ``p`` (and their ties) in its leaves."""
        flat, unflatten = flat_leaves(self.model)
        return unflatten(flat * self.keep + self.assign @ p)

    def residuals(self, p, adjoint: diffrax.AbstractAdjoint | None = None):
        """Scaled residuals ``(n, 6)`` (0 where unused), predictions and ok flag."""
        solver = dataclasses.replace(self.solver, rtol=self.rtol, atol=self.atol)
        if adjoint is not None:
            solver = dataclasses.replace(solver, adjoint=adjoint)
        pred, ok = _predict(self.model_at(p), self.ts, solver)
        return self.mask * (pred - self.obs) / self.scale, pred, ok


class Objective(eqx.Module):
    """The loss ``L(u)`` of the transformed parameters ``u`` over all references."""

    terms: tuple[Term, ...]
    lo: Float[Array, " params"]
    hi: Float[Array, " params"]  # 1 where unbounded (unused there)
    ref: Float[Array, " params"]  # softplus scale p_0 - lo
    delta: Float[Array, ""]
    kinds: tuple[str, ...] = eqx.field(static=True)  # resolved transform per parameter
    loss: str = eqx.field(static=True)

    def to_natural(self, u):
        """``p(u)`` (traceable)."""
        return to_natural(u, self.kinds, self.lo, self.hi, self.ref)

    def from_natural(self, p) -> np.ndarray:
        """``u(p)``, on the host."""
        lo, hi, ref = np.asarray(self.lo), np.asarray(self.hi), np.asarray(self.ref)
        return from_natural(np.asarray(p, dtype=float), self.kinds, lo, hi, ref)

    def models(self, p) -> list[Model]:
        """Each reference's model at natural parameters ``p``."""
        return [term.model_at(p) for term in self.terms]

    def residuals(self, p, adjoint: diffrax.AbstractAdjoint | None = None):
        """Per reference: scaled residuals and predictions; and whether every run is ok."""
        res, preds, oks = zip(*(term.residuals(p, adjoint) for term in self.terms), strict=True)
        return list(res), list(preds), jnp.all(jnp.stack(oks))

    def __call__(self, u) -> tuple[Float[Array, ""], Bool[Array, ""]]:
        res, _, ok = self.residuals(self.to_natural(u))
        total = sum(term.weight * jnp.sum(rho(r, self.loss, self.delta))
                    for term, r in zip(self.terms, res, strict=True))  # fmt: skip
        return total, ok


@eqx.filter_jit
@eqx.debug.assert_max_traces(max_traces=None)
def loss_and_grad(u, objective: Objective):
    """``(L, dL/du, ok)``."""
    (value, ok), grad = jax.value_and_grad(lambda v: objective(v), has_aux=True)(u)
    return value, grad, ok


@eqx.filter_jit
@eqx.debug.assert_max_traces(max_traces=None)
def jacobian(q, objective: Objective):
    """``d res / d q`` with ``q = log p`` by forward mode; and the flat residuals, the
    predictions and the ok flag."""

    def f(q):
        res, preds, ok = objective.residuals(jnp.exp(q), diffrax.ForwardMode())
        flat = jnp.concatenate([r.ravel() for r in res])
        return flat, (flat, preds, ok)

    return jax.jacfwd(f, has_aux=True)(q)


# A failure inside the implicit solver's linear solves (lineax raises on non-finite
# output) surfaces as one of these: the point is unusable and the optimisers step back.
_RUNTIME_ERRORS = (eqx.EquinoxRuntimeError, jax.errors.JaxRuntimeError)


@dataclasses.dataclass
class CalibrationProblem:
    """A prepared fit: references, free parameters and the traced loss (parameters as
    data). `calibrate` builds one; tests and scripts may call its methods directly.

    ``u`` are the transformed parameters (`_transforms`), ``p`` the natural ones, in the
    order of `names`.
    """

    refs: list[PreparedReference]
    components: list[Component]
    free: list[Component]
    objective: Objective
    counts: list[float]  # N_r: used (time, channel) values per reference
    p0: np.ndarray
    u0: np.ndarray
    warnings: list[str]

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.free]

    def loss_and_grad(self, u) -> tuple[float, np.ndarray, bool]:
        """``(L, dL/du, ok)`` at ``u``: one call of the compiled value-and-gradient."""
        try:
            value, grad, ok = loss_and_grad(jnp.asarray(u, dtype=float), self.objective)
            value, grad = float(value), np.asarray(grad)
        except _RUNTIME_ERRORS:
            return math.inf, np.full(len(self.free), np.nan), False
        good = bool(ok) and math.isfinite(value) and bool(np.all(np.isfinite(grad)))
        return value, grad, good

    def to_natural(self, u) -> np.ndarray:
        return np.asarray(self.objective.to_natural(jnp.asarray(u, dtype=float)))

    def to_transformed(self, p) -> np.ndarray:
        return self.objective.from_natural(p)

    def jacobian(self, p):
        """``(J, residuals, predictions, ok)`` at natural ``p``: ``J = d res / d log p``."""
        jac, (res, preds, ok) = jacobian(jnp.log(jnp.asarray(p, dtype=float)), self.objective)
        return np.asarray(jac), np.asarray(res), [np.asarray(x) for x in preds], bool(ok)


def build_problem(
    references: Sequence[Reference],
    parameters: Sequence[str],
    *,
    loss: str = "l2",
    robust_scale: float = 0.1,
    transform: str | dict = "log",
    bounds: dict | None = None,
    frozen: Sequence[str] = (),
    checkpoints: int | None = None,
) -> CalibrationProblem:
    """Validate the references and parameters (as `calibrate`) and prepare the loss.
    Raises `ConfigError` on bad input; compiles nothing."""
    check_choice("loss", loss, LOSSES)
    check_positive("robust_scale", robust_scale)
    if checkpoints is not None:
        check_integer("checkpoints", checkpoints, minimum=1)
    if isinstance(parameters, str) or not parameters:
        raise ConfigError("parameters must be a non-empty list of dotted keys")
    if not references:
        raise ConfigError("give at least one reference")
    warnings: list[str] = []
    refs = [prepare_reference(r, i, warnings) for i, r in enumerate(references)]
    if len({r.name for r in refs}) != len(refs):
        refs = [dataclasses.replace(r, name=f"{r.name}#{i}") for i, r in enumerate(refs)]
    comps = expand(parameters, refs, warnings)
    apply_options(comps, transform, bounds, frozen)
    free = [c for c in comps if not c.frozen]
    objective = _objective(refs, free, loss, robust_scale, checkpoints)
    p0 = np.array([c.start for c in free])
    return CalibrationProblem(refs=refs, components=comps, free=free, objective=objective,
                              counts=[float(r.mask.sum()) for r in refs], p0=p0,
                              u0=objective.from_natural(p0), warnings=warnings)  # fmt: skip


def _objective(refs: list[PreparedReference], free: list[Component], loss: str,
               robust_scale: float, checkpoints: int | None) -> Objective:  # fmt: skip
    adjoint = diffrax.RecursiveCheckpointAdjoint(checkpoints=checkpoints)
    terms = []
    for r, a, keep in zip(refs, *assignments(refs, free), strict=True):
        # Tolerances travel as data (a new tolerance does not recompile).
        solver = dataclasses.replace(r.run.solver, adjoint=adjoint, rtol=0.0, atol=0.0)
        terms.append(Term(
            model=r.run.model, assign=jnp.asarray(a), keep=jnp.asarray(keep),
            ts=jnp.asarray(r.ts), obs=jnp.asarray(r.obs), mask=jnp.asarray(r.mask),
            scale=jnp.asarray(r.scale), weight=jnp.asarray(r.weight / float(r.mask.sum())),
            rtol=jnp.asarray(float(r.run.solver.rtol)),
            atol=jnp.asarray(float(r.run.solver.atol)), solver=solver,
        ))  # fmt: skip
    return Objective(
        terms=tuple(terms),
        lo=jnp.asarray(np.array([c.lo for c in free])),
        hi=jnp.asarray(np.array([c.hi if math.isfinite(c.hi) else 1.0 for c in free])),
        ref=jnp.asarray(np.array([max(c.start - c.lo, 1e-300) for c in free])),
        delta=jnp.asarray(float(robust_scale)),
        kinds=tuple(resolved_kind(c.transform, c.lo, c.hi) for c in free),
        loss=loss,
    )
