"""How the robot is driven: open-loop forces, or PD tracking of a plan (Eqs. 23-24)."""

import abc
from typing import Literal

import equinox as eqx
import jax.numpy as jnp

from ._custom_types import Array, StateVector
from ._misc import as_float, is_concrete, rotate_to_body
from ._plan import Plan
from ._robot import Robot

Actuation = Literal["independent", "lateral"]
#: Which side of a jump time a driver's forces take there: ``"left"`` (the new segment
#: from its start time on, as a user evaluating the plan expects) or ``"right"`` (the
#: old segment up to and including the jump: what the solver needs, see `Plan.state`).
Closed = Literal["left", "right"]

#: Table 2 gains: axial, lateral (kg/s^2), torsional (kg m^2/s^2).
TABLE2_KP = (1e3, 8e3, 1e4)
#: Table 2 gains: axial, lateral (kg/s), torsional (kg m^2/s).
TABLE2_KD = (100.0, 100.0, 1e4)


class AbstractDriver(eqx.Module):
    """What produces the actuator forces ``(P, F, M_act)`` at each instant."""

    @abc.abstractmethod
    def forces(
        self, t: Array, z: StateVector, robot: Robot, closed: Closed = "left"
    ) -> tuple[Array, Array, Array]:
        """Axial thrust ``P`` (N), lateral force ``F`` (N), torque ``M_act`` (N m).

        ``closed`` says which value the forces take exactly at a jump time."""

    def jump_times(self) -> Array | None:
        """Times where the forces change discontinuously (the solver steps onto them)."""
        return None

    def prepare(self) -> "AbstractDriver":
        """This driver with whatever is constant during a run precomputed (see
        `Plan.prepare`); the same forces, cheaper to evaluate."""
        return self


class OpenLoop(AbstractDriver):
    """Constant open-loop drive (Sections 3, 4.1): ``M_act = F l_F + tau``.

    **Arguments:**

    - `thrust`: axial thrust ``P``, N.
    - `lateral`: lateral force ``F``, N, acting at the arm ``l_F``.
    - `torque`: pure torque ``tau``, N m (Case II applies it alone).
    """

    thrust: Array = eqx.field(converter=as_float, default=0.0)
    lateral: Array = eqx.field(converter=as_float, default=0.0)
    torque: Array = eqx.field(converter=as_float, default=0.0)

    def forces(self, t, z, robot, closed="left"):
        del closed
        return self.thrust, self.lateral, self.lateral * robot.lateral_arm + self.torque


class PDTracking(AbstractDriver):
    """PD tracking of a planned path, errors in body axes (Eqs. 23-24; docs/model.md section 5).

    ``e = (T^T (r_d - r), theta_d - theta)``, ``edot = (T^T (rdot_d - rdot),
    thetadot_d - thetadot)`` and ``Q = K_P e + K_D edot`` element-wise.

    - ``actuation="independent"`` (Eq. 24 as written): ``(P, F, M_act) = Q``.
    - ``actuation="lateral"`` (the pads' single lateral force, Eq. 9's ``Q_2 = F``,
      ``Q_3 = F l_F``): ``F = Q_2 + Q_3 / l_F``, ``M_act = F l_F``, ``P = Q_1``.

    **Arguments:**

    - `plan`: the `Plan` to follow.
    - `kp`: ``K_P``, shape ``(3,)`` (default Table 2).
    - `kd`: ``K_D``, shape ``(3,)`` (default Table 2).
    - `actuation`: static, as above.
    """

    plan: Plan = eqx.field(default_factory=Plan.dogleg)
    kp: Array = eqx.field(converter=as_float, default=TABLE2_KP)
    kd: Array = eqx.field(converter=as_float, default=TABLE2_KD)
    actuation: Actuation = eqx.field(static=True, default="independent")

    def __check_init__(self):
        if self.actuation not in ("independent", "lateral"):
            raise ValueError(
                f"PDTracking.actuation must be 'independent' or 'lateral', got {self.actuation!r}"
            )
        for name in ("kp", "kd"):
            value = getattr(self, name)
            if value.shape != (3,):
                raise ValueError(
                    f"PDTracking.{name} must have 3 components, got shape {value.shape}"
                )
            if is_concrete(value) and not bool(jnp.all(value >= 0)):
                raise ValueError(f"PDTracking.{name} must be >= 0, got {value}")

    def errors(self, t: Array, z: StateVector, closed: Closed = "left") -> tuple[Array, Array]:
        """Body-axis tracking errors ``e`` and ``edot``, each shape ``(3,)``."""
        q_d, qdot_d = self.plan.state(t, closed)
        x, y, th, vx, vy, om = z[0], z[1], z[2], z[3], z[4], z[5]
        ex, ey = rotate_to_body(th, q_d[0] - x, q_d[1] - y)
        evx, evy = rotate_to_body(th, qdot_d[0] - vx, qdot_d[1] - vy)
        return jnp.stack([ex, ey, q_d[2] - th]), jnp.stack([evx, evy, qdot_d[2] - om])

    def forces(self, t, z, robot, closed="left"):
        e, edot = self.errors(t, z, closed)
        q = self.kp * e + self.kd * edot
        if self.actuation == "independent":
            return q[0], q[1], q[2]
        lateral = q[1] + q[2] / robot.lateral_arm
        return q[0], lateral, lateral * robot.lateral_arm

    def prepare(self):
        return eqx.tree_at(lambda d: d.plan, self, self.plan.prepare())

    def jump_times(self):
        """The plan's segment changes and its end, where ``qdot_d`` jumps."""
        plan = self.plan
        return jnp.concatenate([plan.segment_times, plan.duration[None]])
