"""Integrating a `Model` with diffrax: one jitted call per run."""

import dataclasses

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._adjoint import InterpolatedAdjoint, interpolated_solve
from ._control import PDTracking
from ._custom_types import Array, Times
from ._dynamics import Model
from ._rosenbrock import AbstractRosenbrock, Rodas4P2
from ._sensitivity import SensitivityAdjoint, sensitivity_solve

#: Default step budget. Table 2 (5,000 s) takes about a thousand steps with the default
#: solver; the budget leaves room for stiffer soils and tighter tolerances without
#: paying for a huge one (memory for reverse-mode checkpoints grows with it).
DEFAULT_MAX_STEPS = 16_384


#: A driver's jump within this many ulps (relative to the run's end ``t1``) of ``t1`` is
#: taken as the end of the run (`_solve`): the host and the trace compute a plan's end
#: from the same numbers in different orders, a few ulps apart at most.
_END_ULPS = 64


class SimulationError(RuntimeError):
    """A run that the solver could not finish (step budget, non-finite state, ...)."""


class Solution(eqx.Module):
    """The raw result of a run: saved times and states, and solver statistics.

    ``ys[i]`` is the state at ``ts[i]`` (components named by ``mole_jax.STATE_NAMES``).
    ``result`` is the outcome code (0: success; `result_message` reads it): diffrax's
    outcomes, or a check of the run's inputs that failed (`INPUT_ERRORS`; such a run is
    not integrated). ``finite`` is whether every saved state is finite. Use
    `mole_jax.outputs` for the derived quantities of docs/model.md section 7.
    """

    ts: Times
    ys: Array
    result: Array
    finite: Array
    num_steps: Array
    num_accepted_steps: Array
    num_rejected_steps: Array

    @property
    def ok(self) -> Array:
        """True where the run finished with a finite state."""
        return (self.result == 0) & self.finite

    def message(self) -> str:
        """A human-readable status: ``"ok"`` or why the run failed."""
        result = int(self.result)
        if result != 0:
            return result_message(result)
        if not bool(self.finite):
            return "non-finite state (NaN or inf)"
        return "ok"


# diffrax's outcomes by their public names (diffrax.RESULTS.<name>; those it takes from
# lineax and optimistix included). A name a later diffrax drops is skipped; an outcome
# not listed still reads as a failure ("solver failure"), never as success.
_RESULT_NAMES = (
    "successful", "max_steps_reached", "max_steps_rejected", "dt_min_reached",
    "event_occurred", "singular", "breakdown", "stagnation", "conlim", "nonfinite_input",
    "nonlinear_max_steps_reached", "nonlinear_divergence", "nonfinite", "internal_error",
)  # fmt: skip


def _result_items() -> tuple:
    return tuple(getattr(diffrax.RESULTS, n) for n in _RESULT_NAMES if hasattr(diffrax.RESULTS, n))


#: diffrax's outcomes, in the order of `Solution.result` codes (0: success; one past the
#: last: an outcome not in this list).
RESULT_ITEMS = _result_items()

#: mole_jax's checks of a run's inputs that may arrive traced (``jit``, ``vmap``, ``grad``;
#: concrete values are checked when the model is built), by the `Solution.result` code
#: that reports each: ``INPUT_ERROR_BASE + i``. They are status codes rather than
#: ``eqx.error_if`` so that the compiled solve has no host callback and can be kept in
#: the persistent compilation cache (`mole_jax._cache`).
INPUT_ERRORS = (
    "robot: mass, length and inertia must be > 0",
    "plan: non-finite curvature (plan.radius must be > 0)",
)
INPUT_ERROR_BASE = len(RESULT_ITEMS) + 1


def result_code(result) -> Array:
    """The integer code of a diffrax ``RESULTS`` item (its index in `RESULT_ITEMS`),
    through the public comparison only: traceable, so it works under ``vmap``."""
    code = jnp.where(result == RESULT_ITEMS[0], 0, len(RESULT_ITEMS))
    for i, item in enumerate(RESULT_ITEMS[1:], start=1):
        code = jnp.where(result == item, i, code)
    return code


def result_message(code: int) -> str:
    """The message of a `Solution.result` code (0: ``"ok"``): diffrax's, or the failed
    input check's (`INPUT_ERRORS`)."""
    if code == 0:
        return "ok"
    if 0 < code < len(RESULT_ITEMS):
        return diffrax.RESULTS[RESULT_ITEMS[code]]
    if is_input_error(code):
        return INPUT_ERRORS[code - INPUT_ERROR_BASE]
    return f"solver failure (code {code})"


def is_input_error(code: int) -> bool:
    """Whether a `Solution.result` code is a failed input check (not a solver outcome)."""
    return 0 <= code - INPUT_ERROR_BASE < len(INPUT_ERRORS)


#: Adjoints selectable by ``solver.adjoint`` (docs/gradients.md, "Which adjoint"): reverse
#: mode through the steps, forward mode (``jax.jacfwd``), the continuous adjoint, and
#: forward sensitivities behind ``jax.grad`` (the default).
ADJOINTS = {
    "checkpoint": diffrax.RecursiveCheckpointAdjoint,
    "forward": diffrax.ForwardMode,
    "interpolated": InterpolatedAdjoint,
    "sensitivity": SensitivityAdjoint,
}


@dataclasses.dataclass(frozen=True)
class SolverConfig:
    """Numerical settings of a run. Static except for the tolerances.

    ``rtol``/``atol`` are passed as data (a new tolerance does not recompile); the
    solver, step budget and adjoint are structure. ``adjoint`` is a diffrax adjoint,
    `mole_jax.InterpolatedAdjoint` or `mole_jax.SensitivityAdjoint` (the default: the
    cheapest ``jax.grad`` measured, with an error that follows the tolerance;
    docs/gradients.md, "Which adjoint").

    The default solver is `Rodas4P2`, a stiffly accurate, L-stable Rosenbrock method of
    order 4 with the model's block-structured linear solve (`SecondOrderBlocks`): the
    Table 2 PD system has an eigenvalue near -6e4 1/s against runs of thousands of seconds
    (docs/model.md section 5), so explicit solvers would need ~1e8 steps, and it is nearly
    linear, so one exact Jacobian per step and no Newton iterations do better than an
    ESDIRK (benchmarks/RESULTS.md: 214 against 312 steps for `diffrax.Kvaerno3` at the
    default tolerances, and 3-4 times cheaper steps). `Rodas4P`, `Ros3`, diffrax's
    ``Kvaerno3/4/5`` and ``ImplicitEuler`` work too; explicit solvers (``Tsit5``,
    ``Dopri5``) are accepted for non-stiff open-loop runs.
    """

    solver: diffrax.AbstractSolver = dataclasses.field(default_factory=Rodas4P2)
    rtol: float = 1e-6
    atol: float = 1e-9
    max_steps: int = DEFAULT_MAX_STEPS
    adjoint: diffrax.AbstractAdjoint | InterpolatedAdjoint | SensitivityAdjoint = dataclasses.field(
        default_factory=SensitivityAdjoint
    )

    def __post_init__(self):
        if isinstance(self.adjoint, diffrax.BacksolveAdjoint):
            raise ValueError(
                "SolverConfig: diffrax.BacksolveAdjoint is not supported: it rebuilds the "
                "state by integrating backward, which is unstable on the stiff PD system "
                "(an eigenvalue near -6e4 1/s); use diffrax.RecursiveCheckpointAdjoint "
                "(reverse mode, the default), diffrax.ForwardMode (jax.jacfwd, cheaper for "
                "a few parameters), mole_jax.SensitivityAdjoint (jax.grad by forward "
                "sensitivities, for a few parameters) or mole_jax.InterpolatedAdjoint (the "
                "continuous adjoint, solved backward on the forward solve's dense output)"
            )


def with_stage_loop(config: SolverConfig) -> SolverConfig:
    """``config`` with a Rosenbrock solver's stages in a loop (`AbstractRosenbrock`'s
    ``stage_loop``): the smaller programs that calibration and design compile, whose
    Jacobians and gradients cost more to compile than to evaluate. Other solvers are
    returned as they are."""
    if isinstance(config.solver, AbstractRosenbrock) and not config.solver.stage_loop:
        looped = dataclasses.replace(config.solver, stage_loop=True)
        return dataclasses.replace(config, solver=looped)
    return config


def _solve(
    model: Model,
    ts: Times,
    rtol: Array,
    atol: Array,
    solver: diffrax.AbstractSolver,
    adjoint: diffrax.AbstractAdjoint,
    max_steps: int,
) -> Solution:
    """Traceable core: integrate from t = 0 and save at ``ts``."""
    prepared = model.prepare()
    invalid = _input_error(model)
    jumps, inside, t_last = _jumps_and_end(model, ts)
    y0 = model.initial_state()
    if isinstance(adjoint, InterpolatedAdjoint | SensitivityAdjoint):
        by = interpolated_solve if isinstance(adjoint, InterpolatedAdjoint) else sensitivity_solve
        ys, (result, *steps) = by(
            _field, prepared, y0, ts, jumps, inside, invalid, t_last, rtol, atol, solver, max_steps
        )
    else:

        def vector_field(t, z, args):
            del args
            return _field(t, z, prepared, invalid, t_last)

        controller = diffrax.PIDController(rtol=rtol, atol=atol)
        if jumps is not None:
            controller = diffrax.ClipStepSizeController(controller, jump_ts=jumps)
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(vector_field),
            solver,
            t0=jnp.zeros((), ts.dtype),
            t1=ts[-1],
            dt0=None,
            y0=y0,
            saveat=diffrax.SaveAt(ts=ts),
            stepsize_controller=controller,
            adjoint=adjoint,
            max_steps=max_steps,
            throw=False,
        )
        ys, result = sol.ys, sol.result
        steps = [sol.stats[k] for k in ("num_steps", "num_accepted_steps", "num_rejected_steps")]
    return Solution(
        ts=ts,
        ys=ys,
        result=jnp.where(invalid == 0, result_code(result), invalid),
        finite=jnp.all(jnp.isfinite(ys)),
        num_steps=steps[0],
        num_accepted_steps=steps[1],
        num_rejected_steps=steps[2],
    )


def _jumps_and_end(model: Model, ts: Times):
    """``(jumps, inside, t_last)``: the plan's jump times as the step controller takes
    them (those that are no jumps moved past the run's end), which of them are inside the
    run, and where the run ends for the dynamics; ``(None, None, t1)`` without jumps."""
    t1 = ts[-1]
    jumps = model.driver.jump_times()
    if jumps is None:
        return None, None, t1
    # A jump within rounding of t1 is the run's end, not a jump: a run that lasts as long
    # as its plan (t1 computed on the host, the plan's end in the trace) often ends an ulp
    # or two past the plan's end. The last segment is (start, end] (`Plan.state`,
    # closed="right"), so the final stages must see it, not the plan at rest: evaluated an
    # ulp past the end, a last step ending on t1 sees the rate jump, is rejected, and the
    # solver creeps up to t1 in ever shorter steps (twice as many steps at rtol 1e-4 for a
    # Table 2 member), or, where the step is accepted, it carries an O(h) error in the
    # final state.
    at_end = jnp.abs(jumps - t1) <= _END_ULPS * jnp.finfo(ts.dtype).eps * jnp.abs(t1)
    # Where the run ends is a discrete choice, as the step controller's jumps are: no
    # derivative flows through it.
    t_last = jax.lax.stop_gradient(jnp.min(jnp.where(at_end, jnp.minimum(jumps, t1), t1)))
    # The solver steps to the float below each jump J and restarts from the float above
    # it; the dynamics take the plan as (start, end] segments (`Plan.state`,
    # closed="right"), so every stage of the step before J, even one that rounds onto J,
    # sees the old segment and the step after it the new one. (Without this, a step that
    # sees the jump is rejected and the solver creeps up to it in many shrinking steps.) A
    # jump at or before t0, or at or after t1, is no jump here.
    inside = (jumps > 0) & (jumps < t1) & ~at_end
    return jnp.where(inside, jumps, 2 * t1 + 1), inside, t_last


def _field(t, z, prepared: Model, invalid: Array, t_last: Array):
    """The vector field that `_solve` integrates: ``prepared``'s, with stage times clamped
    to the run's end ``t_last`` and zero for a run whose inputs failed a check."""
    # A stage time t0 + c h with c = 1 can round one ulp past t1: its value is clamped,
    # but its derivative is t's own. (jnp.minimum would pass half of it at a tie
    # t == t_last, and none past it: the last step's dependence on the run's end, hence
    # every gradient through save times that move with a parameter, would be wrong.)
    dz = prepared.vector_field(t - jax.lax.stop_gradient(jnp.maximum(t - t_last, 0)), z)
    # A run with invalid input is not integrated: with dz = 0 it takes a few steps,
    # not its (maybe NaN or unbounded) dynamics' step budget; its code says why.
    return jnp.where(invalid == 0, dz, jnp.zeros_like(dz))


def _input_error(model: Model) -> Array:
    """The `Solution.result` code of the first failed `INPUT_ERRORS` check, 0 if none:
    traced checks of values that may arrive as tracers (vmap, grad)."""
    robot = model.robot
    checks = [(robot.mass <= 0) | (robot.length <= 0) | (robot.inertia <= 0)]
    if isinstance(model.driver, PDTracking):
        # `Plan.dogleg` makes a traced radius <= 0 a NaN curvature.
        checks.append(~jnp.all(jnp.isfinite(model.driver.plan.curvatures)))
    else:
        checks.append(jnp.asarray(False))
    code = jnp.zeros((), int)
    for i, bad in reversed(list(enumerate(checks))):
        code = jnp.where(bad, INPUT_ERROR_BASE + i, code)
    return code


# jax.jit rather than eqx.filter_jit: a Model's leaves are all arrays and its structure is
# static, and filtering the arguments at every call is a sizeable share of a short run.
_solve_jit = jax.jit(_solve, static_argnames=("solver", "adjoint", "max_steps"))


def solve(model: Model, ts: Times, config: SolverConfig = SolverConfig()) -> Solution:
    """Traceable form of `simulate` for callers that ``jit``/``vmap``/``grad`` themselves
    (sweeps, calibration). Solver failures (step budget, non-finite state) do not raise:
    check ``solution.ok`` (invalid traced inputs included: `INPUT_ERRORS`). The library
    checks inside diffrax and lineax (saved times in range, non-finite linear solves)
    give NaN, hence ``finite`` false, under ``EQX_ON_ERROR=nan``, which `mole_jax.setup`
    (and the command line) sets unless the user chose otherwise; under equinox's default,
    ``EQX_ON_ERROR=raise``, they raise equinox's ``EquinoxRuntimeError`` instead, so
    callers probing arbitrary parameter values (line searches) should catch it, as
    `mole_jax.calibrate` does."""
    dtype = ts.dtype
    return _solve(
        model,
        ts,
        jnp.asarray(config.rtol, dtype),
        jnp.asarray(config.atol, dtype),
        config.solver,
        config.adjoint,
        config.max_steps,
    )


def simulate(
    model: Model,
    ts: Times,
    config: SolverConfig = SolverConfig(),
    *,
    name: str = "run",
    throw: bool = True,
) -> Solution:
    """Integrate ``model`` from rest at ``t = 0`` and save the state at ``ts`` (s).

    One jitted call: a second call with new parameter values (same structure, same
    number of save times) reuses the compiled computation.

    **Arguments:**

    - `model`: the `Model`.
    - `ts`: increasing save times, s, ``ts[-1]`` is the end of the run.
    - `config`: the `SolverConfig`.
    - `name`: names the run in error messages.
    - `throw`: raise `SimulationError` if the solver fails (default); otherwise return
      the `Solution` and let the caller inspect ``solution.ok``.
    """
    dtype = model.robot.mass.dtype
    # Checked on the host (NumPy): device round trips here would cost as much as a
    # loosely-toleranced run itself.
    ts_host = np.asarray(ts, dtype=dtype)
    if ts_host.ndim != 1 or ts_host.shape[0] < 1:
        raise ValueError("ts must be a non-empty 1-D array of save times")
    if not (np.all(np.diff(ts_host) > 0) and ts_host[0] >= 0):
        raise ValueError("ts must be increasing and >= 0")
    sol = _solve_jit(
        model,
        ts_host,
        np.asarray(config.rtol, dtype),
        np.asarray(config.atol, dtype),
        solver=config.solver,
        adjoint=config.adjoint,
        max_steps=config.max_steps,
    )
    # One device-to-host transfer for both flags (each transfer has a fixed cost).
    result, finite = jax.device_get((sol.result, sol.finite))
    if throw and is_input_error(int(result)):
        raise SimulationError(f"{name}: {result_message(int(result))}")
    if throw and not (int(result) == 0 and bool(finite)):
        raise SimulationError(
            f"{name}: solver failed after {int(sol.num_steps)} steps{_reached(sol, ts_host)}: "
            f"{sol.message()} "
            f"(max_steps = {config.max_steps}, rtol = {config.rtol}, atol = {config.atol})"
        )
    return sol


def _reached(sol: Solution, ts: np.ndarray) -> str:
    """How far a failed solve got, by its saved states at the requested times ``ts`` (s):
    the solve stopped (or its state blew up) between the last finite one and the next."""
    ts, ys = np.asarray(ts, dtype=float), np.asarray(sol.ys, dtype=float)
    finite = np.flatnonzero(np.all(np.isfinite(ys), axis=-1))
    if finite.size == 0:
        return " (no finite saved state)"
    last = int(finite[-1])
    if last + 1 >= ts.size:
        return ""
    return f" (t = {ts[last]:.4g} s reached, {ts[last + 1]:.4g} s not, of {ts[-1]:.4g} s)"


def save_times(duration: float, interval: float) -> np.ndarray:
    """Evenly spaced save times from 0 to ``duration`` inclusive, about ``interval`` apart."""
    n = max(int(np.ceil(duration / interval - 1e-9)), 1) + 1
    return np.linspace(0.0, duration, n)
