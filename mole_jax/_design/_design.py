"""`design`: optimise a study's variables, and say how good and how robust the result is."""

import copy
import dataclasses
import math
import time

import numpy as np

from .._config import BY_NAME, ConfigError, with_values
from .._progress import AbstractProgressMeter, QuietProgressMeter
from .._run import METRIC_UNITS
from ._lockstep import lockstep
from ._optimise import Scaled, StartResult, multipliers, run_start, starting_points
from ._problem import DesignProblem
from ._study import DesignStudy

#: The largest KKT residual (of the scaled problem: `mole_jax._design._optimise.multipliers`)
#: at which a feasible SLSQP optimum counts as converged.
KKT_TOLERANCE = 1e-3


@dataclasses.dataclass
class DesignResult:
    """A finished design: the best start's optimum, its multipliers and sensitivities,
    and every start's result. `to_dict` is ``design.json``."""

    study: DesignStudy
    problem: DesignProblem
    converged: bool
    status: str
    x_start: np.ndarray  # design values at the configured start (the keys' units)
    x: np.ndarray  # at the optimum
    metrics_start: dict[str, list[float]]  # metric -> per scenario, exact
    metrics: dict[str, list[float]]
    objective_start: float
    objective: float
    constraints: list[dict]
    sensitivities: list[dict]
    kkt_residual: float
    bound_prices: list  # d objective*/d (the bound a variable sits at), or None
    starts: list[StartResult]
    best: int
    timing: dict
    warnings: list[str]

    def values(self) -> dict[str, float]:
        """The optimum's design values, by variable name."""
        return {v.name: float(x) for v, x in zip(self.study.variables, self.x, strict=True)}

    def config(self, scenario: int | None = None, *, start: bool = False) -> dict:
        """The run configuration of the optimum (or the start) in one scenario (default:
        the base, without scenario values)."""
        return design_config(self.study, self.x_start if start else self.x, scenario)

    def to_dict(self) -> dict:
        from .._version import __version__

        study = self.study
        variables = []
        for j, v in enumerate(study.variables):
            u = v.to_unit(self.x[j])
            at = "lower" if u <= 1e-6 else "upper" if u >= 1 - 1e-6 else None
            variables.append(
                {
                    "name": v.name,
                    "unit": v.unit,
                    "lo": v.lo,
                    "hi": v.hi,
                    "scale": "log" if v.log else "linear",
                    "start": float(self.x_start[j]),
                    "optimum": float(self.x[j]),
                    "at_bound": at,
                    "bound_price": _num(self.bound_prices[j])
                    if self.bound_prices[j] is not None
                    else None,
                }
            )
        starts = []
        for i, r in enumerate(self.starts):
            starts.append(
                {
                    "start": _plain(self.problem.x_of(r.start)),
                    "optimum": _plain(self.problem.x_of(r.u)),
                    "objective": _num(r.objective),
                    "feasible": r.feasible,
                    "violation": _num(r.violation),
                    "success": r.success,
                    "message": r.message,
                    "iterations": r.iterations,
                    "evaluations": r.evaluations,
                    "wall_s": r.wall_s,
                    "best": i == self.best,
                    "failed_at_start": r.failed,
                }
            )
        return {
            "mole_jax_version": __version__,
            "name": study.name,
            "converged": self.converged,
            "status": self.status,
            "objective": {
                "metric": study.objective,
                "unit": METRIC_UNITS[study.objective],
                "sense": "minimize" if study.sense > 0 else "maximize",
                "aggregate": study.aggregate if study.num_scenarios > 1 else None,
                "start": _num(self.objective_start),
                "optimum": _num(self.objective),
            },
            "variables": variables,
            "constraints": self.constraints,
            "sensitivities": self.sensitivities,
            "kkt_residual": _num(self.kkt_residual),
            "scenarios": [study.scenario_label(s) for s in range(study.num_scenarios)],
            "metrics": {
                "units": {m: METRIC_UNITS[m] for m in self.metrics},
                "start": {m: _plain(v) for m, v in self.metrics_start.items()},
                "optimum": {m: _plain(v) for m, v in self.metrics.items()},
            },
            "starts": starts,
            "history": [r.history for r in self.starts],
            "surrogate": {
                "kind": "log-sum-exp over the saved times",
                "temperatures": list(study.temperature),
                "relative_to": "each constraint's bound, the objective's start value",
            },
            "evaluations": sum(r.evaluations for r in self.starts),
            "compilations": self.problem.compilations,
            "timing": self.timing,
            "warnings": self.warnings,
            "units": "SI (m, kg, s, N, rad); each entry states its own",
        }


def _num(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _plain(a) -> list:
    return [_num(v) for v in np.ravel(np.asarray(a, float))]


def design_config(study: DesignStudy, x: np.ndarray, scenario: int | None = None) -> dict:
    """``study.base`` with the design values ``x`` (and a scenario's values) set."""
    values: dict = {}
    base_values = {}
    from .._config import resolve_values

    start = resolve_values(study.base).v
    for v, xi in zip(study.variables, x, strict=True):
        if v.index is None:
            values[v.key] = float(xi)
        else:
            current = base_values.setdefault(v.key, [float(a) for a in start[v.key][0]])
            current[v.index] = float(xi)
            values[v.key] = current
    if scenario is not None:
        for k, vals in study.scenarios.items():
            values[k] = copy.deepcopy(vals[scenario])
    return with_values(study.base, values)


def _constraint_report(study, problem, scaled, mult, ev, metrics) -> list[dict]:
    out = []
    for i, c in enumerate(study.constraints):
        rows = [(r, row) for r, row in enumerate(scaled.rows) if row[5] == i]
        values = metrics[c.metric]
        price, active = 0.0, False
        per = []
        for r, (_, s, sign, _, scale, _) in rows:
            mu = mult.rows[r]
            # Envelope theorem: d f*/d bound, the objective's unit per the metric's unit.
            p = -sign * study.sense * scaled.f_scale * mu / scale
            price += p
            active |= bool(mult.active[r])
            per.append(
                {
                    "scenario": study.scenario_label(s),
                    "bound": "max" if sign > 0 else "min",
                    "active": bool(mult.active[r]),
                    "multiplier": float(mu),
                    "price": p,
                }
            )
        unit = METRIC_UNITS[c.metric]
        out.append(
            {
                "metric": c.metric,
                "unit": unit,
                "min": c.lo,
                "max": c.hi,
                "values": _plain(values),
                "satisfied": bool(
                    all(
                        (c.hi is None or g <= c.hi + 1e-9 * max(abs(c.hi), 1))
                        and (c.lo is None or g >= c.lo - 1e-9 * max(abs(c.lo), 1))
                        for g in values
                    )
                ),
                "active": active,
                "price": price,
                "price_unit": f"{METRIC_UNITS[study.objective]} per {unit}",
                "rows": per,
            }
        )
    return out


def _sensitivity_report(study, problem, scaled, mult, u) -> list[dict]:
    d_smooth, _ = problem.sensitivities(u, scaled.temps)
    out = []
    for k, name in enumerate(problem.sensitivity_names):
        key, index = problem.spec.sensitivities[k]
        d = d_smooth[k]  # (uses, scenarios)
        j = scaled.objective_use
        _, dF = scaled._aggregate(scaled.evaluate(u).smooth[j], d[None, j, :], scaled.temps[j])
        dF = scaled.sense * float(np.ravel(dF)[0]) / scaled.f_scale
        dc = np.array([-sign * d[i, s] / scale for i, s, sign, _, scale, _ in scaled.rows])
        dF_star = dF - float(mult.rows @ dc) if dc.size else dF
        d_log = study.sense * scaled.f_scale * dF_star
        vals = np.asarray(problem.values[key], float)
        theta = vals[:, index] if index is not None else vals
        same = bool(np.all(theta == theta[0]))
        unit = BY_NAME[key].unit
        if index is not None and "," in unit:
            unit = unit.split(",")[index].strip()
        out.append(
            {
                "key": name,
                "unit": unit,
                "value": float(theta[0]) if same else None,
                "d_objective_d_log_key": d_log,
                "d_objective_d_key": d_log / float(theta[0]) if same else None,
            }
        )
    return out


def _bound_prices(study, problem, scaled, mult, u) -> list:
    """For a variable at a bound, ``d objective*/d bound`` (the objective's unit per the
    variable's): the Lagrangian's derivative along it, what moving the bound gains."""
    r = mult.grad_F - mult.jac_c.T @ mult.rows
    x = problem.x_of(u)
    out = []
    for j, v in enumerate(study.variables):
        if not (mult.at_lower[j] or mult.at_upper[j]):
            out.append(None)
            continue
        dx_du = x[j] * np.log(v.hi / v.lo) if v.log else v.hi - v.lo
        out.append(float(study.sense * scaled.f_scale * r[j] / dx_du))
    return out


def _run_starts(study, problem, ev0, scaled, u_starts, progress) -> list:
    """`run_start` from each start, one after another (``scaled`` serving them all), or
    as the lanes of one `lockstep` batch where the study asks for it."""
    if len(u_starts) == 1 or not study.lockstep:
        results = []
        for i, u0 in enumerate(u_starts):
            label = f"start {i + 1}/{len(u_starts)}, " if len(u_starts) > 1 else ""
            progress.init(f"optimising {label}".rstrip(", "), None)
            r = run_start(scaled, u0, progress=progress, label=label)
            progress.close(
                f"{study.objective} {r.objective:.6g}" + ("" if r.feasible else " (infeasible)")
            )
            results.append(r)
        return results
    # Every start its own lane, their evaluations one batched call (`lockstep`).
    lanes = [Scaled(problem, ev0) for _ in u_starts]

    def job(lane, u0):
        def run(evaluate):
            lanes[lane].evaluate_fn = evaluate
            return run_start(lanes[lane], u0)

        return run

    with progress.phase(f"optimising from {len(u_starts)} starts in lockstep"):
        results = lockstep(problem, [job(i, u0) for i, u0 in enumerate(u_starts)])
    for i, r in enumerate(results):
        state = "" if r.feasible else " (infeasible)"
        progress.message(f"start {i + 1}: {study.objective} {r.objective:.6g}{state}")
    return results


def _best(study, results) -> int:
    """The index of the best result: feasible first, then not failed, then the best
    objective."""
    return min(
        range(len(results)),
        key=lambda i: (
            not results[i].feasible,
            results[i].failed,
            study.sense * results[i].objective if math.isfinite(results[i].objective) else math.inf,
        ),
    )


def _status(r, mult) -> tuple[bool, str]:
    """Whether the best start converged, and the sentence that says so or why not."""
    if r.success and r.feasible and mult.residual < KKT_TOLERANCE:
        return True, "converged: feasible, SLSQP finished, KKT conditions hold"
    why = []
    if not r.feasible:
        why.append(f"infeasible (largest violation {r.violation:.3g} of a bound's scale)")
    if not r.success:
        why.append(f"SLSQP: {r.message}")
    if mult.residual >= KKT_TOLERANCE:
        why.append(f"KKT residual {mult.residual:.2g}")
    return False, "not converged: " + "; ".join(why)


def design(study: DesignStudy, *, progress: AbstractProgressMeter | None = None) -> DesignResult:
    """Optimise ``study`` (`mole_jax.load_design`): SLSQP from each start through the
    study's smoothing temperatures; the best feasible start is the result.

    Raises `mole_jax.ConfigError` when no start can be solved (the message names the
    scenario). See ``docs/design.md``.
    """
    progress = QuietProgressMeter() if progress is None else progress
    t0 = time.perf_counter()
    problem = DesignProblem(study)
    u_starts = starting_points(problem, study.starts, study.seed)
    with progress.phase(
        f"compiling the design program ({study.num_scenarios} scenario"
        f"{'s' if study.num_scenarios > 1 else ''}, "
        f"{problem.num_variables} variables)"
    ):
        ev0 = problem.evaluate(u_starts[0], np.ones(len(problem.spec.uses)))
    t_compile = time.perf_counter() - t0
    if not np.all(ev0.ok):
        bad = [study.scenario_label(s) for s in np.flatnonzero(~ev0.ok)]
        raise ConfigError(
            f"{study.name}: the start cannot be solved in scenario(s) "
            f"{'; '.join(bad)}: no design to start from"
        )
    scaled = Scaled(problem, ev0)
    results = _run_starts(study, problem, ev0, scaled, u_starts, progress)
    best = _best(study, results)
    r = results[best]
    with progress.phase("multipliers and sensitivities"):
        scaled.set_temperature(study.temperature[-1])
        mult = multipliers(scaled, r.u)
        ev = problem.evaluate(r.u, scaled.temps)
        metrics = {m: ev.exact[j].tolist() for j, m in enumerate(problem.metrics)}
        metrics_start = {m: ev0.exact[j].tolist() for j, m in enumerate(problem.metrics)}
        constraints = _constraint_report(study, problem, scaled, mult, ev, metrics)
        sens = _sensitivity_report(study, problem, scaled, mult, r.u)
    bound_prices = _bound_prices(study, problem, scaled, mult, r.u)
    converged, status = _status(r, mult)
    x_start = problem.x_of(u_starts[0])
    return DesignResult(
        study=study,
        problem=problem,
        converged=converged,
        status=status,
        x_start=x_start,
        x=problem.x_of(r.u),
        metrics_start=metrics_start,
        metrics=metrics,
        objective_start=scaled.exact_objective(ev0),
        objective=r.objective,
        constraints=constraints,
        sensitivities=sens,
        kkt_residual=mult.residual,
        bound_prices=bound_prices,
        starts=results,
        best=best,
        timing={"compile_s": t_compile, "total_s": time.perf_counter() - t0},
        warnings=list(study.warnings),
    )
