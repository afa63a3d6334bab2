"""Pareto fronts by epsilon constraints: the study's objective against a second metric.

The front's two ends are the study's own optimum (where the second metric takes the
value ``m_hi``) and the design that minimises the second metric under the study's
constraints (``m_lo``). Between them, epsilon constraints ``metric <= eps`` (in every
scenario), ``eps`` evenly spaced from ``m_hi`` down to ``m_lo``, each optimised from its
neighbour's design (warm starts: neighbouring points of a front have neighbouring
designs) at the last, sharpest temperature only. The second metric is one more output of
the study's program, and bounds are data: one compiled program serves the whole front.

The points run one after another, not as one batch of lanes (`lockstep`): a lockstep
batch runs at the pace of its stiffest lane, and a front's points have no good
independent starts; on study (c) the batch is slower and reaches fewer feasible points
(``docs/design.md``).
"""

import dataclasses
import math
import pathlib
import time

import numpy as np

from .._run import METRIC_UNITS
from ._metrics import METRICS, TRACKING_ONLY
from ._optimise import Scaled, run_start, starting_points
from ._problem import DesignProblem
from ._study import Constraint, DesignError, DesignStudy


@dataclasses.dataclass
class ParetoResult:
    """Points of the front, from the study's optimum (largest second metric) down."""

    study: DesignStudy
    metric: str
    eps: np.ndarray  # the epsilon bound of each point (NaN for the study's optimum)
    objective: np.ndarray  # exact aggregated objective of each point
    second: np.ndarray  # exact second metric (worst scenario) of each point
    feasible: np.ndarray
    x: np.ndarray  # (points, variables) design values
    wall_s: float
    compile_s: float


class ParetoArgumentError(DesignError):
    """A `pareto` argument that cannot be used: ``argument`` (``"metric"`` or
    ``"points"``) and ``detail``, what is wrong with it; the message names both."""

    def __init__(self, argument: str, value, detail: str):
        super().__init__(f"pareto: {argument} = {value!r}: {detail}")
        self.argument, self.value, self.detail = argument, value, detail


def pareto(study: DesignStudy, metric: str, points: int, *, progress=None) -> ParetoResult:
    """Trace the front of ``study``'s objective against ``metric`` (see the module
    docstring) with ``points`` points, ends included."""
    if metric not in METRICS:
        raise ParetoArgumentError(
            "metric", metric, f"unknown metric; metrics: {', '.join(METRICS)}"
        )
    if points < 2:
        raise ParetoArgumentError("points", points, "must be at least 2")
    if metric == study.objective:
        raise ParetoArgumentError("metric", metric, "that is the objective; give a second metric")
    t0 = time.perf_counter()
    # A metric the study already constrains is already an output of its program.
    known = metric in (c.metric for c in study.constraints)
    problem = DesignProblem(study, extra_metrics=() if known else (metric,))
    if not problem.structure.tracking and metric in TRACKING_ONLY:
        raise ParetoArgumentError("metric", metric, "needs a plan (PD tracking)")
    u0 = starting_points(problem, 1, study.seed)[0]
    ev0 = problem.evaluate(u0, np.ones(len(problem.spec.uses)))
    compile_s = time.perf_counter() - t0
    if not np.all(ev0.ok):
        raise DesignError(f"{study.name}: the start cannot be solved")
    index = problem.metrics.index(metric)
    use = problem.spec.uses.index(metric, 1)

    def second(u, scaled):
        ev = problem.evaluate(u, scaled.temps)
        return float(np.max(ev.exact[index])), ev

    def step(label):
        if progress is not None:
            progress.init(label)

    def done(info):
        if progress is not None:
            progress.close(info)

    step("Pareto front: the study's optimum")
    main = Scaled(problem, ev0)
    r = run_start(main, u0)
    _feasible_end(study, r, "the study's optimum", metric)
    m_hi, _ = second(r.u, main)
    done(f"{study.objective} {r.objective:.6g}, {metric} {m_hi:.6g}")
    step(f"Pareto front: the least {metric}")
    low = Scaled(problem, ev0, objective_use=use, sense=1.0)
    r_lo = run_start(low, r.u)
    _feasible_end(study, r_lo, f"the least {metric}", metric)
    m_lo, _ = second(r_lo.u, low)
    done(f"{metric} {m_lo:.6g}")
    eps_grid = np.linspace(m_hi, m_lo, points)
    rows = [(math.nan, r.objective, m_hi, r.feasible, problem.x_of(r.u))]
    u = r.u
    for k, eps in enumerate(eps_grid[1:-1], start=2):
        step(f"Pareto front: point {k}/{points}, {metric} <= {eps:.6g}")
        constraint = Constraint(metric, None, float(eps))
        # Warm-started from its neighbour, whose design is already nearly right: only the
        # last, sharpest temperature is needed.
        s_eps = dataclasses.replace(
            study,
            constraints=(*study.constraints, constraint),
            temperature=study.temperature[-1:],
        )
        scaled = Scaled(problem, ev0, s_eps)
        res = run_start(scaled, u)
        if res.feasible:
            u = res.u
        m, _ = second(res.u, scaled)
        rows.append((float(eps), res.objective, m, res.feasible, problem.x_of(res.u)))
        done(f"{study.objective} {res.objective:.6g}" + ("" if res.feasible else " (infeasible)"))
    lo_objective = main.exact_objective(problem.evaluate(r_lo.u, main.temps))
    rows.append((float(m_lo), lo_objective, m_lo, r_lo.feasible, problem.x_of(r_lo.u)))
    eps, obj, sec, feas, xs = zip(*rows, strict=True)
    return ParetoResult(
        study=study,
        metric=metric,
        eps=np.array(eps),
        objective=np.array(obj),
        second=np.array(sec),
        feasible=np.array(feas),
        x=np.stack(xs),
        wall_s=time.perf_counter() - t0,
        compile_s=compile_s,
    )


def _feasible_end(study: DesignStudy, r, end: str, metric: str) -> None:
    """Refuse a front whose end is not a feasible design: its epsilon grid would span
    nothing meaningful (every point warm-starts from an infeasible neighbour)."""
    if r.feasible:
        return
    raise DesignError(
        f"{study.name}: the front's end, {end}, is infeasible (largest scaled violation "
        f"{r.violation:.3g}; SLSQP: {r.message}); the front needs both ends feasible: "
        f"bound {metric} by a constraint, or change the start or the bounds"
    )


def write_pareto(result: ParetoResult, folder: pathlib.Path) -> dict[str, str]:
    """``pareto.csv`` and ``pareto.png`` into ``folder``; returns the files that failed
    (name -> reason), the figure never costing the table."""
    import csv

    study = result.study
    names = [v.name for v in study.variables]
    ou, mu = METRIC_UNITS[study.objective], METRIC_UNITS[result.metric]
    with open(folder / "pareto.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "point",
                f"eps_{result.metric} [{mu}]",
                f"{study.objective} [{ou}]",
                f"{result.metric} [{mu}]",
                "feasible",
                *(f"{n} [{v.unit}]" for n, v in zip(names, study.variables, strict=True)),
            ]
        )
        for i in range(len(result.eps)):
            e = result.eps[i]
            w.writerow(
                [
                    i + 1,
                    "" if not math.isfinite(e) else f"{e:.9g}",
                    f"{result.objective[i]:.9g}",
                    f"{result.second[i]:.9g}",
                    bool(result.feasible[i]),
                    *(f"{x:.9g}" for x in result.x[i]),
                ]
            )
    errors = {}
    try:
        from .._plot import pyplot

        plt = pyplot()
        fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.5), layout="constrained")
        ok = result.feasible
        a.plot(result.second[ok], result.objective[ok], "o-", color="C0", label="feasible")
        if np.any(~ok):
            a.plot(result.second[~ok], result.objective[~ok], "x", color="C3", label="infeasible")
        a.set_xlabel(f"{result.metric} [{mu}]")
        a.set_ylabel(f"{study.objective} [{ou}]")
        a.set_title("the front (each point an optimum)")
        a.legend()
        for j, v in enumerate(study.variables):
            val = result.x[:, j]
            rel = v.to_unit(val)
            b.plot(result.second, rel, ".-", label=v.name)
        b.set_xlabel(f"{result.metric} [{mu}]")
        b.set_ylabel("variable within its bounds [0 = lo, 1 = hi]")
        b.set_title("the designs along the front")
        b.legend(fontsize=7, ncol=2)
        fig.suptitle(f"{study.name}: {study.objective} against {result.metric}")
        fig.savefig(folder / "pareto.png", dpi=110)
        plt.close(fig)
    except Exception as e:  # noqa: BLE001 (a figure never costs the table)
        errors["pareto.png"] = f"{type(e).__name__}: {e}"
    return errors
