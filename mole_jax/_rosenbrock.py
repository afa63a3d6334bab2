"""Rosenbrock (linearly implicit) Runge-Kutta solvers for diffrax.

The Table 2 tracking system is stiff (an eigenvalue near -6e4 1/s) and nearly linear
(docs/model.md section 5). An ESDIRK such as `diffrax.Kvaerno3` solves a nonlinear system per
stage by Newton iterations; a Rosenbrock method instead takes one exact Jacobian per step,
factorises ``W = I/(h gamma) - J`` once, and does one linear solve per stage: no
iterations, no convergence tests, a fixed, short sequence of operations. On this model that
is what bounds the cost of a step on a CPU (see ``benchmarks/RESULTS.md``).

One step (Hairer & Wanner, *Solving ODEs II*, section IV.7, in the form of the KPP
library, Sandu et al. 1997), for ``dy/dt = f(t, y)``:

    W U_i = f(t0 + alpha_i h, y0 + sum_{j<i} a_ij U_j) + sum_{j<i} (c_ij / h) U_j
            + h gamma_i df/dt(t0, y0)
    y1 = y0 + sum_i m_i U_i,       error estimate  sum_i e_i U_i

with ``J = df/dy`` and ``df/dt`` at ``(t0, y0)``, both by forward-mode autodiff of the
vector field, so the method is exact-Jacobian (order conditions of true Rosenbrock
methods, not W-methods) and stays differentiable end to end.

Dense output is the cubic Hermite interpolant through ``y0``, ``y1`` and the slopes
``f(t0, y0)``, ``f(t1, y1)`` (one extra evaluation per step).

**Rounding in the stage solves, and iterative refinement.** In exact arithmetic a
Rosenbrock method with the exact Jacobian keeps every linear invariant ``c^T f(y) = 0`` of
the ODE (``c^T J = 0``, so ``c^T U_i = h gamma c^T (right-hand side) = 0`` stage by stage),
as Runge-Kutta and multistep methods do. In floating point it holds only as well as the
stage solves: their rounding is independent row by row and of the size of the large terms
of each row (``eps |J_ij U_j|``, with ``|J| ~ 1e4`` on a stiff row), amplified by
``h gamma`` in the invariant's direction, where ``W`` has the eigenvalue ``1/(h gamma)``.
An ESDIRK never sees this: its Newton iterations solve only for small corrections, and
its increments are ``h f(Y_i)``, which carry ``f``'s own structure (a component computed as
a difference of others). On the Test Set's E5 (components spanning 1e-3 .. 1e-22, with
``y2 - y3 - y4`` conserved and the answer at ``t = 1e13`` determined by it to ~1e-25) the
plain LU solve let the invariant drift to ~1e-21 during ``t = 1e3 .. 1e5``, ten times the
final ``y2``: a wrong answer that no error estimate could see, as the drift stayed far
below ``rtol |y2|`` while it accumulated (``mole_jax.testset``, ``docs/solvers.md``).

`DenseLU` therefore refines each stage solve once by default: ``u += W^-1 (r - W u)`` with
``W u = u/(h gamma) - J u`` and ``J u`` from the linearisation of the vector field
(``jax.linearize``, as for the Jacobian), *not* from the matrix ``J``: a residual from the
matrix has the same row-by-row rounding as the solve and corrects nothing, while the
linearised ``f`` keeps ``f``'s structure. The cost is one Jacobian-vector product and one
more solve per stage. For small states (up to 16 components) `DenseLU` then solves by
products with ``W^-1``, formed once per step from the LU factors: the two triangular solves
per stage have a fixed cost that dominates a small system's step, and the refinement
corrects the product's larger rounding. With both, a step on the test set's 2- to
8-component problems costs less than with the plain triangular solves (``DenseLU``
docstring, ``benchmarks/RESULTS.md``). On E5 the refinement cuts the final drift by one to
two orders of magnitude, and y2, y3 come out right to a few digits instead of wrong
(``docs/solvers.md``, "E5, and which problems need Kvaerno5"). What is left is the
rounding of ``f`` itself at the stage
points, ``h gamma eps |f(Y_i)|`` in the invariant's direction: the stage points of a
Rosenbrock method lie off the slow manifold, where the stiff components of ``f`` are large
(on E5 ``|f4(Y_i)| ~ 1e-10`` against ``y2 ~ 1e-10``), and no solve can undo the rounding of
the ``f`` it is given; a second refinement step gains nothing. An ESDIRK's stage points
satisfy its implicit equations, so ``f`` is small there. The robot model's
`SecondOrderBlocks` solve is not refined by default (``SecondOrderBlocks(refine=1)`` to opt
in): on the Table 2 run, at rtol 1e-4 .. 1e-8, refinement moves the positions by ~1e-13 m
and any state by at most 6e-8 of its range, with the same steps, and the default path keeps
its speed.
"""

import abc
from collections.abc import Callable
from typing import ClassVar, NamedTuple

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np

from ._tableaus import _RODAS4P, _RODAS4P2, _ROS3, RosenbrockTableau


class RodasInterpolation(diffrax.AbstractLocalInterpolation):
    """Rodas dense output on ``[t0, t1]``: with ``s = (t - t0)/(t1 - t0)``,
    ``y(s) = (1 - s) y0 + s (y1 + (1 - s) (q1 + s q2))`` (Hairer & Wanner IV.7)."""

    t0: diffrax._custom_types.RealScalarLike
    t1: diffrax._custom_types.RealScalarLike
    y0: jax.Array
    y1: jax.Array
    q: jax.Array

    def evaluate(self, t0, t1=None, left=True):
        del left
        if t1 is not None:
            return self.evaluate(t1) - self.evaluate(t0)
        s = _unit_time(self.t0, t0, self.t1)
        inner = self.q[-1]
        for row in range(self.q.shape[0] - 2, -1, -1):
            inner = self.q[row] + s * inner
        return (1 - s) * self.y0 + s * (self.y1 + (1 - s) * inner)


def _unit_time(t0, t, t1):
    """``(t - t0)/(t1 - t0)``, 0 on an empty step ``t0 == t1`` with no NaN in its gradient.

    Under ``vmap`` a member whose run has ended still goes through the loop body, with an
    empty step at its ``t1``; the forward value is discarded, but reverse mode multiplies
    the discarded branch's zero cotangent by the derivative of ``0/0``, a NaN that then
    poisons the whole batch's gradient. The denominator is made safe first.
    """
    empty = t1 == t0
    return jnp.where(empty, 0.0, t - t0) / jnp.where(empty, 1.0, t1 - t0)


class AbstractLinearSolve(eqx.Module):
    """How a Rosenbrock step solves ``W u = r`` with ``W = c I - J``, ``c = 1/(h gamma)``.

    ``columns(n)`` is how many leading columns of ``J`` the method needs (the rest are
    known to be zero and are not computed); ``factor`` prepares ``W`` once per step and
    ``solve`` is called once per stage.
    """

    @abc.abstractmethod
    def columns(self, n: int) -> int:
        raise NotImplementedError

    @abc.abstractmethod
    def factor(self, jac: jax.Array, c: jax.Array):
        raise NotImplementedError

    @abc.abstractmethod
    def solve(self, factors, rhs: jax.Array) -> jax.Array:
        raise NotImplementedError

    def refinement_steps(self) -> int:
        """Iterative-refinement steps per stage solve (see the module docstring)."""
        return 0


class DenseLU(AbstractLinearSolve):
    """Any 1-D state: LU with partial pivoting of the full ``W`` (LAPACK ``getrf``).

    **Arguments:**

    - `refine`: steps of iterative refinement of each stage solve, with the residual from
      the linearised vector field (module docstring). 1 by default; 0 is the plain solve
      (one Jacobian-vector product and one solve per stage cheaper), which can return
      wrong answers on badly scaled problems with conserved quantities, such as the Test
      Set's E5.
    - `inverse`: solve by multiplying with ``W^-1``, formed once per step from the LU
      factors, instead of by two triangular solves per stage. For a small system the
      triangular solves' fixed cost dominates a step: on the test set's 2- to 8-component
      problems a refined solve is faster with the inverse than with triangular solves,
      refined or not (``docs/solvers.md``; ``benchmarks/RESULTS.md``, "What the stage
      solves cost"), with the same digits except on E5, where the unrefined solve is
      wrong. A product
      with the inverse is less accurate than triangular solves when ``W`` is
      ill-conditioned; the refinement, whose residual does not use it, corrects that.
      ``None`` (default): the inverse for states of up to `INVERSE_MAX_SIZE` components
      when ``refine >= 1``.
    """

    refine: int = eqx.field(static=True, default=1)
    inverse: bool | None = eqx.field(static=True, default=None)

    #: Largest state for which ``inverse=None`` forms ``W^-1`` (its cost grows as n^3, the
    #: triangular solves' as n^2 per stage; the fixed costs are what the inverse saves).
    INVERSE_MAX_SIZE: ClassVar[int] = 16

    def refinement_steps(self):
        return self.refine

    def _use_inverse(self, n):
        if self.inverse is None:
            return self.refine >= 1 and n <= self.INVERSE_MAX_SIZE
        return self.inverse

    def columns(self, n):
        return n

    def factor(self, jac, c):
        n = jac.shape[0]
        lu = jsl.lu_factor(c * jnp.eye(n, dtype=jac.dtype) - jac)
        if self._use_inverse(n):
            return jsl.lu_solve(lu, jnp.eye(n, dtype=jac.dtype))
        return lu

    def solve(self, factors, rhs):
        if isinstance(factors, tuple):
            return jsl.lu_solve(factors, rhs)
        return _matvec(factors, rhs)


def _matvec(m, x):
    # Elementwise multiply and reduce (fusable) rather than a dot: these matrices are small
    # (3x3 blocks, DenseLU's inverse up to 16x16), and under vmap a batched dot of tiny
    # matrices is the slower op on the CPU.
    return jnp.sum(m * x[..., None, :], axis=-1)


def _inverse3(s):
    """Explicit inverse (adjugate / determinant) of a 3x3 matrix: elementwise ops only."""
    a, b, c = s[0, 0], s[0, 1], s[0, 2]
    d, e, f = s[1, 0], s[1, 1], s[1, 2]
    g, h, i = s[2, 0], s[2, 1], s[2, 2]
    co00, co01, co02 = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * co00 + b * co01 + c * co02
    adj = jnp.stack(
        [
            jnp.stack([co00, c * h - b * i, b * f - c * e]),
            jnp.stack([co01, a * i - c * g, c * d - a * f]),
            jnp.stack([co02, b * g - a * h, a * e - b * d]),
        ]
    )
    return adj / det


class SecondOrderBlocks(AbstractLinearSolve):
    """The structure of a mechanical system with memory and quadratures.

    The state is ``y = (q, v, m, e)`` with ``n_q`` positions ``q``, as many velocities
    ``v``, ``n_m`` memory states ``m`` and ``n_e`` quadratures ``e``, where
    ``dq/dt = v`` exactly, ``dm/dt`` does not depend on ``m`` or ``e`` and nothing depends
    on ``e``. Then ``W u = r`` reduces, by eliminating ``q``, ``m`` and ``e``, to one
    ``n_q x n_q`` system for the velocity increments,

        (c I - J_vv - J_vq / c - J_vm A / c) u_v
            = r_v + J_vq r_q / c + J_vm (r_m + J_mq r_q / c) / c,
        A = J_mq / c + J_mv,

    followed by ``u_q = (r_q + u_v) / c``, ``u_m = (r_m + J_mq u_q + J_mv u_v) / c`` and
    ``u_e = (r_e + J_eq u_q + J_ev u_v + J_em u_m) / c``. For mole_jax's 11-component
    state (``n_q = 3``, ``n_m = 3``, ``n_e = 2``) the 3x3 system is inverted explicitly:
    no pivoting, no LAPACK call, only elementwise operations, which vectorise across a
    batch. `Model`'s Jacobian has this structure for every driver, regolith and memory
    (tested).
    """

    n_q: int = eqx.field(static=True, default=3)
    n_m: int = eqx.field(static=True, default=3)
    n_e: int = eqx.field(static=True, default=2)
    #: Iterative-refinement steps per stage solve (module docstring); off by default.
    refine: int = eqx.field(static=True, default=0)

    def refinement_steps(self):
        return self.refine

    def __check_init__(self):
        if self.n_q != 3:
            raise ValueError("SecondOrderBlocks supports n_q = 3 (x, y, theta)")

    def _slices(self):
        nq, nm = self.n_q, self.n_m
        return slice(0, nq), slice(nq, 2 * nq), slice(2 * nq, 2 * nq + nm), slice(2 * nq + nm, None)

    def columns(self, n):
        if n != 2 * self.n_q + self.n_m + self.n_e:
            raise ValueError(
                f"SecondOrderBlocks(n_q={self.n_q}, n_m={self.n_m}, n_e={self.n_e}) "
                f"does not fit a state of size {n}: pass linear_solve=DenseLU() to "
                "integrate a system other than mole_jax.Model"
            )
        return n - self.n_e

    def factor(self, jac, c):
        q, v, m, e = self._slices()
        j_vq, j_vv, j_vm = jac[v, q], jac[v, v], jac[v, m]
        j_mq, j_mv = jac[m, q], jac[m, v]
        a = j_mq / c + j_mv
        s = (
            c * jnp.eye(self.n_q, dtype=jac.dtype)
            - j_vv
            - j_vq / c
            - jnp.sum(j_vm[:, :, None] * a[None, :, :], axis=1) / c
        )
        return c, jac, _inverse3(s)

    def solve(self, factors, rhs):
        c, jac, s_inv = factors
        q, v, m, e = self._slices()
        r_q, r_v, r_m, r_e = rhs[q], rhs[v], rhs[m], rhs[e]
        j_mq = jac[m, q]
        b = r_v + _matvec(jac[v, q], r_q) / c + _matvec(jac[v, m], r_m + _matvec(j_mq, r_q) / c) / c
        u_v = _matvec(s_inv, b)
        u_q = (r_q + u_v) / c
        u_m = (r_m + _matvec(j_mq, u_q) + _matvec(jac[m, v], u_v)) / c
        u_e = (
            r_e + _matvec(jac[e, q], u_q) + _matvec(jac[e, v], u_v) + _matvec(jac[e, m], u_m)
        ) / c
        return jnp.concatenate([u_q, u_v, u_m, u_e])


class Linearisation(NamedTuple):
    """A Rosenbrock step's linearisation at ``(t0, y0)``: ``f0``, the linear map
    ``f_lin(dt, dy)``, the factors of ``W = c I - J``, ``c = 1/(h gamma)``, the step ``h``
    (a tiny positive one for an empty step) and whether the step was empty."""

    f0: jax.Array
    f_lin: Callable
    factors: object
    c: jax.Array
    h: jax.Array
    empty: jax.Array


class StepParts(NamedTuple):
    """What `AbstractRosenbrock.step_parts` returns: the step's result (``y1``, the error
    estimate, the dense output's data) and its linearisation at ``(t0, y0)`` (``f0``, the
    linear map ``f_lin(dt, dy)``), the factors of ``W = c I - J``, ``c = 1/(h gamma)``,
    the step ``h`` (a tiny positive one for an empty step) and whether it was empty."""

    y1: jax.Array
    y_error: jax.Array
    dense_info: dict
    f0: jax.Array
    f_lin: Callable
    factors: object
    c: jax.Array
    h: jax.Array
    empty: jax.Array


class AbstractRosenbrock(diffrax.AbstractAdaptiveSolver):
    """A Rosenbrock method for a ``diffrax.ODETerm`` on a 1-D array state.

    Each step: one linearisation of ``f`` at ``(t0, y0)`` (``jax.linearize``: ``f(t0, y0)``,
    the needed columns of ``df/dy`` and ``df/dt``), one factorisation of
    ``W = I/(h gamma) - J`` by `linear_solve`, one solve per stage, and the stages'
    evaluations of ``f``. No nonlinear iterations: the step always "converges", and a
    non-finite or inaccurate step is rejected by the step-size controller.

    **Arguments:**

    - `linear_solve`: how ``W u = r`` is solved. The default, `SecondOrderBlocks`, uses
      the structure of `mole_jax.Model`'s 11-component state (a 3x3 system per stage);
      pass `DenseLU()` to integrate any other ODE (its stage solves are refined once,
      see the module docstring).
    - `stage_loop`: compute the stages in a loop whose body evaluates the vector field
      once, instead of one after another in the program (the default). The programs have
      about 40 % fewer operations, so they trace and compile faster, a gradient's most of
      all; a run costs a little more, and a large vmapped batch more
      (``benchmarks/RESULTS.md``, "Stages in a loop", gives both).
      `mole_jax.calibrate` and `mole_jax.design` use it for their one-point programs,
      whose time goes to compiling Jacobians; sweeps and batches of design points, which
      run many members per program, do not. The results agree to rounding.
    """

    linear_solve: AbstractLinearSolve = SecondOrderBlocks()
    stage_loop: bool = eqx.field(static=True, default=False)

    tableau: ClassVar[RosenbrockTableau]
    term_structure: ClassVar = diffrax.ODETerm
    interpolation_cls: ClassVar[Callable[..., diffrax.ThirdOrderHermitePolynomialInterpolation]] = (
        diffrax.ThirdOrderHermitePolynomialInterpolation
    )

    def order(self, terms):
        del terms
        return self.tableau.order

    def error_order(self, terms):
        del terms
        return self.tableau.error_order

    def init(self, terms, t0, t1, y0, args):
        del terms, t0, t1, args
        if not (isinstance(y0, jax.Array | np.ndarray) and jnp.ndim(y0) == 1):
            raise ValueError(f"{type(self).__name__} needs a 1-D array state")
        self.linear_solve.columns(y0.shape[0])  # raises if the structure does not fit
        return None

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        del solver_state, made_jump
        parts = self.step_parts(lambda t, y: terms.vf(t, y, args), t0, t1, y0)
        return parts.y1, parts.y_error, parts.dense_info, None, diffrax.RESULTS.successful

    def step_parts(self, f, t0, t1, y0) -> "StepParts":
        """One step of ``dy/dt = f(t, y)`` from ``t0`` to ``t1``, with what it computed
        on the way (its linearisation and factorisation, for `mole_jax._sensitivity`)."""
        tab = self.tableau
        lin = self.linearise(f, t0, t1, y0)
        f0, f_lin, factors, c, h, empty = lin
        t0 = jnp.asarray(t0, y0.dtype)
        t1 = jnp.where(empty, t0 + h, t1)
        dfdt = f_lin(jnp.ones((), y0.dtype), jnp.zeros_like(y0))
        stages = _stages_loop if self.stage_loop else _stages_unrolled
        us = stages(tab, self.linear_solve, factors, f, f_lin, f0, dfdt, t0, y0, h, c)
        y1 = _combine(tab.m, us, y0)
        y_error = _combine(tab.e, us)
        if tab.dense is None:
            f1 = f(t1, y1)
            dense_info = dict(y0=y0, y1=y1, k0=h * f0, k1=h * f1)
        else:
            q = jnp.stack([_combine(coeffs, us) for coeffs in tab.dense])
            dense_info = dict(y0=y0, y1=y1, q=q)
        y1 = jnp.where(empty, y0, y1)
        y_error = jnp.where(empty, 0.0, y_error)
        return StepParts(y1, y_error, dense_info, *lin)

    def linearise(self, f, t0, t1, y0) -> "Linearisation":
        """The step's linearisation of ``f`` at ``(t0, y0)`` and factorisation of ``W``."""
        n = y0.shape[0]
        # An empty step (t1 == t0: a finished member of a vmapped batch, see `_unit_time`)
        # is taken with a tiny positive h instead: its stages then sit next to y0, where
        # everything is finite, so the discarded result's gradient is 0, not NaN. Its
        # result is y0 (and a zero error), as the empty step's is.
        empty = t1 == t0
        t0 = jnp.asarray(t0, y0.dtype)
        tiny = jnp.sqrt(jnp.finfo(y0.dtype).eps) * jnp.maximum(jnp.abs(t0), 1.0)
        h = jnp.where(empty, tiny, t1 - t0)
        # One linearisation in (t, y), pushed along the needed columns of df/dy (the
        # t-tangent left unbatched, so what depends on t alone, the plan, is not
        # differentiated k times) and once along t for df/dt.
        k = self.linear_solve.columns(n)
        f0, f_lin = jax.linearize(f, t0, y0)
        zero_t = jnp.zeros((), y0.dtype)
        dfdy = jax.vmap(lambda v: f_lin(zero_t, v), out_axes=1)(jnp.eye(k, n, dtype=y0.dtype))
        c = 1 / (h * float(self.tableau.gamma[0]))
        return Linearisation(f0, f_lin, self.linear_solve.factor(dfdy, c), c, h, empty)

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)


def _combine(coeffs, us, start=None):
    """``start + sum_i coeffs[i] us[i]`` (``start`` 0 if None): over the nonzero
    coefficients of a list of stages, added in turn, or as a product with the stacked
    stages of `_stages_loop` (a ``(stages, ...)`` array)."""
    if not isinstance(us, list):
        out = jnp.tensordot(jnp.asarray(np.asarray(coeffs, float), us.dtype), us, 1)
        return out if start is None else start + out
    out = jnp.zeros_like(us[0]) if start is None else start
    for coeff, u in zip(coeffs, us, strict=True):
        if coeff != 0:
            out = out + float(coeff) * u
    return out


def _solve_stage(linear_solve, factors, f_lin, rhs, c):
    u = linear_solve.solve(factors, rhs)
    zero_t = jnp.zeros((), rhs.dtype)
    for _ in range(linear_solve.refinement_steps()):
        # W u = c u - J u with J u from f's linearisation, which keeps f's structure (the
        # stored matrix would repeat the solve's row-by-row rounding).
        u = u + linear_solve.solve(factors, rhs - (c * u - f_lin(zero_t, u)))
    return u


def _stages_unrolled(tab, linear_solve, factors, f, f_lin, f0, dfdt, t0, y0, h, c):
    """The stages, one after another in the program: a list of ``U_i``."""
    us = []
    fi = f0
    for i in range(tab.stages):
        if i > 0 and tab.new_f[i]:
            yi = y0
            for j in range(i):
                if tab.a[i, j] != 0:
                    yi = yi + float(tab.a[i, j]) * us[j]
            fi = f(t0 + float(tab.alpha[i]) * h, yi)
        rhs = fi
        for j in range(i):
            if tab.c[i, j] != 0:
                rhs = rhs + (float(tab.c[i, j]) / h) * us[j]
        if tab.gamma[i] != 0:
            rhs = rhs + (h * float(tab.gamma[i])) * dfdt
        us.append(_solve_stage(linear_solve, factors, f_lin, rhs, c))
    return us


def _stages_loop(tab, linear_solve, factors, f, f_lin, f0, dfdt, t0, y0, h, c):
    """The same stages as a loop (``lax.scan``) whose body holds the vector field once:
    a ``(stages,) + y0.shape`` array. Stage ``i`` reads row ``i`` of the tableau's matrices; the
    rows' zeros above the diagonal leave out the stages not yet computed."""
    dtype = y0.dtype
    a, cc = (jnp.asarray(np.asarray(m, float), dtype) for m in (tab.a, tab.c))
    alpha, gamma = (jnp.asarray(np.asarray(v, float), dtype) for v in (tab.alpha, tab.gamma))

    def stage(us, i):
        # Stage 0 is f at (t0, y0), which the linearisation gave; a stage that reuses the
        # previous one's f (``new_f``) has the same point, so f is evaluated again there.
        fi = jax.lax.cond(
            i == 0, lambda: f0, lambda: f(t0 + alpha[i] * h, y0 + jnp.tensordot(a[i], us, 1))
        )
        rhs = fi + jnp.tensordot(cc[i] / h, us, 1) + (h * gamma[i]) * dfdt
        return us.at[i].set(_solve_stage(linear_solve, factors, f_lin, rhs, c)), None

    us, _ = jax.lax.scan(stage, jnp.zeros((tab.stages, *y0.shape), dtype), jnp.arange(tab.stages))
    return us


class Ros3(AbstractRosenbrock):
    """ROS3 (Sandu et al. 1997): L-stable Rosenbrock method of order 3, embedded order 2.

    3 stages, 2 evaluations of ``f`` plus one for the dense output, one Jacobian and one
    LU factorisation per step.
    """

    tableau: ClassVar[RosenbrockTableau] = _ROS3


class Rodas4P(AbstractRosenbrock):
    """Rodas4P (Steinebach 1995): stiffly accurate, L-stable Rosenbrock method of order 4
    (embedded 3), with coefficients chosen so that Prothero-Robinson problems (a stiff mode
    driven by a smooth forcing, as the PD loop tracking the plan) keep order 3.

    6 stages and 6 evaluations of ``f`` (the first shared with the Jacobian), one LU
    factorisation per step; 3rd-order dense output from the stages at no extra cost.
    """

    tableau: ClassVar[RosenbrockTableau] = _RODAS4P
    interpolation_cls: ClassVar[Callable[..., RodasInterpolation]] = RodasInterpolation


class Rodas4P2(AbstractRosenbrock):
    """Rodas4P2 (Steinebach 2020): Rodas4P's structure and cost, with coefficients that
    improve the order on stiff driven (Prothero-Robinson) and index-1 problems."""

    tableau: ClassVar[RosenbrockTableau] = _RODAS4P2
    interpolation_cls: ClassVar[Callable[..., RodasInterpolation]] = RodasInterpolation
