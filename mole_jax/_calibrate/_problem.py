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
`Robust.scale`, in channel scales (`_loss`).

**Gradients** use reverse mode through the solve with ``diffrax.RecursiveCheckpointAdjoint``
(exact gradient of the discretised solve, never the backsolve adjoint). Its ``checkpoints``
(default None: diffrax's own binomial schedule for ``max_steps``) set the memory: about
``checkpoints x`` the solver's loop state (a few hundred float64s here) plus the saved
trajectory, against recomputing steps in the reverse pass. For the Table 2 case the
temporaries stay small whatever the checkpoints, at the same cost per gradient, and the
process's peak memory is XLA's compilation, not the checkpoints
(``benchmarks/calibration_memory.py``; its numbers in ``benchmarks/RESULTS.md``).

The **Jacobian** ``J = d res / d log p`` of the residuals (`evaluation_program`,
forward mode through the solve with ``diffrax.ForwardMode``, one JVP per parameter)
serves the default Levenberg-Marquardt fit (`_lm`, in ``u`` by the chain rule), the statistics
(`_statistics`), multi-start fits and profiles: it takes a batch of points, and the
references of one structure are stacked so that one compiled solve serves them.

`loss_and_grad` (Adam; L-BFGS with ``gradient="reverse"``) and `evaluation_program` (the
Jacobian, which L-BFGS's forward-mode gradient uses too) are compiled once per structure
(transforms, loss, solver configurations, model structure, batch size): new values,
starting points, tolerances or data of the same shapes reuse them
(``eqx.debug.get_num_traces(loss_and_grad)``, ``evaluation_program.compilations``).
"""

import dataclasses
import functools
import math
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from .._dynamics import Model
from .._errors import ConfigError
from .._program import Program
from .._simulate import SolverConfig, solve, with_stage_loop
from ._checks import check_integer
from ._lm import Evaluation
from ._loss import rho
from ._options import Robust, check_option
from ._parameters import (
    Component,
    apply_options,
    assignments,
    expand,
    flat_leaves,
    sensor_components,
)
from ._references import CHANNELS, PreparedReference, Reference, prepare_reference
from ._transforms import from_natural, resolved_kind, to_natural


def _channels(model: Model, t, z):
    """``x, y, theta, P, F, M`` of state ``z`` at time ``t``."""
    p, f, m = model.driver.forces(t, z, model.robot)
    return jnp.concatenate([z[:3], jnp.stack([p, f, m])])


def _predict(model: Model, ts, solver: SolverConfig):
    """``(n, 6)`` predictions of ``x, y, theta, P, F, M`` at ``ts`` and the run's ok
    flag."""
    sol = solve(model, ts, solver)
    pred = jax.vmap(lambda t, z: _channels(model, t, z))(ts, sol.ys)
    return pred, sol.ok


class Term(eqx.Module):
    """One reference's part of the loss: its model (leaves ``keep * flat + A p``), data
    and weight ``a_r = w_r / N_r``, and its sensor parameters: time offset ``delta =
    offset . p`` (s) and channel biases ``b = bias p`` (channel units), so that the
    prediction compared with the data at ``t`` is ``y(max(t + delta, 0)) + b`` (the run
    is at rest before it starts). Tolerances are data; the solver is structure."""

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
    offset: Float[Array, " params"]
    bias: Float[Array, "6 params"]
    solver: SolverConfig = eqx.field(static=True)
    timed: bool = eqx.field(static=True, default=False)  # a time offset is fitted

    def model_at(self, p) -> Model:
        """The model with the natural parameters ``p`` (and their ties) in its leaves."""
        flat, unflatten = flat_leaves(self.model)
        return unflatten(flat * self.keep + self.assign @ p)

    def residuals(self, p, adjoint: diffrax.AbstractAdjoint | None = None):
        """Scaled residuals ``(n, 6)`` (0 where unused), predictions and ok flag."""
        solver = dataclasses.replace(self.solver, rtol=self.rtol, atol=self.atol)
        if adjoint is not None:
            solver = dataclasses.replace(solver, adjoint=adjoint)
        # The save times move with the offset (a static choice: without one they stay
        # constants, and forward mode carries no tangent through the solver's times).
        ts = jnp.maximum(self.ts + self.offset @ p, 0.0) if self.timed else self.ts
        pred, ok = _predict(self.model_at(p), ts, solver)
        pred = pred + self.bias @ p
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
        total = sum(
            term.weight * jnp.sum(rho(jnp, r, self.loss, self.delta))
            for term, r in zip(self.terms, res, strict=True)
        )
        return total, ok


@eqx.filter_jit
@eqx.debug.assert_max_traces(max_traces=None)
def loss_and_grad(u, objective: Objective):
    """``(L, dL/du, ok)``."""
    (value, ok), grad = jax.value_and_grad(lambda v: objective(v), has_aux=True)(u)
    return value, grad, ok


def natural(q, signed: tuple[bool, ...]):
    """``p`` from the statistics' coordinates ``q``: ``log p``, or ``p`` itself for
    parameters of either sign (sensor offsets and biases)."""
    return jnp.stack([q[j] if s else jnp.exp(q[j]) for j, s in enumerate(signed)])


def _term_evaluation(q, term: Term, signed: tuple[bool, ...]):
    """One reference at a batch of points ``q`` ``(B, P)`` (`natural`): flat residuals
    ``(B, 6n)``, ``d res / d q`` ``(B, 6n, P)`` by forward mode, predictions ``(B, n, 6)``,
    ok ``(B,)``. (In ``q``, not in the optimisers' ``u``: a parameter at a bound of its
    transform keeps a finite column, which the statistics need.)

    Column ``j`` of every member's Jacobian is one JVP of the batched residuals along
    ``e_j`` in every member at once (members are independent), and the ``P`` columns are
    a `jax.vmap` over those tangents: ``vmap_j(jvp(vmap_B(residuals)))``. That batches
    the solver's loops over members before differentiating them, which traces faster
    than the equivalent ``vmap_B(jacfwd(residuals))`` and runs as fast: the primal is
    still solved once per member and the tangents ride on its steps. Residuals and
    predictions are bit-equal to the other order's, Jacobians equal to rounding."""

    def batched(qb):
        def one(q1):
            res, pred, ok = term.residuals(natural(q1, signed), diffrax.ForwardMode())
            return res.ravel(), (pred, ok)

        return jax.vmap(one)(qb)

    n_b, n_p = q.shape
    basis = jnp.broadcast_to(jnp.eye(n_p, dtype=q.dtype)[:, None, :], (n_p, n_b, n_p))

    def column(tangent):
        return jax.jvp(batched, (q,), (tangent,), has_aux=True)

    flat, dflat, (pred, ok) = jax.vmap(column, out_axes=(None, 0, None))(basis)
    return flat, jnp.moveaxis(dflat, 0, -1), pred, ok


def _group_evaluation(q, terms: Term, signed: tuple[bool, ...]):
    """`_term_evaluation` for references of one structure, stacked along a leading axis:
    one compiled solve serves them all."""
    return jax.vmap(lambda term: _term_evaluation(q, term, signed))(terms)


#: The calibration's one compiled program: residuals and their Jacobian for a batch of
#: points and a group of references of one structure. XLA's optimisation level 1 about
#: halves its compile time against the default (level 2 here) at the same run time.
evaluation_program = Program(
    _group_evaluation, "calibration", {"xla_backend_optimization_level": 1}
)


def _stack(terms: Sequence[Term]) -> Term:
    # On the host: as eager jnp.stack, each leaf's shape would compile apart.
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *terms)


def _size(terms: Term) -> tuple[int, int]:
    """A proxy for a group's program size (to order the first compiles): its number of
    array leaves (a tracking controller and plan have more than an open-loop drive), then
    of elements."""
    leaves = jax.tree.leaves(terms)
    return len(leaves), sum(x.size for x in leaves)


def _structure(term: Term):
    """What must match for references to share one compiled solve."""
    dynamic, static = eqx.partition(term, eqx.is_array)
    leaves, treedef = jax.tree.flatten(dynamic)
    return (treedef, tuple((x.shape, x.dtype) for x in leaves), jax.tree.flatten(static)[1])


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
    _groups: list | None = dataclasses.field(default=None, repr=False)
    #: Batch sizes evaluated so far (their programs are compiled in this process).
    batches: set[int] = dataclasses.field(default_factory=set, repr=False)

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
        return self._natural(u)[0]

    def _natural(self, u) -> tuple[np.ndarray, np.ndarray]:
        """``p(u)`` and ``dp/du`` (elementwise) on the host, by one compiled program (as
        eager operations, each of the transforms' steps would compile apart)."""
        o = self.objective
        p, dp = _natural_jvp(jnp.asarray(u, dtype=float), o.kinds, o.lo, o.hi, o.ref)
        return np.asarray(p), np.asarray(dp)

    def to_transformed(self, p) -> np.ndarray:
        return self.objective.from_natural(p)

    def groups(self) -> list[tuple[list[int], Term]]:
        """The references by structure: their indices and their stacked terms."""
        if self._groups is None:
            found: dict = {}
            for i, term in enumerate(self.objective.terms):
                found.setdefault(_structure(term), []).append(i)
            terms = self.objective.terms
            groups = [(idx, _stack([terms[i] for i in idx])) for idx in found.values()]
            # The largest program first: its thread traces first and compiles while the
            # others trace (`_program`: tracing is serialised, compiling is not).
            self._groups = sorted(groups, key=lambda g: _size(g[1]), reverse=True)
        return self._groups

    def evaluate(self, u) -> Evaluation:
        """Residuals, their Jacobian in ``u``, predictions and ok flags at a batch of
        points ``u`` ``(B, P)`` (or one point ``(P,)``, as a batch of one): one call of
        the compiled program per group of references of one structure, the groups in
        parallel threads (XLA compiles and runs them outside Python's lock)."""
        u = np.atleast_2d(np.asarray(u, dtype=float))
        n_b = u.shape[0]
        q, dqdu = zip(*(self.coordinates(row) for row in u), strict=True)
        q = jnp.asarray(np.stack(q))
        signed = tuple(c.signed for c in self.free)

        def run(group):
            try:
                out = evaluation_program(q, group[1], signed)
                return tuple(np.asarray(x) for x in jax.device_get(out))
            except _RUNTIME_ERRORS:
                return None

        groups = self.groups()
        if len(groups) == 1:
            outs = [run(groups[0])]
        else:
            with ThreadPoolExecutor(len(groups)) as pool:
                outs = list(pool.map(run, groups))
        n_refs = len(self.refs)
        res, jac, preds = [None] * n_refs, [None] * n_refs, [None] * n_refs
        ok = np.ones(n_b, bool)
        for (idx, _), out in zip(groups, outs, strict=True):
            for g, i in enumerate(idx):
                r = self.refs[i]
                if out is None:
                    m = r.ts.size * 6
                    res[i] = np.full((n_b, m), np.nan)
                    jac[i] = np.full((n_b, m, u.shape[1]), np.nan)
                    preds[i] = np.full((n_b, r.ts.size, 6), np.nan)
                    ok &= False
                    continue
                res[i], jac[i], preds[i] = out[0][g], out[1][g], out[2][g]
                ok &= out[3][g].astype(bool)
        self.batches.add(n_b)
        res_all = np.concatenate(res, axis=1)
        jac_q = np.concatenate(jac, axis=1)
        finite = np.all(np.isfinite(res_all), axis=1) & np.all(np.isfinite(jac_q), axis=(1, 2))
        jac_u = jac_q * np.stack(dqdu)[:, None, :]
        return Evaluation(res_all, jac_u, preds, ok & finite, jac_q)

    def row_weights(self) -> np.ndarray:
        """``a = w_r / N_r`` per flat residual (0 where the channel is unused)."""
        return np.concatenate(
            [(r.weight / n) * r.mask.ravel() for r, n in zip(self.refs, self.counts, strict=True)]
        )

    def coordinates(self, u) -> tuple[np.ndarray, np.ndarray]:
        """The statistics' coordinates ``q(u)`` (`natural`: ``log p``, or ``p`` for
        sensor parameters) and ``dq/du`` per component (the transforms are
        elementwise)."""
        p, dp = self._natural(u)
        signed = np.array([c.signed for c in self.free])
        safe = np.where(signed | ~(p > 0), 1.0, p)  # log of a positive parameter only
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            dqdu = np.where(signed, dp, dp / safe)
        # A transform saturated at a bound (or underflowed): the parameter cannot move.
        return np.where(signed, p, np.log(safe)), np.where(np.isfinite(dqdu), dqdu, 0.0)

    def jacobian(self, p):
        """``(J, residuals, predictions, ok)`` at natural ``p``: ``J = d res / d log p``
        (one point of `evaluate`)."""
        ev = self.evaluate(self.to_transformed(p))
        return ev.jac_log[0], ev.res[0], [x[0] for x in ev.preds], bool(ev.ok[0])


@functools.partial(jax.jit, static_argnums=1)
def _natural_jvp(u, kinds, lo, hi, ref):
    """``(p(u), dp/du)``: the transforms are elementwise, so one JVP along ones."""
    return jax.jvp(lambda v: to_natural(v, kinds, lo, hi, ref), (u,), (jnp.ones_like(u),))


def build_problem(
    references: Sequence[Reference],
    parameters: Sequence[str],
    *,
    robust: Robust | None = None,
    transform: str | dict = "log",
    bounds: dict | None = None,
    frozen: Sequence[str] = (),
    checkpoints: int | None = None,
) -> CalibrationProblem:
    """Validate the references and parameters (as `calibrate`) and prepare the loss:
    least squares, or `robust`'s loss where it gives a fixed ``scale`` (an estimated one
    is `calibrate`'s refits, on the host). Raises `ConfigError` on bad input; compiles
    nothing."""
    check_option("robust", robust, [Robust], optional=True)
    loss, delta = (
        ("l2", 0.1) if robust is None or robust.scale is None else (robust.loss, robust.scale)
    )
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
    comps = expand(parameters, refs, warnings) + sensor_components(refs)
    apply_options(comps, transform, bounds, frozen)
    free = [c for c in comps if not c.frozen]
    objective = _objective(refs, free, loss, delta, checkpoints)
    p0 = np.array([c.start for c in free])
    return CalibrationProblem(
        refs=refs,
        components=comps,
        free=free,
        objective=objective,
        counts=[float(r.mask.sum()) for r in refs],
        p0=p0,
        u0=objective.from_natural(p0),
        warnings=warnings,
    )


def _objective(
    refs: list[PreparedReference],
    free: list[Component],
    loss: str,
    robust_scale: float,
    checkpoints: int | None,
) -> Objective:
    adjoint = diffrax.RecursiveCheckpointAdjoint(checkpoints=checkpoints)
    terms = []
    for i, (r, a, keep) in enumerate(zip(refs, *assignments(refs, free), strict=True)):
        # Tolerances travel as data (a new tolerance does not recompile).
        solver = dataclasses.replace(r.run.solver, adjoint=adjoint, rtol=0.0, atol=0.0)
        solver = with_stage_loop(solver)
        offset = np.array([float(c.kind == "offset" and c.reference == i) for c in free])
        bias = np.zeros((6, len(free)))
        for j, c in enumerate(free):
            if c.kind == "bias" and c.reference == i:
                bias[CHANNELS.index(c.channel), j] = 1.0
        terms.append(
            Term(
                model=r.run.model,
                assign=jnp.asarray(a),
                keep=jnp.asarray(keep),
                ts=jnp.asarray(r.ts),
                obs=jnp.asarray(r.obs),
                mask=jnp.asarray(r.mask),
                scale=jnp.asarray(r.scale),
                weight=jnp.asarray(r.weight / float(r.mask.sum())),
                rtol=jnp.asarray(float(r.run.solver.rtol)),
                atol=jnp.asarray(float(r.run.solver.atol)),
                offset=jnp.asarray(offset),
                bias=jnp.asarray(bias),
                solver=solver,
                timed=bool(offset.any()),
            )
        )
    return Objective(
        terms=tuple(terms),
        lo=jnp.asarray(np.array([c.lo if math.isfinite(c.lo) else 0.0 for c in free])),
        hi=jnp.asarray(np.array([c.hi if math.isfinite(c.hi) else 1.0 for c in free])),
        ref=jnp.asarray(
            np.array([c.scale if c.signed else max(c.start - c.lo, 1e-300) for c in free])
        ),
        delta=jnp.asarray(float(robust_scale)),
        kinds=tuple(resolved_kind(c.transform, c.lo, c.hi) for c in free),
        loss=loss,
    )
