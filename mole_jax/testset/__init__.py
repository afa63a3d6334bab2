"""Stiff problems of the Test Set for IVP Solvers, as diffrax-ready vector fields.

The problems, their initial values, end times and reference solutions are those of the
Test Set for IVP Solvers (F. Mazzia and C. Magherini, Department of Mathematics,
University of Bari; http://www.dm.uniba.it/~testset/, the address the files give),
transcribed from its Fortran problem files ``src/problems/{hires,rober,vdpol,orego,e5}.f``
(routines ``prob``, ``init``, ``feval``, ``jeval`` and ``solut``; CVS revisions as in each
`Problem`'s ``source``; the copies read for ROBER, OREGO and E5 carry D. R. Reynolds' 2013
additions of operator-split routines, which leave those routines untouched). The
reference values are the test set's own: RADAU5 / RADAU in extended precision
(``uround = 1.01e-19``, ``rtol = 1.1e-18``), good to ~15 digits.

Each problem is a `Problem`: ``vector_field(t, y, args)`` for ``diffrax.ODETerm``, the same
right-hand side and its analytic Jacobian in NumPy (``rhs``, ``jacobian``, for
``scipy.integrate.solve_ivp``), ``y0``, ``t0``, ``t1``, the reference at ``t1`` and the
suggested absolute tolerance ``atol = atol_ratio * rtol``. `correct_digits` scores a
result against the reference.

    >>> import diffrax, mole_jax
    >>> from mole_jax import testset
    >>> p = testset.HIRES
    >>> sol = diffrax.diffeqsolve(
    ...     diffrax.ODETerm(p.vector_field), mole_jax.Rodas4P2(mole_jax.DenseLU()),
    ...     p.t0, p.t1, None, p.y0, stepsize_controller=diffrax.PIDController(
    ...         rtol=1e-6, atol=p.atol_ratio * 1e-6), max_steps=10_000)
    >>> testset.correct_digits(sol.ys[-1], p) > 5
    True
"""

import dataclasses
from collections.abc import Callable

import jax.numpy as jnp
import numpy as np

__all__ = ["E5", "HIRES", "OREGO", "PROBLEMS", "ROBER", "VDPOL", "Problem", "correct_digits"]

_SOURCE = "Test Set for IVP Solvers (Mazzia & Magherini, Bari), src/problems/{}, {}"


@dataclasses.dataclass(frozen=True)
class Problem:
    """One test-set problem ``dy/dt = f(t, y)``, ``y(t0) = y0``, on ``[t0, t1]``.

    ``floor``: components whose reference is smaller in magnitude than this (a true 0, or
    E5's ``y1 = 1.2e-290``) are scored by their absolute error relative to ``floor``
    instead of by their relative error (see `correct_digits`).
    """

    name: str
    description: str
    vector_field: Callable  # f(t, y, args) with jax.numpy, for diffrax.ODETerm
    rhs: Callable  # f(t, y) with NumPy, for scipy
    jacobian: Callable  # df/dy(t, y) with NumPy, for scipy
    y0: np.ndarray
    t0: float
    t1: float
    reference: np.ndarray
    atol_ratio: float
    floor: float
    source: str

    @property
    def size(self) -> int:
        return self.y0.shape[0]


def correct_digits(y, problem: Problem) -> float:
    """Correct significant digits of ``y`` (at ``problem.t1``) against the reference.

    ``min_i -log10(|y_i - ref_i| / max(|ref_i|, floor))``: significant correct digits as
    the test set's reports count them (the relative error of the worst component), except
    that a component whose reference is below ``problem.floor`` in magnitude is measured in
    absolute terms against ``floor``. That is our convention, for E5 (``floor = 1e-30``),
    whose ``y1 ~ 1e-290`` and ``y4 = 0`` carry no relative accuracy worth scoring; every
    other problem has ``floor = 0``. An exact answer scores ``inf``; a non-finite one
    ``-inf``; a component with the wrong sign scores at most 0.
    """
    y = np.asarray(y, dtype=np.float64)
    ref = problem.reference
    if not np.all(np.isfinite(y)):
        return -np.inf
    scale = np.maximum(np.abs(ref), problem.floor)
    err = np.max(np.abs(y - ref) / scale)
    return float(np.inf if err == 0 else -np.log10(err))


# ----------------------------------------------------------------------------------------
# HIRES: "High Irradiance RESponse", plant physiology (Schaefer 1975), 8 equations.
# ----------------------------------------------------------------------------------------


def _hires(xp, y):
    y1, y2, y3, y4, y5, y6, y7, y8 = (y[i] for i in range(8))
    f7 = 280.0 * y6 * y8 - 1.81 * y7
    return xp.stack(
        [
            -1.71 * y1 + 0.43 * y2 + 8.32 * y3 + 0.0007,
            1.71 * y1 - 8.75 * y2,
            -10.03 * y3 + 0.43 * y4 + 0.035 * y5,
            8.32 * y2 + 1.71 * y3 - 1.12 * y4,
            -1.745 * y5 + 0.43 * (y6 + y7),
            -280.0 * y6 * y8 + 0.69 * y4 + 1.71 * y5 - 0.43 * y6 + 0.69 * y7,
            f7,
            -f7,
        ]
    )


def _hires_jac(t, y):
    del t
    j = np.zeros((8, 8))
    j[0, :3] = -1.71, 0.43, 8.32
    j[1, :2] = 1.71, -8.75
    j[2, 2:5] = -10.03, 0.43, 0.035
    j[3, 1:4] = 8.32, 1.71, -1.12
    j[4, 4:7] = -1.745, 0.43, 0.43
    j[5, 3:8] = 0.69, 1.71, -280.0 * y[7] - 0.43, 0.69, -280.0 * y[5]
    j[6, 5:8] = 280.0 * y[7], -1.81, 280.0 * y[5]
    j[7, 5:8] = -280.0 * y[7], 1.81, -280.0 * y[5]
    return j


HIRES = Problem(
    name="HIRES",
    description="High Irradiance RESponse (plant physiology), 8 equations, t in [0, 321.8122]",
    vector_field=lambda t, y, args: _hires(jnp, y),
    rhs=lambda t, y: _hires(np, y),
    jacobian=_hires_jac,
    y0=np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0057]),
    t0=0.0,
    t1=321.8122,
    reference=np.array(
        [
            0.7371312573325668e-3,
            0.1442485726316185e-3,
            0.5888729740967575e-4,
            0.1175651343283149e-2,
            0.2386356198831331e-2,
            0.6238968252742796e-2,
            0.2849998395185769e-2,
            0.2850001604814231e-2,
        ]
    ),
    atol_ratio=1e-4,
    floor=0.0,
    source=_SOURCE.format("hires.f", "hires.F,v 1.2 2006/10/02"),
)


# ----------------------------------------------------------------------------------------
# ROBER: Robertson's chemical kinetics, 3 equations, to t = 1e11.
# ----------------------------------------------------------------------------------------


def _rober(xp, y):
    y1, y2, y3 = y[0], y[1], y[2]
    return xp.stack(
        [
            -0.04 * y1 + 1e4 * y2 * y3,
            0.04 * y1 - 1e4 * y2 * y3 - 3e7 * y2**2,
            3e7 * y2**2,
        ]
    )


def _rober_jac(t, y):
    del t
    return np.array(
        [
            [-0.04, 1e4 * y[2], 1e4 * y[1]],
            [0.04, -1e4 * y[2] - 6e7 * y[1], -1e4 * y[1]],
            [0.0, 6e7 * y[1], 0.0],
        ]
    )


ROBER = Problem(
    name="ROBER",
    description="Robertson's chemical reaction, 3 equations, t in [0, 1e11]",
    vector_field=lambda t, y, args: _rober(jnp, y),
    rhs=lambda t, y: _rober(np, y),
    jacobian=_rober_jac,
    y0=np.array([1.0, 0.0, 0.0]),
    t0=0.0,
    t1=1e11,
    reference=np.array([0.2083340149701255e-7, 0.8333360770334713e-13, 0.9999999791665050e0]),
    # y2 ends at 8e-14: atol must sit below it for y2 to be resolved at all.
    atol_ratio=1e-14,
    floor=0.0,
    source=_SOURCE.format("rober.f", "rober.F,v 1.2 2006/10/02"),
)


# ----------------------------------------------------------------------------------------
# VDPOL: van der Pol's equation, epsilon = 1e-6, over one relaxation phase (t in [0, 2]).
# ----------------------------------------------------------------------------------------

_VDPOL_EPS = 1e-6


def _vdpol(xp, y):
    return xp.stack([y[1], ((1.0 - y[0] ** 2) * y[1] - y[0]) / _VDPOL_EPS])


def _vdpol_jac(t, y):
    del t
    return np.array(
        [
            [0.0, 1.0],
            [(-2.0 * y[0] * y[1] - 1.0) / _VDPOL_EPS, (1.0 - y[0] ** 2) / _VDPOL_EPS],
        ]
    )


VDPOL = Problem(
    name="VDPOL",
    description="van der Pol, epsilon = 1e-6, 2 equations, t in [0, 2]",
    vector_field=lambda t, y, args: _vdpol(jnp, y),
    rhs=lambda t, y: _vdpol(np, y),
    jacobian=_vdpol_jac,
    y0=np.array([2.0, 0.0]),
    t0=0.0,
    t1=2.0,
    reference=np.array([0.1706167732170483e1, -0.8928097010247975e0]),
    atol_ratio=1.0,
    floor=0.0,
    source=_SOURCE.format("vdpol.f", "vdpol.F,v 1.2 2006/10/02"),
)


# ----------------------------------------------------------------------------------------
# OREGO: the Oregonator (Belousov-Zhabotinskii reaction), 3 equations, t in [0, 360].
# ----------------------------------------------------------------------------------------


def _orego(xp, y):
    y1, y2, y3 = y[0], y[1], y[2]
    return xp.stack(
        [
            77.27 * (y2 + y1 * (1.0 - 8.375e-6 * y1 - y2)),
            (y3 - (1.0 + y1) * y2) / 77.27,
            0.161 * (y1 - y3),
        ]
    )


def _orego_jac(t, y):
    del t
    return np.array(
        [
            [77.27 * (1.0 - 2.0 * 8.375e-6 * y[0] - y[1]), 77.27 * (1.0 - y[0]), 0.0],
            [-y[1] / 77.27, -(1.0 + y[0]) / 77.27, 1.0 / 77.27],
            [0.161, 0.0, -0.161],
        ]
    )


OREGO = Problem(
    name="OREGO",
    description="Oregonator (Belousov-Zhabotinskii reaction), 3 equations, t in [0, 360]",
    vector_field=lambda t, y, args: _orego(jnp, y),
    rhs=lambda t, y: _orego(np, y),
    jacobian=_orego_jac,
    y0=np.array([1.0, 2.0, 3.0]),
    t0=0.0,
    t1=360.0,
    reference=np.array([0.1000814870318523e1, 0.1228178521549917e4, 0.1320554942846706e3]),
    atol_ratio=1.0,
    floor=0.0,
    source=_SOURCE.format("orego.f", "orego.F,v 1.4 2006/10/06"),
)


# ----------------------------------------------------------------------------------------
# E5: chemical pyrolysis (stiff DETEST E5, Enright, Hull & Lindberg 1975), 4 equations,
# to t = 1e13. Badly scaled: y1 falls from 1.76e-3 to 1e-290 while y2..y4 stay below 1e-17;
# the ODE keeps y2 - y3 - y4 constant (= 0) exactly, as f3 = f2 - f4.
# ----------------------------------------------------------------------------------------

_E5_A, _E5_B, _E5_CM, _E5_C = 7.89e-10, 1.1e7, 1.13e9, 1.13e3


def _e5(xp, y):
    y1, y2, y3, y4 = y[0], y[1], y[2], y[3]
    prod1 = _E5_A * y1
    prod2 = _E5_B * y1 * y3
    prod3 = _E5_CM * y2 * y3
    prod4 = _E5_C * y4
    f2 = prod1 - prod3
    f4 = prod2 - prod4
    return xp.stack([-prod1 - prod2, f2, f2 - f4, f4])


def _e5_jac(t, y):
    del t
    a, b, cm, c = _E5_A, _E5_B, _E5_CM, _E5_C
    return np.array(
        [
            [-a - b * y[2], 0.0, -b * y[0], 0.0],
            [a, -cm * y[2], -cm * y[1], 0.0],
            [a - b * y[2], -cm * y[2], -b * y[0] - cm * y[1], c],
            [b * y[2], 0.0, b * y[0], -c],
        ]
    )


E5 = Problem(
    name="E5",
    description="chemical pyrolysis (stiff DETEST E5), 4 equations, t in [0, 1e13]",
    vector_field=lambda t, y, args: _e5(jnp, y),
    rhs=lambda t, y: _e5(np, y),
    jacobian=_e5_jac,
    y0=np.array([1.76e-3, 0.0, 0.0, 0.0]),
    t0=0.0,
    t1=1e13,
    # The reference's exponents are e-23 (solut: 0.8867655517642120D-022 = 8.87e-23), not
    # e-22. y1 = 1.2e-290 and y4 = 0 are scored in absolute terms against 1e-30.
    reference=np.array(
        [0.1152903278711829e-290, 0.8867655517642120e-22, 0.8854814626268838e-22, 0.0]
    ),
    atol_ratio=1e-20,
    floor=1e-30,
    source=_SOURCE.format("e5.f", "e5.F,v 1.3 2006/10/03"),
)

#: All shipped problems by name.
PROBLEMS = {p.name: p for p in (HIRES, ROBER, VDPOL, OREGO, E5)}
