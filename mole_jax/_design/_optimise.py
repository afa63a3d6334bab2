"""Constrained optimisation of a design: SLSQP on the scaled problem, KKT multipliers.

**The scaled problem.** Variables are ``u in [0, 1]^n`` (log-linear for log-scaled
variables). The objective is ``F = sense * agg_s(f_s) / f_scale`` with ``f_scale`` the
absolute aggregated objective at the start (1 if 0), and every bound of every constraint
in every scenario is one row ``c >= 0``: ``(hi - g_s) / g_scale`` or
``(g_s - lo) / g_scale``, ``g_scale`` the bound's magnitude (1 if 0). Maxima enter through
their smooth surrogate (`_metrics`), at temperatures ``tau = t * scale`` for each ``t``
of the study's ``temperature`` list in turn, each stage warm-started from the last, so
the final stage's surrogate is within about ``t_last`` (relative) of the exact maximum.

**The optimiser** is SciPy's SLSQP (sequential quadratic programming) with the jitted
values and forward-mode Jacobians of `DesignProblem`; ``docs/design.md`` says why.

**Multipliers.** At the result, the rows and variables within `CANDIDATE` of binding are
found (SLSQP stops within its tolerance of a bound, not on it), and the KKT multipliers
``mu >= 0`` solve
``grad F = sum_j mu_j grad c_j + (bound multipliers)`` by non-negative least squares
(independently of SLSQP's internals). The relative residual of that fit is the KKT
residual (small at a true constrained optimum). The envelope theorem then gives:

- a constraint's *price*, ``d f* / d bound = -sense f_scale mu / g_scale`` for an upper
  bound (``+`` for a lower one): what relaxing the bound by one unit gains;
- the sensitivity to a non-design key ``theta``: ``d f*/d log theta = sense f_scale
  (dF/ds - sum_j mu_j dc_j/ds)``, ``s = log theta``.
"""

import dataclasses
import math
import time

import numpy as np

from ._problem import DesignProblem, Evaluation

#: A row with ``c`` at or below this (scaled: a fraction of its bound) counts as active.
ACTIVE = 1e-3
#: Rows and bounds within this of binding are candidates for a multiplier (the fit leaves
#: those that do not bind at 0): SLSQP stops within its tolerance of a bound, not on it.
CANDIDATE = 1e-2
#: Exact metrics may exceed a bound by this much (relative to its scale) and count as
#: feasible: the final surrogate is conservative, so a feasible design meets it exactly.
FEASIBLE = 1e-6


@dataclasses.dataclass
class StartResult:
    """One start's optimisation."""

    start: np.ndarray  # u
    u: np.ndarray
    success: bool
    message: str
    iterations: int
    evaluations: int
    objective: float  # exact aggregated objective, the metric's unit
    feasible: bool
    violation: float  # largest scaled violation of the exact constraints
    history: list[dict]
    wall_s: float
    failed: bool = False  # a solve failed at the start: nothing optimised


class Scaled:
    """The scaled objective and constraint rows of `DesignProblem` at given temperatures
    (see the module docstring), with one evaluation cached per point."""

    def __init__(
        self,
        problem: DesignProblem,
        start: Evaluation,
        study=None,
        *,
        objective_use: int = 0,
        sense: float | None = None,
    ):
        # ``study`` may differ from the problem's in its bounds and constraints' bounds
        # (a Pareto front's epsilon constraints), never in the metrics the program
        # computes: ``problem.spec.uses`` holds the objective, then every constraint's
        # metric, then any extra metric (a Pareto front's second one).
        self.problem = problem
        #: How a point is evaluated: the problem's own program, or a `Lockstep` lane.
        self.evaluate_fn = problem.evaluate
        self.evaluations = 0
        study = problem.study if study is None else study
        self.study = study
        self.objective_use = objective_use
        objective = problem.spec.uses[objective_use]
        self.objective_metric = objective
        self.sense = study.sense if sense is None else sense
        self.aggregate = study.aggregate
        f0 = self._aggregate(start.exact[problem.metrics.index(objective)])[0]
        self.f_scale = abs(f0) if f0 != 0 and math.isfinite(f0) else 1.0
        uses = problem.spec.uses
        rows = []  # (use index, scenario, +1 upper / -1 lower, bound, scale, constraint)
        for ci, c in enumerate(study.constraints):
            i = uses.index(c.metric, 1)
            for s in range(study.num_scenarios):
                for sign, b in ((1.0, c.hi), (-1.0, c.lo)):
                    if b is not None:
                        m = start.exact[problem.metrics.index(c.metric), s]
                        scale = abs(b) if b != 0 else (abs(m) if m != 0 else 1.0)
                        rows.append((i, s, sign, b, scale, ci))
        self.rows = rows
        scales = np.ones(len(uses))
        scales[objective_use] = self.f_scale
        for c in study.constraints:
            i = uses.index(c.metric, 1)
            if i != objective_use:
                scales[i] = abs(c.hi if c.hi is not None else c.lo) or 1.0
        for i, m in enumerate(uses):
            if i != objective_use and not any(c.metric == m for c in study.constraints):
                v = float(np.mean(np.abs(start.exact[problem.metrics.index(m)])))
                scales[i] = v if v > 0 and math.isfinite(v) else 1.0
        self.use_scales = scales
        self.temps = self.use_scales
        self._cache: tuple[bytes, Evaluation] | None = None
        self.last_good: float | None = None
        self.history: list[dict] = []

    def set_temperature(self, t: float) -> None:
        self.temps = self.use_scales * t
        self._cache = None

    def _aggregate(self, per_scenario: np.ndarray, d: np.ndarray | None = None, tau=None):
        """The objective over scenarios (mean, or worst case: the largest for a
        minimised metric, the smallest for a maximised one, smoothed at ``tau``)."""
        if self.aggregate == "mean" or per_scenario.size == 1:
            val = np.mean(per_scenario)
            return val, None if d is None else np.mean(d, axis=-1)
        a = self.sense * per_scenario
        if tau is None:
            return self.sense * np.max(a), None
        m = np.max(a)
        w = np.exp((a - m) / tau)
        val = self.sense * (m + tau * np.log(np.sum(w)))
        w = w / np.sum(w)
        return val, None if d is None else d @ w

    def evaluate(self, u) -> Evaluation:
        key = np.asarray(u, float).tobytes()
        if self._cache is None or self._cache[0] != key:
            self._cache = (key, self.evaluate_fn(u, self.temps))
            self.evaluations += 1
        return self._cache[1]

    def objective(self, u) -> tuple[float, np.ndarray]:
        ev = self.evaluate(u)
        if not np.all(ev.ok):
            # A failed solve is a point to back away from, never a NaN for SLSQP.
            bad = (self.last_good or 0.0) + 1.0
            return bad, np.zeros(self.problem.num_variables)
        k = self.objective_use
        val, d = self._aggregate(ev.smooth[k], ev.d_smooth[:, k, :], self.temps[k])
        F = self.sense * val / self.f_scale
        self.last_good = F
        self.history.append(
            {
                "objective": float(val),
                "violation": float(max(0.0, -np.min(self.rows_value(ev), initial=0.0))),
            }
        )
        return F, self.sense * d / self.f_scale

    def rows_value(self, ev: Evaluation) -> np.ndarray:
        out = np.empty(len(self.rows))
        for r, (i, s, sign, b, scale, _) in enumerate(self.rows):
            out[r] = sign * (b - ev.smooth[i, s]) / scale
        return out

    def constraints(self, u) -> np.ndarray:
        ev = self.evaluate(u)
        if not np.all(ev.ok):
            return -np.ones(len(self.rows))
        return self.rows_value(ev)

    def constraints_jac(self, u) -> np.ndarray:
        ev = self.evaluate(u)
        out = np.zeros((len(self.rows), self.problem.num_variables))
        if not np.all(ev.ok):
            return out
        for r, (i, s, sign, _, scale, _) in enumerate(self.rows):
            out[r] = -sign * ev.d_smooth[:, i, s] / scale
        return out

    def exact_violation(self, ev: Evaluation) -> float:
        """The largest scaled violation of a constraint by the exact metrics."""
        worst = 0.0
        for i, s, sign, b, scale, _ in self.rows:
            g = ev.exact[self.problem.metrics.index(self.problem.spec.uses[i]), s]
            worst = max(worst, -sign * (b - g) / scale)
        return worst

    def exact_objective(self, ev: Evaluation) -> float:
        index = self.problem.metrics.index(self.objective_metric)
        return float(self._aggregate(ev.exact[index])[0])


def _scipy_optimize():
    try:
        import scipy.optimize
    except ImportError:  # pragma: no cover (scipy is in the test extra)
        from .._errors import ConfigError

        raise ConfigError("design needs SciPy (SLSQP): pip install 'mole_jax[design]'") from None
    return scipy.optimize


def run_start(scaled: Scaled, u0: np.ndarray, *, progress=None, label: str = "") -> StartResult:
    """SLSQP from ``u0`` through the study's temperatures (see the module docstring)."""
    minimize = _scipy_optimize().minimize

    problem = scaled.problem
    study = scaled.study
    t_start = time.perf_counter()
    n = problem.num_variables
    scaled.history = []
    evaluations = scaled.evaluations
    ev0 = scaled.evaluate(u0)
    if not np.all(ev0.ok):
        return StartResult(
            u0,
            u0,
            False,
            "a solve failed at the start",
            0,
            1,
            math.nan,
            False,
            math.inf,
            [],
            time.perf_counter() - t_start,
            failed=True,
        )
    u = np.clip(np.asarray(u0, float), 0.0, 1.0)
    iterations, success, message = 0, False, ""
    for t in study.temperature:
        scaled.set_temperature(t)
        count = [0]

        def callback(xk, *_, count=count, t=t):
            count[0] += 1
            if progress is not None and scaled.history:
                h = scaled.history[-1]
                progress.step(
                    count[0],
                    f"{label}T {t:g}: {scaled.objective_metric} "
                    f"{h['objective']:.6g}, violation {h['violation']:.2g}",
                )

        cons = []
        if scaled.rows:
            cons = [{"type": "ineq", "fun": scaled.constraints, "jac": scaled.constraints_jac}]
        res = minimize(
            scaled.objective,
            u,
            jac=True,
            method="SLSQP",
            bounds=[(0.0, 1.0)] * n,
            constraints=cons,
            callback=callback,
            options={"maxiter": study.max_iterations, "ftol": study.tolerance},
        )
        u = np.clip(res.x, 0.0, 1.0)
        iterations += int(res.nit)
        success, message = bool(res.success), str(res.message)
    ev = scaled.evaluate(u)
    violation = scaled.exact_violation(ev) if np.all(ev.ok) else math.inf
    return StartResult(
        start=np.asarray(u0, float),
        u=u,
        success=success,
        message=message,
        iterations=iterations,
        evaluations=scaled.evaluations - evaluations,
        objective=scaled.exact_objective(ev) if np.all(ev.ok) else math.nan,
        feasible=bool(violation <= FEASIBLE),
        violation=float(violation),
        history=list(scaled.history),
        wall_s=time.perf_counter() - t_start,
    )


@dataclasses.dataclass
class Multipliers:
    """KKT multipliers at a result (see the module docstring)."""

    rows: np.ndarray  # mu per constraint row (0 where inactive)
    active: np.ndarray  # bool per row
    at_lower: np.ndarray  # bool per variable
    at_upper: np.ndarray
    residual: float  # |grad F - sum mu grad c - bounds| / |grad F|
    grad_F: np.ndarray
    jac_c: np.ndarray


def multipliers(scaled: Scaled, u: np.ndarray, *, bound_tol: float = 1e-6) -> Multipliers:
    nnls = _scipy_optimize().nnls

    _, g = scaled.objective(u)
    c = scaled.constraints(u)
    J = scaled.constraints_jac(u)
    active = c <= ACTIVE
    candidates = c <= CANDIDATE
    at_lo, at_hi = u <= bound_tol, u >= 1 - bound_tol
    near_lo, near_hi = u <= CANDIDATE, u >= 1 - CANDIDATE
    n = u.size
    eye = np.eye(n)
    A = np.concatenate([J[candidates].T, eye[:, near_lo], -eye[:, near_hi]], axis=1)
    mu_rows = np.zeros(len(c))
    if A.shape[1]:
        sol, res = nnls(A, g)
        mu_rows[candidates] = sol[: int(candidates.sum())]
    else:
        res = float(np.linalg.norm(g))
    norm = float(np.linalg.norm(g))
    return Multipliers(
        rows=mu_rows,
        active=active,
        at_lower=at_lo,
        at_upper=at_hi,
        residual=float(res / norm) if norm > 0 else 0.0,
        grad_F=g,
        jac_c=J,
    )


def starting_points(problem: DesignProblem, n: int, seed: int) -> np.ndarray:
    """``(n, variables)`` scaled starts: the configured one, then uniform in ``[0, 1]``
    (log-uniform in the variable where it is log-scaled)."""
    rng = np.random.default_rng(seed)
    u0 = problem.u_of(np.array([v.start for v in problem.study.variables]))
    return np.concatenate([u0[None], rng.uniform(size=(n - 1, u0.size))])
