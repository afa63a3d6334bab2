"""Reverse-mode gradients by forward sensitivities: `SensitivityAdjoint`.

For ``dy/dt = f(t, y, theta)`` with ``p`` parameters ``theta`` (the leaves of the
prepared model being differentiated), the sensitivities ``S = dy/dtheta`` (``p`` rows of
``n``) obey the linear variational equations

    dS_r/dt = J(t, y(t)) S_r + (df/dtheta)(t, y(t)) e_r,    S_r(0) = dy0/dtheta_r,

(``J = df/dy``, ``e_r`` the ``r``-th unit vector), and a loss of the saved states has
``dL/dtheta_r = sum_i c_i . S_r(t_i)``, ``c_i = dL/dy_i``. A gradient then costs ``p``
tangents carried along one forward solve, not a second solve backward: for the few
parameters of a calibration or a design (9 on the Table 2 loss) that is cheaper than
either reverse-mode adjoint, and it works with ``jax.grad``, ``jax.value_and_grad``,
``jax.vjp`` and ``jax.jacrev`` (a custom VJP whose forward pass carries the tangents).

**How the tangents are stepped ("staggered direct" method, as CVODES does).** Each step
first takes the state's step ``t0 -> t1`` with the forward solver, exactly as a plain
solve does (so the steps, hence the saved states, are the plain solve's: the step size
is controlled on ``y`` alone). Then ``S`` takes the same step by the solver's Rosenbrock
tableau (Rodas4P2's for a non-Rosenbrock solver) applied to the variational equations,
a linear ODE whose Jacobian in ``S`` is ``J`` itself, along the state's dense output
``y(t)``: each stage evaluates ``J S + (df/dtheta) e`` at ``(t0 + alpha_i h, y(t0 +
alpha_i h))`` (one linearisation of ``f``, pushed along the ``p`` rows), solves with the
forward step's own factorisation of ``W = I/(h gamma) - J(t0, y0)``, and the time
derivative of the right-hand side is the directional derivative along ``(1, f(t0, y0))``
(second derivatives of ``f`` in one direction per row). Differentiating the forward
step instead (forward-mode autodiff, `diffrax.ForwardMode`) also differentiates its
Jacobian, ``n x p`` second-order products per step; here the Jacobian of the
variational equations is exact without them. The sensitivities are those of the ODE's
solution, to the method's accuracy at the forward's steps: their error follows the
tolerance (``docs/gradients.md``, "Accuracy"), as the continuous adjoint's does, and,
like CVODES' default, they do not take part in the step-size control.

**Moving times.** A save time that moves with a parameter (the default save times end
at the plan's end) contributes ``c_i . f(t_i, y_i)``, and each of the plan's segment
changes ``tau_k`` (`PDTracking.jump_times`, where ``f`` jumps) gets a sensitivity row of
its own: zero before ``tau_k``, ``f(tau_k^-) - f(tau_k^+)`` just after it (moving
``tau_k`` by ``dtau`` keeps the old segment's ``f`` on an interval ``dtau``), then carried
as the others. With the jump times an input of the custom VJP, the chain rule through
``jump_times(model)`` reaches the plan's keys (``plan.speed``, ``plan.kickoff_depth``).

**Cost and memory.** Per step: ``p`` (plus one per jump) tangents through each stage's
linearisation and solve; the saved sensitivities hold ``len(ts) x rows x n`` numbers.
The cost grows with the number of parameters, not with the number of save times: on
the Table 2 loss it is cheaper than `diffrax.RecursiveCheckpointAdjoint` for nine
parameters (benchmarks/RESULTS.md, section 3b) and for the whole `Model` (26 leaves, 39
rows; docs/gradients.md), not under `vmap` over large batches (RESULTS.md, "Batched
gradients"). It is `SolverConfig`'s default adjoint.

**Failed runs.** A member whose forward solve failed (or whose inputs failed a check,
`mole_jax.INPUT_ERRORS`) gets a NaN gradient in every component.
"""

import functools

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from diffrax._root_finder import use_stepsize_tol
from jax.flatten_util import ravel_pytree

from ._adjoint import _any, _field_of, _forward, _primal_out
from ._rosenbrock import (
    AbstractLinearSolve,
    AbstractRosenbrock,
    DenseLU,
    Rodas4P2,
    RodasInterpolation,
    SecondOrderBlocks,
    _combine,
    _stages_loop,
    _stages_unrolled,
)


class SensitivityAdjoint(eqx.Module):
    """Reverse-mode gradients by forward sensitivities (staggered direct method).

    Pass as ``SolverConfig(adjoint=mole_jax.SensitivityAdjoint())`` (TOML:
    ``solver.adjoint = "sensitivity"``) and differentiate with ``jax.grad``,
    ``jax.value_and_grad``, ``jax.vjp`` or ``jax.jacrev`` (not ``jax.jacfwd``: use
    ``diffrax.ForwardMode`` for forward mode). The forward pass carries the
    sensitivities of the state to the differentiated parameters along the solve, with
    the forward's steps, and the gradient contracts them with the loss's cotangents
    (module `mole_jax._sensitivity`, docs/gradients.md). Its cost grows with the number
    of parameters differentiated, not with the number of save times.
    """


def _jacobian_solver(solver, n):
    """``(tableau, linear solve, step_parts)`` for the sensitivities' step: the forward
    solver's own for a Rosenbrock method (its factorisation is reused), else Rodas4P2's
    tableau with the model's block solve (or a dense LU for another state)."""
    if isinstance(solver, AbstractRosenbrock):
        return solver
    blocks = SecondOrderBlocks()
    try:
        blocks.columns(n)
    except ValueError:
        blocks = DenseLU(refine=0)
    return Rodas4P2(linear_solve=blocks)


class _Pair(diffrax.AbstractLocalInterpolation):
    """The dense output of ``(y, S)``: the forward solver's for ``y``, the tableau's for
    the sensitivities ``S`` (rows of ``n``)."""

    t0: diffrax._custom_types.RealScalarLike
    t1: diffrax._custom_types.RealScalarLike
    y: dict
    s: dict
    y_cls: object = eqx.field(static=True)
    s_cls: object = eqx.field(static=True)

    def evaluate(self, t0, t1=None, left=True):
        y = self.y_cls(t0=self.t0, t1=self.t1, **self.y).evaluate(t0, t1, left)
        s = jax.vmap(
            lambda info: self.s_cls(t0=self.t0, t1=self.t1, **info).evaluate(t0, t1, left)
        )(self.s)
        return y, s


class _Rows(AbstractLinearSolve):
    """A linear solve applied to each row of a ``(rows, n)`` right-hand side (the
    sensitivities' stages), with the forward step's factors; not refined."""

    linear_solve: AbstractLinearSolve

    def columns(self, n):
        return self.linear_solve.columns(n)

    def factor(self, jac, c):
        return self.linear_solve.factor(jac, c)

    def solve(self, factors, rhs):
        return jax.vmap(lambda r: self.linear_solve.solve(factors, r))(rhs)


class _SensitivitySolver(diffrax.AbstractAdaptiveSolver):
    """Steps ``(y, S)``: ``y`` by `solver`, then ``S`` by the variational equations
    along ``y``'s dense output (module docstring). Its state is the inner solver's and the
    end of the last accepted step (for the jump rows' kicks)."""

    solver: diffrax.AbstractSolver
    rosenbrock: AbstractRosenbrock
    f: object = eqx.field(static=True)
    theta: jax.Array
    tangents: jax.Array  # (rows, p): each row's tangent in theta
    jumps: jax.Array  # (K,)
    inside: jax.Array  # (K,)
    first_jump_row: int = eqx.field(static=True)

    term_structure = diffrax.ODETerm

    @property
    def interpolation_cls(self):
        s_cls = (
            RodasInterpolation
            if self.rosenbrock.tableau.dense is not None
            else diffrax.ThirdOrderHermitePolynomialInterpolation
        )
        return functools.partial(_Pair, y_cls=self.solver.interpolation_cls, s_cls=s_cls)

    def order(self, terms):
        return self.solver.order(self._y_terms())

    def error_order(self, terms):
        return self.solver.error_order(self._y_terms())

    def _y_terms(self):
        theta, f = self.theta, self.f
        return diffrax.ODETerm(lambda t, y, args: f(t, y, theta))

    def init(self, terms, t0, t1, y0, args):
        y, _ = y0
        inner = self.solver.init(self._y_terms(), t0, t1, y, args)
        return inner, jnp.asarray(-jnp.inf, y.dtype)

    def func(self, terms, t0, y0, args):
        y, s = y0
        return self.f(t0, y, self.theta), jnp.zeros_like(s)

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        inner_state, t_done = solver_state
        y0, s0 = y0
        f, theta, rb = self.f, self.theta, self.rosenbrock

        def f_y(t, y):
            return f(t, y, theta)

        if self.solver is rb:
            parts = rb.step_parts(f_y, t0, t1, y0)
            y1, y_error, y_dense = parts.y1, parts.y_error, parts.dense_info
            inner_state, result = None, diffrax.RESULTS.successful
        else:
            y1, y_error, y_dense, inner_state, result = self.solver.step(
                self._y_terms(), t0, t1, y0, args, inner_state, made_jump
            )
            # W = c I - J(t0, y0) for the sensitivities' Rodas4P2 tableau.
            parts = rb.linearise(f_y, t0, t1, y0)
        t0 = jnp.asarray(t0, y0.dtype)
        t_end = jnp.where(parts.empty, t0 + parts.h, t1)
        y_at = self.solver.interpolation_cls(t0=t0, t1=t_end, **y_dense).evaluate

        def rows_at(t, s):
            # J S_r + (df/dtheta) e_r at (t, y(t)) for every row: one linearisation.
            _, lin = jax.linearize(lambda y, th: f(t, y, th), y_at(t), theta)
            return jax.vmap(lin)(s, self.tangents)

        s0 = self._kick(s0, t0, y0, t_done, parts.f0)
        # The right-hand side's time derivative along the trajectory, (1, f(t0, y0)).
        g0, dgdt = jax.jvp(
            lambda t, y: jax.vmap(jax.linearize(lambda yy, th: f(t, yy, th), y, theta)[1])(
                s0, self.tangents
            ),
            (t0, y0),
            (jnp.ones_like(t0), parts.f0),
        )
        tab = rb.tableau
        stages = _stages_loop if rb.stage_loop else _stages_unrolled
        us = stages(
            tab, _Rows(rb.linear_solve), parts.factors, rows_at, None, g0, dgdt, t0, s0,
            parts.h, parts.c,
        )  # fmt: skip
        s1 = _combine(tab.m, us, s0)
        if tab.dense is None:
            s_dense = dict(y0=s0, y1=s1, k0=parts.h * g0, k1=parts.h * rows_at(t_end, s1))
        else:
            q = jnp.stack([_combine(coeffs, us) for coeffs in tab.dense], axis=1)
            s_dense = dict(y0=s0, y1=s1, q=q)
        s1 = jnp.where(parts.empty, s0, s1)
        t_done = jnp.where(parts.empty, t_done, t1)
        return (
            (y1, s1),
            (y_error, jnp.zeros_like(s1)),
            dict(y=y_dense, s=s_dense),
            (inner_state, t_done),
            result,
        )

    def _kick(self, s0, t0, y0, t_done, f_plus):
        """The jump rows at the first step after their jump: ``f(tau^-) - f(tau^+)``, with
        ``f(tau^+)`` the step's ``f(t0, y0)`` (t0 is the float above tau)."""
        if not self.jumps.shape[0]:
            return s0
        crossed = self.inside & (self.jumps > t_done) & (self.jumps <= t0)
        # At most one jump lies between two steps: its f(tau^-) is one more evaluation.
        k = jnp.argmax(crossed)
        tau = jnp.where(crossed[k], self.jumps[k], t0)
        delta = self.f(tau, y0, self.theta) - f_plus
        rows = jnp.zeros((self.jumps.shape[0], s0.shape[1]), s0.dtype)
        rows = rows.at[k].set(jnp.where(crossed[k], delta, 0.0))
        start = self.first_jump_row
        return s0.at[start : start + self.jumps.shape[0]].add(rows)


def _with_tolerances(solver, rtol, atol):
    """An implicit solver's root finder given the step controller's tolerances where it
    defers to them, as `diffrax.diffeqsolve` does for the solver it is given (here it
    sees the wrapper)."""
    if not isinstance(solver, diffrax.AbstractImplicitSolver):
        return solver
    finder = solver.root_finder
    values = {"rtol": rtol, "atol": atol, "norm": optx.rms_norm}
    deferred = [a for a in values if getattr(finder, a) is use_stepsize_tol]
    if not deferred:
        return solver
    return eqx.tree_at(
        lambda s: tuple(getattr(s.root_finder, a) for a in deferred),
        solver,
        tuple(values[a] for a in deferred),
    )


def _y_norm(error):
    return optx.rms_norm(error[0])


def _sensitivities(field, args, diff, nondiff, perturbed):
    """The forward solve with the sensitivities' rows (module docstring): ``(solution,
    row layout)``."""
    params, y0, ts, jumps = diff
    static, solver, max_steps = args
    rtol, atol, inside, invalid, t_last = nondiff
    theta_tree, constants = eqx.partition(params, perturbed[0])
    theta, unravel = ravel_pytree(theta_tree)
    theta = theta.astype(y0.dtype)
    f_all = _field_of(field, static, invalid, t_last)

    def f(t, y, th):
        return f_all(t, y, eqx.combine(unravel(th), constants))

    n, p, k = y0.shape[0], theta.shape[0], jumps.shape[0]
    with_y0, with_jumps = _any(perturbed)[1], _any(perturbed)[3]
    blocks = [np.eye(p)]
    s_init = [np.zeros((p, n))]
    if with_y0:
        blocks.append(np.zeros((n, p)))
        s_init.append(np.eye(n))
    first_jump_row = sum(b.shape[0] for b in blocks)
    if with_jumps:
        blocks.append(np.zeros((k, p)))
        s_init.append(np.zeros((k, n)))
    tangents = jnp.asarray(np.concatenate(blocks), y0.dtype)
    s0 = jnp.asarray(np.concatenate(s_init), y0.dtype)
    wrapped = _SensitivitySolver(
        solver=_with_tolerances(solver, rtol, atol),
        rosenbrock=_jacobian_solver(solver, n),
        f=f,
        theta=theta,
        tangents=tangents,
        jumps=jumps if with_jumps else jumps[:0],
        inside=inside if with_jumps else inside[:0],
        first_jump_row=first_jump_row,
    )
    # Steps controlled on y alone: the plain solve's steps.
    controller = diffrax.PIDController(rtol=rtol, atol=atol, norm=_y_norm)
    if k:
        controller = diffrax.ClipStepSizeController(
            controller, jump_ts=jnp.where(inside, jumps, 2 * ts[-1] + 1)
        )
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(lambda t, z, a: (f(t, z[0], theta), jnp.zeros_like(z[1]))),
        wrapped,
        t0=jnp.zeros((), ts.dtype),
        t1=ts[-1],
        dt0=None,
        y0=(y0, s0),
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=controller,
        max_steps=max_steps,
        throw=False,
    )
    return sol, (f, theta, unravel, p, with_y0, first_jump_row, with_jumps)


@eqx.filter_custom_vjp
def _core(diff, field, args, nondiff):
    return _primal_out(_forward(field, args, diff, nondiff, dense=False))


@_core.def_fwd
def _core_fwd(perturbed, diff, field, args, nondiff):
    sol, layout = _sensitivities(field, args, diff, nondiff, perturbed)
    ys, s_ts = sol.ys
    invalid = nondiff[3]
    ok = (sol.result == diffrax.RESULTS.successful) & jnp.all(jnp.isfinite(ys))
    ok = ok & jnp.all(jnp.isfinite(s_ts)) & (invalid == 0)
    stats = sol.stats
    out = (
        ys,
        (
            sol.result,
            stats["num_steps"],
            stats["num_accepted_steps"],
            stats["num_rejected_steps"],
        ),
    )
    return out, (ys, s_ts, ok)


@_core.def_bwd
def _core_bwd(residuals, grad_obj, perturbed, diff, field, args, nondiff):
    ys, s_ts, ok = residuals
    ct_ys = grad_obj[0]
    params, y0, ts, jumps = diff
    if ct_ys is None:
        ct_ys = jnp.zeros_like(ys)
    static, solver, max_steps = args
    rtol, atol, inside, invalid, t_last = nondiff
    theta_tree, constants = eqx.partition(params, perturbed[0])
    theta, unravel = ravel_pytree(theta_tree)
    f_all = _field_of(field, static, invalid, t_last)
    n, p, k = y0.shape[0], theta.shape[0], jumps.shape[0]
    g_rows = jnp.einsum("tn,trn->r", ct_ys, s_ts)
    g_theta = unravel(jnp.where(ok, g_rows[:p], jnp.nan).astype(theta.dtype))
    start = p
    g_y0 = None
    if _any(perturbed)[1]:
        g_y0 = jnp.where(ok, g_rows[start : start + n], jnp.nan)
        start += n
    g_jumps = None
    if _any(perturbed)[3]:
        g_jumps = jnp.where(ok & inside, g_rows[start : start + k], jnp.where(ok, 0.0, jnp.nan))
    g_ts = None
    if _any(perturbed)[2]:
        fs = jax.vmap(lambda t, y: f_all(t, y, params))(ts, ys)
        g_ts = jnp.where(ok, jnp.sum(ct_ys * fs, axis=1), jnp.nan)
    # The parameters' cotangent is a tree (None where a leaf is not perturbed), even when
    # none is: equinox expects the structure of the inexact arrays of the input.
    rest = (g_y0, g_ts, g_jumps)
    flags = _any(perturbed)[1:]
    return (g_theta, *(g if q else None for g, q in zip(rest, flags, strict=True)))


def sensitivity_solve(
    field, prepared, y0, ts, jumps, inside, invalid, t_last, rtol, atol, solver, max_steps
):
    """The forward solve of `mole_jax.solve` with `SensitivityAdjoint` gradients
    (arguments as `mole_jax._adjoint.interpolated_solve`'s)."""
    params, static = eqx.partition(prepared, eqx.is_inexact_array)
    if jumps is None:
        jumps = jnp.zeros((0,), ts.dtype)
        inside = jnp.zeros((0,), bool)
    return _core(
        (params, y0, ts, jumps),
        field,
        (static, solver, max_steps),
        jax.lax.stop_gradient((rtol, atol, inside, invalid, t_last)),
    )
