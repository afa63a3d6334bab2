"""From resolved key values to a `Model`: one traceable function for one run or a batch.

`build_model` takes the primary numeric keys (derived ones already resolved) as arrays
and constructs the model's modules; it is pure and traceable, so a batch of members is
``jax.vmap(build_model, in_axes=(None, 0))(structure, values)``: one trace for any number
of members, instead of one configuration load each.
"""

import dataclasses

from .._control import OpenLoop, PDTracking
from .._dynamics import Damping, Model
from .._plan import Plan
from .._regolith import (
    PROJECTIONS,
    ConstantProfile,
    LayeredProfile,
    LinearProfile,
    Regolith,
    TabulatedProfile,
)
from .._robot import Robot

#: The profile class of each ``soil.model``.
PROFILES = {
    "constant": ConstantProfile,
    "layered": LayeredProfile,
    "linear": LinearProfile,
    "table": TabulatedProfile,
}


def soil_model_of(profile) -> str:
    """The ``soil.model`` name of a profile (its class name if it is not one of them)."""
    return next((k for k, v in PROFILES.items() if isinstance(profile, v)), type(profile).__name__)


@dataclasses.dataclass(frozen=True)
class Structure:
    """What a configuration fixes about the compiled program (the structural keys).

    Members of one sweep share it; a new value of any numeric key does not change it.
    """

    soil_model: str
    projection: str
    memory: str
    tracking: bool
    actuation: str
    method: str
    max_steps: int

    @property
    def mode(self) -> str:
        return "tracking" if self.tracking else "drive"


def build_model(structure: Structure, v: dict) -> Model:
    """The `Model` of resolved values ``v`` (dotted primary keys -> arrays), traceable."""
    robot = Robot(
        mass=v["robot.mass"],
        length=v["robot.length"],
        diameter=v["robot.diameter"],
        lateral_arm=v["robot.lateral_arm"],
        a_over_b=v["robot.a_over_b"],
    )
    soil = structure.soil_model
    if soil == "linear":
        args = (v["soil.slope_axial"], v["soil.slope_lateral"])
    elif soil == "layered":
        args = (v["soil.interfaces"], v["soil.k1"], v["soil.k2"], v["soil.transition_width"])
    elif soil == "table":
        args = (v["soil.depth"], v["soil.k1"], v["soil.k2"])
    else:
        args = (v["soil.k1"], v["soil.k2"])
    profile = PROFILES[soil](*args)
    regolith = Regolith(
        profile=profile,
        projection=PROJECTIONS[structure.projection](),
        memory=structure.memory,
        friction=v["soil.friction"],
        density=v["soil.density"],
        gravity=v["gravity"],
    )
    damping = Damping(cx=v["damping.cx"], cy=v["damping.cy"], ctheta=v["damping.ctheta"])
    if structure.tracking:
        plan = Plan.dogleg(
            v["plan.kickoff_depth"],
            v["plan.radius"],
            v["plan.angle_deg"],
            v["plan.total_depth"],
            v["plan.speed"],
        )
        driver = PDTracking(
            plan=plan, kp=v["control.kp"], kd=v["control.kd"], actuation=structure.actuation
        )
    else:
        driver = OpenLoop(
            thrust=v["drive.thrust"], lateral=v["drive.lateral"], torque=v["drive.torque"]
        )
    return Model(robot=robot, regolith=regolith, damping=damping, driver=driver)
