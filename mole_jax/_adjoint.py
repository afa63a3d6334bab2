"""A continuous adjoint for `mole_jax.solve`: the interpolating adjoint.

Reverse-mode gradients through `diffrax.RecursiveCheckpointAdjoint` differentiate every
Rosenbrock step, its Jacobian included (second derivatives of the vector field), and
their error is not the tolerance's (docs/gradients.md). `InterpolatedAdjoint` instead
solves the adjoint equations of the ODE ("optimise, then discretise", as
SciMLSensitivity's ``InterpolatingAdjoint``), backward in time on the forward solve's
dense output, with a stiff solver and the forward's tolerances.

For ``dy/dt = f(t, y, theta)``, ``y(0) = y0(theta)``, saved states ``y_i = y(t_i)``,
``t_0 < ... < t_N`` (``t_N`` the run's end) and output cotangents ``c_i = dL/dy_i``:

    dlambda/dt = -J(t, y(t))^T lambda,        J = df/dy,
    dmu/dt     = -(df/dtheta)(t, y(t))^T lambda,
    lambda(t_N) = c_N,  mu(t_N) = 0,  lambda(t_i^-) = lambda(t_i^+) + c_i,

integrated from ``t_N`` down to 0, and then

    dL/dtheta = mu(0) (+ the chain through y0(theta): lambda(0)^T dy0/dtheta),
    dL/dy0    = lambda(0),
    dL/dt_i   = c_i . f(t_i, y_i)                      (moving save times),
    dL/dtau_k = lambda(tau_k)^T (f(tau_k^-) - f(tau_k^+))   (moving jumps of f).

The last line is the plan's segment changes ``tau_k`` (`PDTracking.jump_times`), where
``f`` jumps: moving ``tau_k`` by ``dtau`` swaps ``f^+`` for ``f^-`` on an interval of
length ``dtau``, so the state after it moves by ``(f^- - f^+) dtau``. With the jump
times an explicit input of the custom VJP, the chain rule through ``jump_times(model)``
reaches the plan's keys (``plan.speed``, ``plan.kickoff_depth``, ...). The dynamics take
the plan's segments as ``(start, end]`` (``closed="right"``), so ``f(tau^-)`` is ``f``
at ``tau`` and ``f(tau^+)`` at the float above it; at ``t_N`` the same convention gives
the left limit.

Only first derivatives of ``f`` are taken: a vector-Jacobian product per stage, and per
step ``J`` and ``B = (df/dtheta)^T`` as matrices (from the ``n`` products with the unit
vectors). ``theta`` is the leaves of the prepared model that are being differentiated
(the custom VJP's ``perturbed`` flags), not all of them: fewer cotangents per product.

**The backward solve.** In the reversed time ``s`` of a step (``t = t_top - s``) the
system is ``dlambda/ds = J^T lambda`` (stable: the stiff eigenvalues of ``J``, near
-6e4 1/s on Table 2, stay stiff and stable) and ``dmu/ds = (df/dtheta)^T lambda``, a
quadrature. It is integrated by the forward solver's Rosenbrock tableau (`Rodas4P2`'s
for a non-Rosenbrock solver) with the exact Jacobian of the augmented system,
``[[J^T, 0], [B, 0]]``, ``B = (df/dtheta)^T``: each stage solves ``W u_l = r_l`` with
``W = I/(h gamma) - J^T`` (11x11, explicit inverse, from `SecondOrderBlocks` when the
forward solver uses it) and sets ``u_m = h gamma (r_m + B u_l)``. The time derivative of
the right-hand side (``dJ/dt`` along the trajectory, a second derivative) is a forward
difference into the step, of relative size `_FD_REL`. The error estimate covers both
``lambda`` and ``mu`` (the larger of their RMS norms), with the forward's ``rtol`` and
``atol`` on cotangents scaled so that their largest component is 1: the gradient's error
follows the tolerance. Steps stop on every save time (where ``c_i`` is added) and on
every jump (clipped, as the forward's steps are), in one ``lax.while_loop``, so a
vmapped batch whose members end at different times runs as one loop; its budget is
`_BACKWARD_BUDGET` times the forward's ``max_steps``.

**Cost.** Each ``c_i`` kicks ``lambda`` off the adjoint's slow manifold and excites the
Jacobian's fast and intermediate modes (on Table 2: -6e4, -100, -55 +- 70i, -10, -1
1/s), so the backward solve resolves a fresh initial layer after every save time (about
22 steps per interval on the Table 2 loss, against the forward solve's 0.4): a loss on
many save times costs far more steps backward than forward (benchmarks/RESULTS.md,
section 3b). After each kick the step restarts from the one the previous kick settled on.

**Memory.** The forward solve keeps its dense output: ``max_steps`` steps of 4 states
each, ~6 MB per member at the default 16,384 (lower ``max_steps`` for large batches).

**Failed runs.** A member whose forward solve failed (or whose inputs failed a check,
`mole_jax.INPUT_ERRORS`), or whose backward solve ran out of steps, gets a NaN gradient
in every component.
"""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from ._rosenbrock import AbstractRosenbrock, DenseLU, SecondOrderBlocks, _matvec
from ._tableaus import _RODAS4P2, RosenbrockTableau

#: Relative size (to the step) of the forward difference that stands in for the
#: right-hand side's time derivative in each Rosenbrock step: small enough that its
#: truncation error is far below the method's, large enough that rounding in ``f`` stays
#: below the tolerances tested (1e-6 .. 1e-8).
_FD_REL = 1e-7


#: The backward solve's step budget, in units of the forward's ``max_steps``: every save
#: time restarts the adjoint with a kick that excites its fast modes again (its own
#: initial layer, which the forward solve never sees), so it takes more steps than the
#: forward one; the loop holds no per-step memory, so the budget costs nothing unused.
_BACKWARD_BUDGET = 8


class InterpolatedAdjoint(eqx.Module):
    """Reverse-mode gradients by the continuous (interpolating) adjoint method.

    Pass as ``SolverConfig(adjoint=mole_jax.InterpolatedAdjoint())`` (TOML:
    ``solver.adjoint = "interpolated"``) and differentiate with ``jax.grad``,
    ``jax.value_and_grad``, ``jax.vjp`` or ``jax.jacrev`` (not ``jax.jacfwd``: use
    ``diffrax.ForwardMode`` for forward mode). The forward solve is the ordinary one,
    keeping its dense output; the gradient solves the adjoint equations backward on it
    with the same tolerances, so its error follows ``rtol`` (module `mole_jax._adjoint`,
    docs/gradients.md). Unlike ``diffrax.BacksolveAdjoint`` it never integrates the state
    backward (unstable on the stiff PD system).
    """


def _field_of(field, static, invalid, t_last):
    """``f(t, y, params)``, ``params`` the prepared model's float arrays (a pytree)."""

    def f(t, y, params):
        return field(t, y, eqx.combine(params, static), invalid, t_last)

    return f


def _flat_cotangent(cts):
    ct_y, ct_params = cts
    return ct_y, ravel_pytree(ct_params)[0].astype(ct_y.dtype)


def _controller(rtol, atol, jumps, inside, t1):
    controller = diffrax.PIDController(rtol=rtol, atol=atol)
    if jumps.shape[0] == 0:
        return controller
    return diffrax.ClipStepSizeController(controller, jump_ts=jnp.where(inside, jumps, 2 * t1 + 1))


def _forward(field, args, diff, nondiff, dense):
    params, y0, ts, jumps = diff
    static, solver, max_steps = args
    rtol, atol, inside, invalid, t_last = nondiff
    f = _field_of(field, static, invalid, t_last)
    return diffrax.diffeqsolve(
        diffrax.ODETerm(lambda t, y, a: f(t, y, params)),
        solver,
        t0=jnp.zeros((), ts.dtype),
        t1=ts[-1],
        dt0=None,
        y0=y0,
        saveat=diffrax.SaveAt(ts=ts, dense=dense),
        stepsize_controller=_controller(rtol, atol, jumps, inside, ts[-1]),
        max_steps=max_steps,
        throw=False,
    )


def _primal_out(sol):
    stats = sol.stats
    return sol.ys, (
        sol.result,
        stats["num_steps"],
        stats["num_accepted_steps"],
        stats["num_rejected_steps"],
    )


@eqx.filter_custom_vjp
def _core(diff, field, args, nondiff):
    return _primal_out(_forward(field, args, diff, nondiff, dense=False))


@_core.def_fwd
def _core_fwd(perturbed, diff, field, args, nondiff):
    del perturbed
    sol = _forward(field, args, diff, nondiff, dense=True)
    invalid = nondiff[3]
    ok = (sol.result == diffrax.RESULTS.successful) & jnp.all(jnp.isfinite(sol.ys))
    ok = ok & (invalid == 0)
    return _primal_out(sol), (sol.interpolation, sol.ys, ok)


@_core.def_bwd
def _core_bwd(residuals, grad_obj, perturbed, diff, field, args, nondiff):
    interp, ys, ok = residuals
    ct_ys = grad_obj[0]
    params, y0, ts, jumps = diff
    if ct_ys is None:
        ct_ys = jnp.zeros_like(ys)
    static, solver, max_steps = args
    rtol, atol, inside, invalid, t_last = nondiff
    # Only the leaves being differentiated are the adjoint's parameters: the others are
    # constants of f (fewer cotangents per product, and a smaller mu).
    theta, constants = eqx.partition(params, perturbed[0])
    f_all = _field_of(field, static, invalid, t_last)

    def f(t, y, theta):
        return f_all(t, y, eqx.combine(theta, constants))

    grads = _backward(
        f, solver, max_steps, interp, theta, ts, ys, ct_ys, jumps, inside, ok, rtol, atol
    )
    g_theta, g_y0, g_ts, g_jumps = (jnp.where(ok, g, jnp.nan) for g in grads)
    g_theta = ravel_pytree(theta)[1](g_theta)
    # The parameters' cotangent is a tree (None where a leaf is not perturbed), even when
    # none is: equinox expects the structure of the inexact arrays of the input.
    rest = (g_y0, g_ts, g_jumps)
    flags = _any(perturbed)[1:]
    return (g_theta, *(g if p else None for g, p in zip(rest, flags, strict=True)))


def _any(perturbed):
    return tuple(any(jax.tree_util.tree_leaves(p)) for p in perturbed)


def _tableau(solver) -> RosenbrockTableau:
    return solver.tableau if isinstance(solver, AbstractRosenbrock) else _RODAS4P2


def _inverse_factory(solver, n):
    """``(J, c) -> (c I - J^T)^-1``: for the mole_jax state by `SecondOrderBlocks` (its
    3x3 elimination, elementwise ops that vectorise across a batch) applied to the
    identity's columns and transposed, else by a dense LU."""
    blocks = solver.linear_solve if isinstance(solver, AbstractRosenbrock) else None
    if isinstance(blocks, SecondOrderBlocks):
        try:
            blocks.columns(n)
        except ValueError:
            blocks = None
    else:
        blocks = None

    def inverse(jac, c):
        eye = jnp.eye(n, dtype=jac.dtype)
        if blocks is not None:
            factors = blocks.factor(jac, c)
            return jax.vmap(lambda r: blocks.solve(factors, r))(eye)
        return DenseLU(refine=0, inverse=True).factor(jac.T, c)

    return inverse


def _backward(f, solver, max_steps, interp, theta, ts, ys, ct_ys, jumps, inside, ok, rtol, atol):
    """``(dL/dtheta, dL/dy0, dL/dts, dL/djumps)`` by the adjoint equations (module
    docstring), ``theta`` the parameters of ``f`` (a pytree of float arrays)."""
    tab = _tableau(solver)
    inverse = _inverse_factory(solver, ys.shape[1])
    y_at = interp.evaluate

    # Scaled cotangents: the error control's atol is then relative to the largest one.
    mag = jnp.max(jnp.abs(ct_ys))
    scale = jnp.where(jnp.isfinite(mag) & (mag > 0), mag, 1.0)
    ct = ct_ys / scale

    def step(t_top, h, lo, lam0, mu0):
        return _step(f, theta, y_at, inverse, tab, rtol, atol, t_top, h, lo, lam0, mu0)

    breaks = _breakpoints(ts, jumps, inside)
    t_end, n_theta, n_jump = ts[-1], ravel_pytree(theta)[0].size, jumps.shape[0]
    lam, mu, lam_jumps, finished = _adjoint_loop(
        step, breaks, ct, ok, t_end, n_theta, n_jump, -1.0 / tab.error_order, max_steps
    )
    g_theta = jnp.where(finished, mu * scale, jnp.nan)
    g_y0 = jnp.where(finished, lam * scale, jnp.nan)

    g_ts, g_jumps = _time_terms(f, theta, y_at, ts, ys, ct_ys, jumps, inside, lam_jumps)
    g_jumps = jnp.where(finished, g_jumps * scale, jnp.nan)
    return g_theta, g_y0, g_ts, g_jumps


def _adjoint_loop(step, breaks, ct, ok, t_end, n_theta, n_jump, exponent, max_steps):
    """The adjoint equations integrated from ``t_end`` down to 0 by ``step`` (`_step`),
    adding each save time's scaled cotangent ``ct`` at its breakpoint (``breaks``,
    `_breakpoints`) and recording lambda at each jump. Returns ``(lambda, mu, lambda at
    the jumps, finished)``; a run that is not ``ok`` finishes at once."""
    marks, save_of, jump_of = breaks
    n_marks = marks.shape[0]
    n, dtype = ct.shape[1], ct.dtype
    # A first step of 1e-5 of the run: the cotangent at t_N excites the stiff modes.
    h0 = 1e-5 * jnp.maximum(jnp.abs(t_end), 1.0)

    def done_at(k):
        return (k >= n_marks) | (marks[jnp.minimum(k, n_marks - 1)] < 0)

    def cond(state):
        t, lam, mu, h, h_first, fresh, k, it, lam_jumps = state
        return ~done_at(k) & (it < _BACKWARD_BUDGET * max_steps)

    def body(state):
        t, lam, mu, h, h_first, fresh, k, it, lam_jumps = state
        # A breakpoint reached: add its cotangent, or record lambda at a jump.
        kk = jnp.minimum(k, n_marks - 1)
        at = t <= marks[kk]
        save, jump = save_of[kk], jump_of[kk]
        if n_jump:
            lam_jumps = lam_jumps.at[jnp.maximum(jump, 0)].set(
                jnp.where(at & (jump >= 0), lam, lam_jumps[jnp.maximum(jump, 0)])
            )
        kick = at & (save >= 0)
        lam = lam + jnp.where(kick, ct[jnp.maximum(save, 0)], 0.0)
        # The cotangent excites the adjoint's fast modes again: restart from the step
        # that the last restart settled on, not from the long step before it (which
        # would be rejected down to it, several times per save time).
        h = jnp.where(kick & (h_first > 0), h_first, h)
        fresh = fresh | kick
        k = k + at.astype(k.dtype)
        # Then a step toward the next one (none if it is here too, or if all are done).
        kk = jnp.minimum(k, n_marks - 1)
        target = marks[kk]
        dist = t - target
        go = ~done_at(k) & (dist > 0)
        reach = h >= dist
        h_try = jnp.where(go, jnp.where(reach, dist, h), 1.0)
        lo = jnp.nextafter(target, jnp.asarray(jnp.inf, dtype))
        lam1, mu1, err = step(t, h_try, lo, lam, mu)
        accept = go & jnp.isfinite(err) & (err <= 1)
        t_new = jnp.where(reach, target, t - h_try)
        h_new = _next_step(err, accept, go, h_try, h, t, exponent)
        h_first = jnp.where(accept & fresh, h_try, h_first)
        return (
            jnp.where(accept, t_new, t),
            jnp.where(accept, lam1, lam),
            jnp.where(accept, mu1, mu),
            h_new,
            h_first,
            fresh & ~accept,
            k,
            it + 1,
            lam_jumps,
        )

    init = (
        t_end,
        ct[-1],
        jnp.zeros(n_theta, dtype),
        h0,
        jnp.zeros((), dtype),
        jnp.asarray(True),
        jnp.where(ok, 0, n_marks),
        jnp.zeros((), int),
        jnp.zeros((n_jump, n), dtype),
    )
    t, lam, mu, _, _, _, k, _, lam_jumps = jax.lax.while_loop(cond, body, init)
    return lam, mu, lam_jumps, done_at(k) & (t == 0) | ~ok


def _breakpoints(ts, jumps, inside):
    """The backward loop's breakpoints, latest first: the save times below t_N (add
    c_i), the jumps inside the run (record lambda), and t = 0; with, for each, its save
    time's and its jump's index (-1: none). Jumps that are no jumps sort last, below 0."""
    n_save, n_jump = ts.shape[0], jumps.shape[0]
    marks = jnp.concatenate([ts[:-1], jnp.where(inside, jumps, -1.0), jnp.zeros((1,), ts.dtype)])
    save_of = jnp.concatenate([jnp.arange(n_save - 1), jnp.full(n_jump + 1, -1)]).astype(int)
    jump_of = jnp.concatenate(
        [jnp.full(n_save - 1, -1), jnp.arange(n_jump), jnp.full(1, -1)]
    ).astype(int)
    order = jnp.argsort(-marks, stable=True)
    return marks[order], save_of[order], jump_of[order]


def _next_step(err, accept, go, h_try, h, t, exponent):
    """The backward loop's next step size after trying ``h_try`` with scaled error
    ``err`` (grown after an accepted step, shrunk after a rejected one)."""
    safe_err = jnp.where(jnp.isfinite(err) & (err > 0), err, jnp.where(err > 0, 1e10, 1e-10))
    factor = 0.9 * safe_err**exponent
    factor = jnp.where(accept, jnp.clip(factor, 1.0, 10.0), jnp.clip(factor, 0.2, 0.9))
    h_new = jnp.where(go, h_try * factor, h)
    # Never let a step shrink to nothing (an error that no step meets): the loop's step
    # budget then ends it, with NaN gradients.
    eps = jnp.finfo(h_new.dtype).eps
    return jnp.maximum(h_new, 64 * eps * jnp.maximum(jnp.abs(t), 1.0))


def _time_terms(f, theta, y_at, ts, ys, ct_ys, jumps, inside, lam_jumps):
    """``(dL/dts, dL/djumps)``, the latter unscaled: for moving save times
    ``c_i . f(t_i, y_i)`` (the left limit at a jump, by closed="right"); for each jump
    inside the run, lambda there against the jump of ``f``."""
    fs = jax.vmap(lambda t, y: f(t, y, theta))(ts, ys)
    g_ts = jnp.sum(ct_ys * fs, axis=1)
    if not jumps.shape[0]:
        return g_ts, jnp.zeros_like(jumps)

    def jump_term(tau, lam_tau):
        y = y_at(tau)
        up = jnp.nextafter(tau, jnp.asarray(jnp.inf, tau.dtype))
        return jnp.dot(lam_tau, f(tau, y, theta) - f(up, y, theta))

    safe_tau = jnp.where(inside, jumps, 0.5 * ts[-1])
    return g_ts, jnp.where(inside, jax.vmap(jump_term)(safe_tau, lam_jumps), 0.0)


def _step(f, theta, y_at, inverse, tab, rtol, atol, t_top, h, lo, lam0, mu0):
    """One Rosenbrock step of the augmented adjoint system from forward time
    ``t_top`` down to ``t_top - h`` (stage times held above ``lo``): ``(lambda, mu)`` at
    its end and the scaled error estimate."""
    n = lam0.shape[0]
    dtype = lam0.dtype
    gamma0 = float(tab.gamma[0])

    def vjp_at(t, y):
        # theta is a pytree of mostly scalar leaves: its cotangent is flattened once per
        # product (a concatenation), not scattered leaf by leaf into a flat vector.
        _, pullback = jax.vjp(lambda yy, th: f(t, yy, th), y, theta)
        return lambda lam: _flat_cotangent(pullback(lam))

    def time(frac):
        return jnp.maximum(t_top - frac * h, lo)

    # J and B = (df/dtheta)^T as matrices, from the products with the unit vectors: then
    # each stage's B u is a matrix product, not another pullback.
    jac, b_rows = jax.vmap(vjp_at(t_top, y_at(t_top)))(jnp.eye(n, dtype=dtype))

    def apply_b(u):
        return jnp.sum(b_rows * u[:, None], axis=0)

    c = 1 / (h * gamma0)
    w_inv = inverse(jac, c)
    g0 = (jnp.sum(jac * lam0[:, None], axis=0), apply_b(lam0))
    # d(rhs)/ds by a forward difference into the step (t decreases with s).
    t_d = time(_FD_REL)
    d = t_top - t_d
    d_safe = jnp.where(d > 0, d, 1.0)
    gd = vjp_at(t_d, y_at(t_d))(lam0)
    dgds = [jnp.where(d > 0, (b - a) / d_safe, 0.0) for a, b in zip(g0, gd, strict=True)]

    us = []
    g = g0
    for i in range(tab.stages):
        if i > 0 and tab.new_f[i]:
            lam_i, mu_i = lam0, mu0
            for j in range(i):
                if tab.a[i, j] != 0:
                    lam_i = lam_i + float(tab.a[i, j]) * us[j][0]
                    mu_i = mu_i + float(tab.a[i, j]) * us[j][1]
            t_i = time(float(tab.alpha[i]))
            g = vjp_at(t_i, y_at(t_i))(lam_i)
        rhs = list(g)
        for j in range(i):
            if tab.c[i, j] != 0:
                rhs = [r + (float(tab.c[i, j]) / h) * u for r, u in zip(rhs, us[j], strict=True)]
        if tab.gamma[i] != 0:
            rhs = [r + (h * float(tab.gamma[i])) * dg for r, dg in zip(rhs, dgds, strict=True)]
        u_lam = _matvec(w_inv, rhs[0])
        u_mu = (rhs[1] + apply_b(u_lam)) / c
        us.append((u_lam, u_mu))

    lam1, mu1 = lam0, mu0
    err_lam, err_mu = jnp.zeros_like(lam0), jnp.zeros_like(mu0)
    for i in range(tab.stages):
        if tab.m[i] != 0:
            lam1 = lam1 + float(tab.m[i]) * us[i][0]
            mu1 = mu1 + float(tab.m[i]) * us[i][1]
        if tab.e[i] != 0:
            err_lam = err_lam + float(tab.e[i]) * us[i][0]
            err_mu = err_mu + float(tab.e[i]) * us[i][1]

    def rms(err, a, b):
        scaled = err / (atol + rtol * jnp.maximum(jnp.abs(a), jnp.abs(b)))
        return jnp.sqrt(jnp.mean(scaled**2)) if err.size else jnp.zeros((), dtype)

    err = jnp.maximum(rms(err_lam, lam0, lam1), rms(err_mu, mu0, mu1))
    return lam1, mu1, err


def interpolated_solve(
    field, prepared, y0, ts, jumps, inside, invalid, t_last, rtol, atol, solver, max_steps
):
    """The forward solve of `mole_jax.solve` with `InterpolatedAdjoint` gradients.

    ``field(t, z, prepared, invalid, t_last)`` is the wrapped vector field; ``jumps`` the
    driver's jump times (an empty array for none), ``inside`` which of them are jumps of
    this run. Returns ``ys`` and ``(result, num_steps, num_accepted, num_rejected)``.
    """
    params, static = eqx.partition(prepared, eqx.is_inexact_array)
    if jumps is None:
        jumps = jnp.zeros((0,), ts.dtype)
        inside = jnp.zeros((0,), bool)
    ys, rest = _core(
        (params, y0, ts, jumps),
        field,
        (static, solver, max_steps),
        # Numbers that steer the solve but are not differentiated (t_last: `_solve`).
        jax.lax.stop_gradient((rtol, atol, inside, invalid, t_last)),
    )
    return ys, rest
