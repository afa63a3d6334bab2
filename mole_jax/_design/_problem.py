"""A design study's compiled evaluation: metrics of every scenario and their derivatives.

The map from the scaled design vector to the metrics is one traced function:

    u in [0, 1]^n  ->  design values x  ->  primary key values of every scenario
    ->  batched `Model` (`build_model`, vmapped)  ->  save times from each run's duration
    ->  `solve`  ->  `outputs`  ->  exact metrics and smooth surrogates

It also takes ``s``, one log-factor per *sensitivity key* (the numeric keys that are not
design variables, each multiplied by ``exp(s_k)`` in every scenario; ``s = 0`` at the
design), so that the sensitivities of the optimum come from the same program.

Derivatives are forward mode (`diffrax.ForwardMode`): a design has a handful of variables
and many outputs (every constraint in every scenario), the case forward mode is for. The
program pushes a fixed number of tangents (one per design variable), so the sensitivity
directions are pushed through the same compiled program, a variable's worth at a time,
without a second compile. The program is compiled once per structure (`Program`): a new
start, temperature or bound never recompiles.
"""

import dataclasses
import functools

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

from .._config import BY_NAME, SOLVERS, Structure, build_model, load_run, resolve_values
from .._outputs import outputs
from .._program import Program
from .._simulate import SolverConfig, solve, with_stage_loop
from ._metrics import METRICS, TRACKING_ONLY, exact_metrics, metric
from ._study import DesignStudy


@dataclasses.dataclass(frozen=True)
class Spec:
    """What the compiled program is built for (static: part of its compile key)."""

    structure: Structure
    variables: tuple  # (key, index, log) per design variable
    sensitivities: tuple  # (key, index) per sensitivity key
    cy_follows_cx: bool
    k2_ratio: bool  # the lateral stiffness follows the axial one by soil.k2_over_k1
    plan_duration: bool  # the configuration gives plan.duration
    num_save: int
    uses: tuple  # metric of each smoothed use (objective first, then constraints)
    metrics: tuple  # exact metrics reported


def _set(v: dict, key: str, index, value) -> None:
    a = v[key]
    v[key] = a.at[:, index].set(value) if index is not None else jnp.broadcast_to(value, a.shape)


def _scale(v: dict, key: str, index, factor) -> None:
    a = v[key]
    v[key] = a.at[:, index].multiply(factor) if index is not None else a * factor


def _evaluate(spec: Spec, z, temps, lo, hi, values, rtol, atol, stage_loop=True):
    n = len(spec.variables)
    u, s = z[:n], z[n:]
    v = {k: jnp.asarray(a) for k, a in values.items()}
    for j, (key, index, log) in enumerate(spec.variables):
        x = lo[j] * (hi[j] / lo[j]) ** u[j] if log else lo[j] + u[j] * (hi[j] - lo[j])
        _set(v, key, index, x)
    for k, (key, index) in enumerate(spec.sensitivities):
        _scale(v, key, index, jnp.exp(s[k]))
    if spec.cy_follows_cx:
        v["damping.cy"] = v["damping.cx"]
    if spec.k2_ratio:
        linear = spec.structure.soil_model == "linear"
        axial, lateral = (
            ("soil.slope_axial", "soil.slope_lateral") if linear else ("soil.k1", "soil.k2")
        )
        v[lateral] = values["__k2_ratio"] * v[axial]
    v.pop("__k2_ratio", None)
    model = jax.vmap(functools.partial(build_model, spec.structure))(v)
    if spec.structure.tracking:
        # Per member: a batched Plan's own `duration` would sum every member's lengths.
        plan_duration = jax.vmap(lambda m: m.driver.plan.duration)(model)
        duration = v["plan.duration"] if spec.plan_duration else plan_duration
    else:
        duration = v["drive.duration"]
    ts = jax.vmap(lambda d: jnp.linspace(0.0, d, spec.num_save))(duration)
    config = SolverConfig(
        solver=SOLVERS[spec.structure.method](),
        max_steps=spec.structure.max_steps,
        adjoint=diffrax.ForwardMode(),
    )
    if stage_loop:
        # One point's program compiles in less time with the stages in a loop; a batch of
        # points (lanes) runs faster with them unrolled (benchmarks/RESULTS.md, "Stages
        # in a loop").
        config = with_stage_loop(config)

    def one(model, ts):
        sol = solve(model, ts, dataclasses.replace(config, rtol=rtol, atol=atol))
        return outputs(model, sol), sol.ok, sol.num_steps

    o, ok, steps = jax.vmap(one)(model, ts)
    smooth = jnp.stack([metric(o, m, temps[i]) for i, m in enumerate(spec.uses)])
    every = exact_metrics(o)
    exact = jnp.stack([every[m] for m in spec.metrics])
    return (smooth, exact), (ok, steps)


def _program(spec: Spec, z, basis, temps, lo, hi, values, rtol, atol, stage_loop=True):
    f = functools.partial(
        _evaluate,
        spec,
        temps=temps,
        lo=lo,
        hi=hi,
        values=values,
        rtol=rtol,
        atol=atol,
        stage_loop=stage_loop,
    )

    def push(t):
        return jax.jvp(f, (z,), (t,), has_aux=True)

    primal, tangents, aux = jax.vmap(push, out_axes=(None, 0, None))(basis)
    return primal, tangents, aux


#: One design point's program. XLA's optimisation level 1 (as calibration's program)
#: compiles it faster at the same run time (benchmarks/RESULTS.md, "Stages in a loop").
_PROGRAM = Program(_program, "design", {"xla_backend_optimization_level": 1})


def _lanes_program(spec: Spec, z, basis, temps, lo, hi, values, rtol, atol):
    """`_program` for a batch of points (``z``: ``(lanes, n)``, ``temps``: ``(lanes,
    uses)``): the lanes of `lockstep` optimisations, one vmapped call."""
    unrolled = functools.partial(_program, stage_loop=False)
    return jax.vmap(unrolled, in_axes=(None, 0, None, 0, None, None, None, None, None))(
        spec, z, basis, temps, lo, hi, values, rtol, atol
    )


_LANES = Program(_lanes_program, "design_lanes")


@dataclasses.dataclass(frozen=True)
class Evaluation:
    """The metrics at one point: ``smooth`` ``(uses, scenarios)``, ``exact``
    ``(metrics, scenarios)``, their derivatives with respect to the pushed directions
    (``d_smooth`` ``(directions, uses, scenarios)``), and each scenario's solve status."""

    smooth: np.ndarray
    exact: np.ndarray
    d_smooth: np.ndarray
    d_exact: np.ndarray
    ok: np.ndarray
    num_steps: np.ndarray


class DesignProblem:
    """The compiled evaluation of a `DesignStudy` (see the module docstring)."""

    def __init__(self, study: DesignStudy, extra_metrics: tuple[str, ...] = ()):
        self.study = study
        run = load_run(study.base, name=study.name)
        vals = resolve_values(study.base, study.scenarios or None)
        self.structure = vals.structure
        design_keys = {v.key for v in study.variables}
        given = vals.given
        cy_follows = "damping.cy" not in given and "damping.cy" not in design_keys
        k2_ratio = "soil.k2_over_k1" in given
        lateral = "soil.slope_lateral" if vals.structure.soil_model == "linear" else "soil.k2"
        values = {k: np.asarray(a, dtype=float) for k, a in vals.v.items()}
        if k2_ratio:
            axial = "soil.slope_axial" if lateral == "soil.slope_lateral" else "soil.k1"
            with np.errstate(divide="ignore", invalid="ignore"):
                values["__k2_ratio"] = np.where(
                    values[axial] != 0, values[lateral] / values[axial], 0.0
                )
        followers = {"damping.cy"} if cy_follows else set()
        if k2_ratio:
            followers.add(lateral)
        # Sensitivity keys: the numeric keys the model is built from, not designed, not
        # following another key, and not zero (a relative change of 0 is none).
        sens = []
        for name, a in vals.v.items():
            key = BY_NAME[name]
            if not key.designable or name in followers:
                continue
            comps = range(a.shape[1]) if a.ndim == 2 else [None]
            for c in comps:
                if any(v.key == name and v.index == c for v in study.variables):
                    continue
                if name in design_keys and c is None:
                    continue
                col = a[:, c] if c is not None else a
                if np.all(col != 0):
                    sens.append((name, c))
        self.sensitivity_names = tuple(k if c is None else f"{k}[{c}]" for k, c in sens)
        tracking = vals.structure.tracking
        uses = (study.objective, *(c.metric for c in study.constraints), *extra_metrics)
        metrics = tuple(m for m in METRICS if tracking or m not in TRACKING_ONLY)
        self.metrics = metrics
        self.spec = Spec(
            structure=vals.structure,
            variables=tuple((v.key, v.index, v.log) for v in study.variables),
            sensitivities=tuple(sens),
            cy_follows_cx=cy_follows,
            k2_ratio=k2_ratio,
            plan_duration="plan.duration" in given,
            num_save=study.num_save or int(run.ts.shape[0]),
            uses=uses,
            metrics=metrics,
        )
        self.values = values
        self.lo = np.array([v.lo for v in study.variables])
        self.hi = np.array([v.hi for v in study.variables])
        self.rtol = np.asarray(run.solver.rtol, float)
        self.atol = np.asarray(run.solver.atol, float)
        self.num_variables = len(study.variables)
        self.num_sensitivities = len(sens)
        self.evaluations = 0

    @property
    def compilations(self) -> int:
        return _PROGRAM.compilations + _LANES.compilations

    def x_of(self, u: np.ndarray) -> np.ndarray:
        """Design values (the keys' units) of scaled ``u``."""
        u = np.asarray(u, float)
        out = self.lo + u * (self.hi - self.lo)
        for j, v in enumerate(self.study.variables):
            if v.log:
                out[j] = v.lo * (v.hi / v.lo) ** u[j]
        return out

    def u_of(self, x: np.ndarray) -> np.ndarray:
        return np.array([v.to_unit(xi) for v, xi in zip(self.study.variables, x, strict=True)])

    def _call(self, u, s, basis, temps) -> Evaluation:
        z = np.concatenate([np.asarray(u, float), np.asarray(s, float)])
        (smooth, exact), (d_smooth, d_exact), (ok, steps) = _PROGRAM(
            self.spec,
            z,
            basis,
            np.asarray(temps, float),
            self.lo,
            self.hi,
            self.values,
            self.rtol,
            self.atol,
        )
        self.evaluations += 1
        return Evaluation(*(np.asarray(a) for a in (smooth, exact, d_smooth, d_exact, ok, steps)))

    def evaluate_lanes(self, us, temps) -> list[Evaluation]:
        """`evaluate` at several points at once (one compiled batch per number of points):
        ``us`` ``(lanes, variables)``, ``temps`` ``(lanes, uses)``."""
        n, k = self.num_variables, self.num_sensitivities
        us = np.asarray(us, float)
        z = np.concatenate([us, np.zeros((us.shape[0], k))], axis=1)
        basis = np.concatenate([np.eye(n), np.zeros((n, k))], axis=1)
        (smooth, exact), (d_smooth, d_exact), (ok, steps) = _LANES(
            self.spec,
            z,
            basis,
            np.asarray(temps, float),
            self.lo,
            self.hi,
            self.values,
            self.rtol,
            self.atol,
        )
        self.evaluations += 1
        arrays = [np.asarray(a) for a in (smooth, exact, d_smooth, d_exact, ok, steps)]
        return [Evaluation(*(a[i] for a in arrays)) for i in range(us.shape[0])]

    def evaluate(self, u, temps) -> Evaluation:
        """Metrics at scaled design ``u`` and their derivatives with respect to ``u``."""
        n, k = self.num_variables, self.num_sensitivities
        basis = np.concatenate([np.eye(n), np.zeros((n, k))], axis=1)
        return self._call(u, np.zeros(k), basis, temps)

    def sensitivities(self, u, temps) -> tuple[np.ndarray, np.ndarray]:
        """Derivatives of the smooth and exact metrics with respect to each sensitivity
        key's log-factor, at ``u``: ``(keys, uses, scenarios)`` and ``(keys, metrics,
        scenarios)``; pushed through the same program, a variable's count of keys per
        call."""
        n, k = self.num_variables, self.num_sensitivities
        d_s, d_e = [], []
        for start in range(0, k, n):
            rows = list(range(start, min(start + n, k)))
            basis = np.zeros((n, n + k))
            for r, j in enumerate(rows):
                basis[r, n + j] = 1.0
            ev = self._call(u, np.zeros(k), basis, temps)
            d_s.append(ev.d_smooth[: len(rows)])
            d_e.append(ev.d_exact[: len(rows)])
        if not d_s:
            nu, ns = len(self.spec.uses), self.study.num_scenarios
            return np.zeros((0, nu, ns)), np.zeros((0, len(self.metrics), ns))
        return np.concatenate(d_s), np.concatenate(d_e)
