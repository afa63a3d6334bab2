"""Derived outputs of a run (docs/model.md section 7) and the scales of Section 2.4."""

import equinox as eqx
import jax
import jax.numpy as jnp

from ._control import PDTracking
from ._custom_types import Array
from ._dynamics import STATE_NAMES, Model
from ._misc import rotate_to_body
from ._simulate import Solution

#: ``F/P`` and ``F_M/P`` are reported as NaN where ``|P|`` is below this, N: the ratio is
#: undefined without thrust, and NaN (never inf) marks it.
P_THRESHOLD = 1e-9

#: The trajectory columns (docs/model.md section 7), in order; `outputs` returns these and more.
TRAJECTORY_COLUMNS = (
    "t", "x", "y", "theta", "vx", "vy", "omega", "x_ref", "y_ref", "theta_ref",
    "P", "F", "M", "F_M", "F_over_P", "FM_over_P", "Rc_over_R", "power", "work",
)  # fmt: skip

#: Extra columns: body-axis errors (m, m, rad), distance from the planned point (m),
#: planned and nearest arc length (m), soil reaction (N, N, N m), damping dissipation (J),
#: effective stiffnesses (N/m).
EXTRA_COLUMNS = (
    "e_axial", "e_lateral", "e_theta", "tracking_error", "s_ref", "s_nearest",
    "Nx", "Ny", "Ntheta", "dissipation", "k1e", "k2e",
)  # fmt: skip

#: The columns of `TRAJECTORY_COLUMNS` and `EXTRA_COLUMNS` that only a tracking run has
#: (NaN in an open-loop run: there is no plan to compare with).
TRACKING_ONLY_COLUMNS = (
    "x_ref", "y_ref", "theta_ref", "e_axial", "e_lateral", "e_theta", "tracking_error",
    "s_ref", "s_nearest", "Rc_over_R",
)  # fmt: skip

UNITS = {
    "t": "s", "x": "m", "y": "m", "theta": "rad", "vx": "m/s", "vy": "m/s",
    "omega": "rad/s", "x_ref": "m", "y_ref": "m", "theta_ref": "rad", "P": "N",
    "F": "N", "M": "N m", "F_M": "N", "F_over_P": "1", "FM_over_P": "1",
    "Rc_over_R": "1", "power": "W", "work": "J", "e_axial": "m", "e_lateral": "m",
    "e_theta": "rad", "tracking_error": "m", "s_ref": "m", "s_nearest": "m", "Nx": "N",
    "Ny": "N", "Ntheta": "N m", "dissipation": "J", "k1e": "N/m", "k2e": "N/m",
}  # fmt: skip


def _ratio(num: Array, den: Array) -> Array:
    """``num/den``, NaN where ``|den| < P_THRESHOLD``; the denominator is made safe first."""
    small = jnp.abs(den) < P_THRESHOLD
    return jnp.where(small, jnp.nan, num / jnp.where(small, 1.0, den))


def borehole_ratio(model: Model, theta: Array, theta_path: Array) -> Array:
    """``R_c/R = |cos dtheta| + (L_B / 2R) |sin dtheta|`` (docs/model.md section 7)."""
    robot = model.robot
    d = theta - theta_path
    return jnp.abs(jnp.cos(d)) + robot.length / robot.diameter * jnp.abs(jnp.sin(d))


def _point_outputs(model: Model, t: Array, z: Array) -> dict[str, Array]:
    robot = model.robot
    out = {name: z[i] for i, name in enumerate(STATE_NAMES)}
    x, y, th, vx, vy, om = (out[n] for n in ("x", "y", "theta", "vx", "vy", "omega"))
    p, f, m_act = model.driver.forces(t, z, robot)
    vbx, vby = rotate_to_body(th, vx, vy)
    nx, ny, nth = model.soil_reaction(z)
    k1e, k2e = model.regolith.effective(x, th)
    f_m = m_act / robot.lateral_arm
    out.update(
        t=t,
        P=p,
        F=f,
        M=m_act,
        F_M=f_m,
        F_over_P=_ratio(f, p),
        FM_over_P=_ratio(f_m, p),
        power=p * vbx + f * vby + m_act * om,
        Nx=nx,
        Ny=ny,
        Ntheta=nth,
        k1e=k1e,
        k2e=k2e,
    )
    driver = model.driver
    if isinstance(driver, PDTracking):
        plan = driver.plan
        q_d, _ = plan.state(t)
        e, _ = driver.errors(t, z)
        s_star, _, th_star = plan.nearest(x, y)
        out.update(
            x_ref=q_d[0],
            y_ref=q_d[1],
            theta_ref=q_d[2],
            e_axial=e[0],
            e_lateral=e[1],
            e_theta=e[2],
            tracking_error=jnp.hypot(q_d[0] - x, q_d[1] - y),
            s_ref=plan.arc_length(t),
            s_nearest=s_star,
            Rc_over_R=borehole_ratio(model, th, th_star),
        )
    else:
        nan = jnp.full_like(x, jnp.nan)
        for name in TRACKING_ONLY_COLUMNS:
            out[name] = nan
    return out


@eqx.filter_jit
def outputs(model: Model, solution: Solution) -> dict[str, Array]:
    """Every saved quantity of a run (docs/model.md section 7), by column name.

    Keys: `TRAJECTORY_COLUMNS` and `EXTRA_COLUMNS` (units in `UNITS`). Open-loop runs
    have NaN in the plan-related columns (``*_ref``, errors, ``Rc_over_R``).
    """
    return jax.vmap(_point_outputs, in_axes=(None, 0, 0))(model, solution.ts, solution.ys)


class Scales(eqx.Module):
    """Characteristic scales of Section 2.4 (Eqs. 19-22), from reference stiffnesses.

    The reference stiffness is the profile's `reference_stiffness`: the constant values,
    the top layer of a layered soil, and the value one body length deep for linear and
    tabulated soils (whose surface value may be 0).
    """

    k1: Array  # N/m
    k2: Array  # N/m
    g_r: Array  # N m/rad, torsional stiffness at the reference, theta = 0 (Eq. 18)
    t1: Array  # s, 2 pi sqrt(m/k1) (Eq. 20)
    t2: Array  # s, 2 pi sqrt(m/k2) (Eq. 21)
    t_r: Array  # s, sqrt(J_0/G_r) (Eq. 22, as published)
    v1: Array  # m/s, L_B/t1
    v2: Array  # m/s, L_B/t2
    friction_stiffness: Array  # N/m, k_f


def scales(model: Model) -> Scales:
    """The `Scales` of a model. ``xbar = x/L_B``, ``Pbar = P/(k1 L_B)``,
    ``Mbar = F l_F / G_r``."""
    robot = model.robot
    k1, k2 = model.regolith.profile.reference_stiffness(robot.length)
    k1e, k2e = model.regolith.projection(k1, k2, jnp.zeros_like(k1))
    g_r = robot.lever_integral * k2e
    t1 = 2 * jnp.pi * jnp.sqrt(robot.mass / k1)
    t2 = 2 * jnp.pi * jnp.sqrt(robot.mass / k2)
    return Scales(
        k1=k1,
        k2=k2,
        g_r=g_r,
        t1=t1,
        t2=t2,
        t_r=jnp.sqrt(robot.inertia / g_r),
        v1=robot.length / t1,
        v2=robot.length / t2,
        friction_stiffness=model.friction_stiffness,
    )
