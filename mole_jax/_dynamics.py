"""The equations of motion (Eq. 10 in the inertial frame; docs/model.md sections 4-5)."""

import equinox as eqx
import jax.numpy as jnp

from ._control import AbstractDriver, PDTracking
from ._custom_types import Array, StateVector
from ._misc import as_float, is_concrete, rotate_to_body, rotate_to_global
from ._regolith import Regolith
from ._robot import Robot

#: Names of the integrated state's components, in order.
STATE_NAMES = (
    "x",  # m, depth of S
    "y",  # m, horizontal position of S
    "theta",  # rad, inclination from the vertical
    "vx",  # m/s
    "vy",  # m/s
    "omega",  # rad/s
    "Nx",  # N, axial soil reaction (incremental memory; 0 for total)
    "Ny",  # N, lateral soil reaction
    "Ntheta",  # N m, torsional soil reaction
    "work",  # J, actuator work, integral of P v_bx + F v_by + M_act omega
    "dissipation",  # J, energy taken by the numerical damping
)
N_STATE = len(STATE_NAMES)
#: Where the incremental memory keeps the soil reaction ``(N_x, N_y, N_theta)`` in the state.
_REACTION = tuple(STATE_NAMES.index(n) for n in ("Nx", "Ny", "Ntheta"))


class Damping(eqx.Module):
    """The paper's numerical damping along the body axes (Section 3.1).

    Force ``-(C_x v_bx, C_y v_by)`` on ``S`` and torque ``-C_theta thetadot``.

    **Arguments:**

    - `cx`: ``C_x``, kg/s (default 10).
    - `cy`: ``C_y``, kg/s (default: equal to `cx`; the paper does not state it).
    - `ctheta`: ``C_theta``, kg m^2/s (default 100).
    """

    cx: Array = eqx.field(converter=as_float)
    cy: Array = eqx.field(converter=as_float)
    ctheta: Array = eqx.field(converter=as_float)

    def __init__(self, cx=10.0, cy=None, ctheta=100.0):
        self.cx = cx
        self.cy = cx if cy is None else cy
        self.ctheta = ctheta

    def __check_init__(self):
        for name in ("cx", "cy", "ctheta"):
            value = getattr(self, name)
            if is_concrete(value) and not bool(value >= 0):
                raise ValueError(f"Damping.{name} must be >= 0, got {value}")


class Model(eqx.Module):
    """A complete run: robot, regolith, damping and driver. A pytree of arrays.

    Every float field is data: change it, ``vmap`` over it or differentiate with respect
    to it without recompiling. Structure (soil memory, projection, profile type, driver
    type, actuation, number of plan segments or layers) is static.
    """

    robot: Robot = eqx.field(default_factory=Robot)
    regolith: Regolith = eqx.field(default_factory=Regolith)
    damping: Damping = eqx.field(default_factory=Damping)
    driver: AbstractDriver = eqx.field(default_factory=PDTracking)

    @property
    def friction_stiffness(self) -> Array:
        """``k_f = mu rho g pi R L_B``, N/m (Eq. 9)."""
        return self.regolith.friction_stiffness(self.robot.radius, self.robot.length)

    def prepare(self) -> "Model":
        """The same model with the plan's per-segment data precomputed
        (`AbstractDriver.prepare`): `mole_jax.solve` integrates this one."""
        return eqx.tree_at(lambda m: m.driver, self, self.driver.prepare())

    def initial_state(self) -> StateVector:
        """At rest at depth 0, vertical, soil unloaded."""
        return jnp.zeros(N_STATE, dtype=self.robot.mass.dtype)

    def soil_reaction(self, z: StateVector) -> tuple[Array, Array, Array]:
        """``(N_x, N_y, N_theta)`` in body axes (docs/model.md section 4), N and N m."""
        if self.regolith.memory == "incremental":
            return tuple(z[i] for i in _REACTION)
        x, y, th = z[0], z[1], z[2]
        k1e, k2e = self.regolith.effective(x, th)
        # Deflection from the anchor at the start configuration r0 = 0, theta0 = 0.
        sx, sy = rotate_to_body(th, x, y)
        g_re = self.robot.lever_integral * k2e
        return (k1e + self.friction_stiffness) * sx, k2e * sy, g_re * th

    def vector_field(self, t: Array, z: StateVector, args=None) -> StateVector:
        """``dz/dt`` (Eq. 10 rotated to the inertial frame, Eq. 18, Eq. 9).

        ``m rddot = T(theta) [P - N_x - C_x v_bx, F - N_y - C_y v_by]``,
        ``J_0 thetaddot = M_act - N_theta - C_theta thetadot``.
        """
        robot, damp = self.robot, self.damping
        x, th, vx, vy, om = z[0], z[2], z[3], z[4], z[5]
        vbx, vby = rotate_to_body(th, vx, vy)
        p, f, m_act = self.driver.forces(t, z, robot, closed="right")
        nx, ny, nth = self.soil_reaction(z)
        fbx = p - nx - damp.cx * vbx
        fby = f - ny - damp.cy * vby
        fx, fy = rotate_to_global(th, fbx, fby)
        alpha = (m_act - nth - damp.ctheta * om) / robot.inertia
        if self.regolith.memory == "incremental":
            k1e, k2e = self.regolith.effective(x, th)
            g_re = robot.lever_integral * k2e
            dn = ((k1e + self.friction_stiffness) * vbx, k2e * vby, g_re * om)
        else:
            zero = jnp.zeros_like(x)
            dn = (zero, zero, zero)
        power = p * vbx + f * vby + m_act * om
        dissipation = damp.cx * vbx**2 + damp.cy * vby**2 + damp.ctheta * om**2
        return jnp.stack(
            [vx, vy, om, fx / robot.mass, fy / robot.mass, alpha, *dn, power, dissipation]
        )

    def stored_energy(self, z: StateVector) -> Array:
        """Kinetic plus soil-spring energy, J, for uniform soil at ``theta = 0``.

        Used by the work-energy invariant: with constant stiffness and no rotation,
        ``work = stored_energy + dissipation``.
        """
        robot = self.robot
        k1e, k2e = self.regolith.effective(z[0], z[2])
        nx, ny, _ = self.soil_reaction(z)
        kinetic = 0.5 * robot.mass * (z[3] ** 2 + z[4] ** 2) + 0.5 * robot.inertia * z[5] ** 2
        springs = 0.5 * nx**2 / (k1e + self.friction_stiffness) + 0.5 * ny**2 / k2e
        return kinetic + springs
