"""The registry of configuration keys: the one place that knows each key's facts.

Every key of a run configuration is one `Key` in `KEYS`: its dotted name, unit, default,
bounds or allowed values, whether it is structural (changes the compiled program: one
sweep per value) or numeric (data: a new value reuses the compiled solve), whether it
can be swept and fitted, which leaf of `mole_jax.Model` it sets, and, for a derived key
(``plan.dls``, ``soil.k2_over_k1``, ``drive.thrust_bar``, ...), which key it stands for.
Loading (`load_run`), sweeps, calibration, ``mole-jax config``, ``--help`` and
``docs/configuration.md`` all read this table; nothing else spells these facts.

The registry is one table module rather than field metadata on the `eqx.Module`s because
keys and model leaves are not one-to-one: the five plan keys build a `Plan`'s segment
lengths and curvatures, ``drive.thrust_bar`` needs the soil's reference stiffness, the
solver keys are not in the model at all, and ``soil.k1`` is a number or a list depending
on ``soil.model``.
"""

import dataclasses
import inspect
import math
import typing
from collections.abc import Callable
from typing import Any, Literal

import diffrax

from .._control import Actuation, OpenLoop, PDTracking
from .._dynamics import Damping
from .._plan import Plan
from .._regolith import (
    GRAVITY,
    PROJECTIONS,
    ConstantProfile,
    LayeredProfile,
    LinearProfile,
    Memory,
    Regolith,
)
from .._robot import Robot
from .._rosenbrock import Rodas4P, Rodas4P2, Ros3
from .._simulate import ADJOINTS, SolverConfig

Kind = Literal["number", "integer", "numbers", "choice", "string", "gravity"]

SOIL_MODELS: tuple[str, ...] = ("constant", "layered", "linear", "table")
#: Solvers selectable by ``solver.method``. Implicit ones suit the stiff PD system.
SOLVERS: dict[str, type[diffrax.AbstractSolver]] = {
    "rodas4p2": Rodas4P2,
    "rodas4p": Rodas4P,
    "ros3": Ros3,
    "kvaerno3": diffrax.Kvaerno3,
    "kvaerno4": diffrax.Kvaerno4,
    "kvaerno5": diffrax.Kvaerno5,
    "implicit_euler": diffrax.ImplicitEuler,
    "tsit5": diffrax.Tsit5,
    "dopri5": diffrax.Dopri5,
    "dopri8": diffrax.Dopri8,
}
#: Saved-time budget of one run (``duration / save_interval``).
MAX_SAVED_TIMES = 2_000_000
#: The default output interval is ``t1/10``, but never more than this many intervals per
#: run: a Table 2 run (5,003 s, t1 = 2 s) would otherwise write 25,182 rows.
DEFAULT_MAX_SAVE_INTERVALS = 1000


@dataclasses.dataclass(frozen=True)
class Interval:
    """Allowed values ``lo (<|<=) v (<|<=) hi``."""

    lo: float = -math.inf
    hi: float = math.inf
    lo_open: bool = False
    hi_open: bool = False

    def contains(self, v):
        """Elementwise membership (works on NumPy arrays)."""
        lo_ok = (v > self.lo) if self.lo_open else (v >= self.lo)
        hi_ok = (v < self.hi) if self.hi_open else (v <= self.hi)
        return lo_ok & hi_ok

    def describe(self) -> str:
        parts = []
        if self.lo > -math.inf:
            parts.append(f"{'>' if self.lo_open else '>='} {self.lo:g}")
        if self.hi < math.inf:
            parts.append(f"{'<' if self.hi_open else '<='} {self.hi:g}")
        if len(parts) == 2 and self.lo_open and self.hi_open:
            return f"in ({self.lo:g}, {self.hi:g})"
        return " and ".join(parts) or "any finite number"


ANY = Interval()
POSITIVE = Interval(lo=0.0, lo_open=True)
NONNEGATIVE = Interval(lo=0.0)


@dataclasses.dataclass(frozen=True)
class Key:
    """The facts about one configuration key.

    - `name`: dotted, ``table.key`` (``gravity`` and ``name`` are top-level).
    - `unit`: SI unit (``"1"`` for a ratio, ``""`` for a name).
    - `meaning`: one line for users, with the paper's equation where there is one.
    - `kind`: ``number``, ``integer``, ``numbers`` (a list), ``choice``, ``string``, or
      ``gravity`` (a name from `mole_jax.GRAVITY` or a number).
    - `default`: the value used when absent (None: no value, see `default_rule`).
    - `default_rule`: words for a default computed from other keys (``"damping.cx"``).
    - `bounds`: allowed numbers; `choices`: allowed names; `length`: a list's length
      (an int, ``"layers"``: one per layer, ``"depths"``: one per ``soil.depth``).
    - `soil_models`: the soil models it belongs to (None: all); `mode`: ``"drive"``
      (open loop) or ``"tracking"`` keys only, None: both.
    - `structural`: changes the compiled program (a soil model, a solver): it cannot be
      swept or fitted, only set.
    - `not_sweepable`: why it cannot be swept (None: it can).
    - `fittable`: whether `mole_jax.calibrate` can fit it (its `leaf` is then the
      model leaf fitted); `not_fittable`: why not.
    - `leaf`: the `Model` leaf the key sets, as ``model -> array`` (None: the key acts
      through a derived quantity, e.g. the plan's segments, or is not in the model).
    - `alternative_of`: for a derived key, the key(s) it stands for: give one or the
      other (sweeping it replaces its alternative in the base).
    - `example`: a value for documentation where there is no default.
    """

    name: str
    unit: str
    meaning: str
    kind: Kind = "number"
    default: Any = None
    default_rule: str | None = None
    bounds: Interval = ANY
    choices: tuple[str, ...] | None = None
    length: int | str | None = None
    soil_models: tuple[str, ...] | None = None
    mode: Literal["drive", "tracking"] | None = None
    structural: bool = False
    not_sweepable: str | None = None
    fittable: bool = False
    not_fittable: str | None = None
    leaf: Callable[[Any], Any] | None = None
    alternative_of: tuple[str, ...] = ()
    example: Any = None
    not_designable: str | None = None

    @property
    def table(self) -> str | None:
        return self.name.split(".", 1)[0] if "." in self.name else None

    @property
    def short(self) -> str:
        return self.name.split(".", 1)[-1]

    @property
    def sweepable(self) -> bool:
        return self.not_sweepable is None

    @property
    def why_not_designable(self) -> str | None:
        """Why `mole_jax.design` cannot take the key as a variable (None: it can). Any
        numeric key that builds the model is designable, known inputs included (a thrust,
        a plan's speed); structural, derived and numerical keys are not."""
        if self.not_designable is not None:
            return self.not_designable
        if self.structural:
            return self.not_sweepable or "it changes the model's structure"
        if self.alternative_of:
            return f"a derived key: design {' or '.join(self.alternative_of)} instead"
        if self.table == "solver":
            return "it is a numerical setting"
        if self.kind not in ("number", "numbers", "gravity"):
            return "it is not a number"
        return None

    @property
    def designable(self) -> bool:
        return self.why_not_designable is None

    def applies(self, soil_model: str | None = None, mode: str | None = None) -> bool:
        """Whether the key belongs to a configuration of this soil model and mode."""
        if soil_model is not None and self.soil_models is not None:
            if soil_model not in self.soil_models:
                return False
        return mode is None or self.mode is None or self.mode == mode

    def is_list(self, soil_model: str | None = None) -> bool:
        """Whether its value is a list (``soil.k1`` is one in layered and table soils)."""
        if self.kind == "numbers":
            return True
        return self.name in ("soil.k1", "soil.k2") and soil_model in ("layered", "table")

    def allowed(self) -> str:
        """The allowed values, in words."""
        if self.kind == "choice":
            return " | ".join(repr(c) for c in self.choices)
        if self.kind == "gravity":
            return " | ".join(repr(g) for g in GRAVITY) + " | a number " + self.bounds.describe()
        if self.kind == "string":
            return "a string"
        if self.kind == "integer":
            return "an integer " + self.bounds.describe()
        text = self.bounds.describe()
        if self.kind == "numbers" or self.name in ("soil.k1", "soil.k2"):
            n = {3: "3 numbers", "layers": "one per layer", "depths": "one per depth"}
            return f"{text} (list: {n.get(self.length, 'numbers')})" if self.length else text
        return text


def _default(obj, name: str):
    """The default the code itself gives a field or argument: the registry reads the
    constructors' defaults rather than repeating them."""
    value = inspect.signature(obj).parameters[name].default
    fields = getattr(obj, "__dataclass_fields__", {})
    if name in fields and fields[name].default_factory is not dataclasses.MISSING:
        value = fields[name].default_factory()
    return list(value) if isinstance(value, tuple) else value


def _solver_name(cls) -> str:
    return next(k for k, v in SOLVERS.items() if v is cls)


_STRUCTURE = "it changes the model's structure; run one sweep per value"
_SOIL_K = ("constant", "layered", "table")


def _k(name: str):
    """A leaf accessor by attribute path from the model, e.g. ``"damping.cx"``."""
    path = name.split(".")

    def leaf(model):
        obj = model
        for attr in path:
            obj = getattr(obj, attr)
        return obj

    leaf.__doc__ = f"model.{name}"
    return leaf


#: Every configuration key, in the order of ``mole-jax config`` and the docs.
KEYS: tuple[Key, ...] = (
    Key("name", "", "names the run in messages and outputs", kind="string",
        default_rule="the file's name", not_sweepable="it names the run"),
    Key("gravity", "m/s^2", "the planet's gravity g; the skin friction grows with it (Eq. 9)",
        kind="gravity", default="moon", bounds=NONNEGATIVE, fittable=True,
        leaf=_k("regolith.gravity")),
    # [robot]: Table 1
    Key("robot.mass", "kg", "m, the rod's mass", default=_default(Robot, "mass"), bounds=POSITIVE,
        fittable=True, leaf=_k("robot.mass")),
    Key("robot.length", "m", "L_B, the rod's length", default=_default(Robot, "length"),
        bounds=POSITIVE,
        not_fittable="it is the length unit of the plan and the scales",
        leaf=_k("robot.length")),
    Key("robot.diameter", "m", "2R, the rod's diameter", default=_default(Robot, "diameter"),
        bounds=POSITIVE,
        fittable=True, leaf=_k("robot.diameter")),
    Key("robot.lateral_arm", "m", "l_F, arm of the lateral thrust about the rotation centre S",
        default=_default(Robot, "lateral_arm"), bounds=POSITIVE, fittable=True,
        leaf=_k("robot.lateral_arm")),
    Key("robot.a_over_b", "1", "a/b, where S sits: a from the front end, b from the rear",
        default=_default(Robot, "a_over_b"), bounds=POSITIVE, fittable=True,
        leaf=_k("robot.a_over_b")),
    # [soil]: Sections 2.3, 4.4
    Key("soil.model", "", "the stiffness profile k1(x), k2(x) (Eqs. 12, 13, 25)",
        kind="choice", default="constant", choices=SOIL_MODELS, structural=True,
        not_sweepable=_STRUCTURE),
    Key("soil.k1", "N/m", "k1, axial stiffness (layered: one per layer; table: one per depth)",
        default=_default(ConstantProfile, "k1"), bounds=NONNEGATIVE, soil_models=_SOIL_K,
        fittable=True,
        leaf=_k("regolith.profile.k1"), example=[1.0, 100.0, 1.0]),
    Key("soil.k2", "N/m", "k2, lateral stiffness (layered: one per layer; table: one per depth)",
        default=_default(ConstantProfile, "k2"), bounds=NONNEGATIVE, soil_models=_SOIL_K,
        fittable=True,
        leaf=_k("regolith.profile.k2"), example=[0.5, 50.0, 0.5]),
    Key("soil.interfaces", "m", "depths of the layer interfaces d_1 < d_2 < ... (Eq. 12)",
        kind="numbers", bounds=ANY, soil_models=("layered",), example=[2.0, 7.3],
        not_fittable="interface depths must stay ordered", leaf=_k("regolith.profile.interfaces"),
        not_designable="interface depths must stay ordered"),
    Key("soil.transition_width", "m",
        "w, logistic blend of neighbouring layers (0: the sharp step of Eq. 12)",
        default=_default(LayeredProfile, "transition_width"), bounds=NONNEGATIVE,
        soil_models=("layered",),
        not_fittable="it may be 0 (sharp layers)", leaf=_k("regolith.profile.transition_width"),
        not_designable="it may be 0 (sharp layers)"),
    Key("soil.depth", "m", "depths of a tabulated profile, increasing (at least 2)",
        kind="numbers", soil_models=("table",), example=[0.0, 5.0, 10.0],
        not_fittable="tabulated depths must stay ordered", leaf=_k("regolith.profile.depth"),
        not_designable="tabulated depths must stay ordered"),
    Key("soil.slope_axial", "N/m^2", "delta_a, k1 = delta_a x (Eq. 13)",
        default=_default(LinearProfile, "slope_axial"),
        bounds=NONNEGATIVE, soil_models=("linear",), fittable=True,
        leaf=_k("regolith.profile.slope_axial")),
    Key("soil.slope_lateral", "N/m^2", "delta_l, k2 = delta_l x (Eq. 13)",
        default=_default(LinearProfile, "slope_lateral"),
        bounds=NONNEGATIVE, soil_models=("linear",), fittable=True,
        leaf=_k("regolith.profile.slope_lateral")),
    Key("soil.k2_over_k1", "1", "k2 = ratio * k1 (linear: slope_lateral = ratio * slope_axial)",
        bounds=NONNEGATIVE, alternative_of=("soil.k2", "soil.slope_lateral"),
        not_fittable="fit soil.k1 and the configuration's ratio ties soil.k2 to it",
        example=0.5),
    Key("soil.projection", "", "how k1, k2 act along the body axes: Eqs. 14-15 or the tensor",
        kind="choice", default=_default(Regolith, "projection").name, choices=tuple(PROJECTIONS),
        structural=True,
        not_sweepable=_STRUCTURE),
    Key("soil.memory", "", "how the soil springs remember (docs/model.md section 4)",
        kind="choice", default=_default(Regolith, "memory"),
        choices=typing.get_args(Memory),
        structural=True, not_sweepable=_STRUCTURE),
    Key("soil.friction", "1", "mu, the skin-friction coefficient (Eq. 9)",
        default=_default(Regolith, "friction"),
        bounds=NONNEGATIVE, fittable=True, leaf=_k("regolith.friction")),
    Key("soil.density", "kg/m^3", "rho, the regolith's bulk density (Eq. 9)",
        default=_default(Regolith, "density"),
        bounds=NONNEGATIVE, fittable=True, leaf=_k("regolith.density")),
    # [damping]: Section 3.1
    Key("damping.cx", "kg/s", "C_x, numerical damping along the body axis",
        default=_default(Damping, "cx"),
        bounds=NONNEGATIVE, fittable=True, leaf=_k("damping.cx")),
    Key("damping.cy", "kg/s", "C_y, numerical damping across the body axis",
        default_rule="damping.cx", bounds=NONNEGATIVE, fittable=True, leaf=_k("damping.cy")),
    Key("damping.ctheta", "kg m^2/s", "C_theta, numerical damping of the rotation",
        default=_default(Damping, "ctheta"), bounds=NONNEGATIVE, fittable=True,
        leaf=_k("damping.ctheta")),
    # [drive]: open loop (Sections 3, 4.1)
    Key("drive.thrust", "N", "P, the axial thrust", default=_default(OpenLoop, "thrust"),
        mode="drive",
        leaf=_k("driver.thrust"), not_fittable="it is a known input"),
    Key("drive.thrust_bar", "1", "Pbar = P / (k1 L_B) (Section 2.4)", mode="drive",
        alternative_of=("drive.thrust",), not_fittable="it is a known input", example=5.0),
    Key("drive.lateral", "N", "F, the lateral force at the arm l_F",
        default=_default(OpenLoop, "lateral"), mode="drive",
        leaf=_k("driver.lateral"), not_fittable="it is a known input"),
    Key("drive.torque", "N m", "tau, a pure torque (M_act = F l_F + tau)",
        default=_default(OpenLoop, "torque"),
        mode="drive", leaf=_k("driver.torque"), not_fittable="it is a known input"),
    Key("drive.torque_bar", "1", "Mbar = tau / G_r at the start configuration (Section 2.4)",
        mode="drive", alternative_of=("drive.torque",), not_fittable="it is a known input",
        example=0.5),
    Key("drive.duration", "s", "how long the open-loop run lasts", default=60.0,
        bounds=POSITIVE, mode="drive", not_fittable="it is a known input"),
    # [control]: PD tracking (Eqs. 23-24)
    Key("control.kp", "kg/s^2, kg/s^2, kg m^2/s^2", "K_P: axial, lateral, torsional gains",
        kind="numbers", default=_default(PDTracking, "kp"), length=3, bounds=NONNEGATIVE,
        mode="tracking", fittable=True, leaf=_k("driver.kp")),
    Key("control.kd", "kg/s, kg/s, kg m^2/s", "K_D: axial, lateral, torsional gains",
        kind="numbers", default=_default(PDTracking, "kd"), length=3, bounds=NONNEGATIVE,
        mode="tracking", fittable=True, leaf=_k("driver.kd")),
    Key("control.actuation", "", "independent forces (Eq. 24) or the pads' one lateral force",
        kind="choice", default=_default(PDTracking, "actuation"),
        choices=typing.get_args(Actuation),
        mode="tracking", structural=True, not_sweepable=_STRUCTURE),
    # [plan]: Section 4.2, Fig. 13
    Key("plan.kickoff_depth", "m", "depth where the arc starts (the vertical hold's length)",
        default=_default(Plan.dogleg, "kickoff_depth"), bounds=NONNEGATIVE, mode="tracking",
        not_fittable="it is the design, a known input"),
    Key("plan.radius", "m", "R_s, the arc's radius", default=_default(Plan.dogleg, "radius"),
        bounds=POSITIVE,
        mode="tracking", not_fittable="it is the design, a known input"),
    Key("plan.dls", "deg/30 m", "dogleg severity, (180/pi) 30 / R_s", bounds=POSITIVE,
        mode="tracking", alternative_of=("plan.radius",),
        not_fittable="it is the design, a known input", example=17.19),
    Key("plan.angle_deg", "deg", "theta_R, the arc's turn; negative turns towards -y",
        default=_default(Plan.dogleg, "angle_deg"), bounds=Interval(-90.0, 90.0, True, True),
        mode="tracking",
        not_fittable="it is the design, a known input"),
    Key("plan.total_depth", "m", "true vertical depth where the plan ends (> kickoff_depth)",
        default=_default(Plan.dogleg, "total_depth"), bounds=POSITIVE, mode="tracking",
        not_fittable="it is the design, a known input"),
    Key("plan.speed", "m/s", "V_s, speed of the planned point along the path",
        default=_default(Plan.dogleg, "speed"),
        bounds=POSITIVE, mode="tracking", not_fittable="it is the design, a known input"),
    Key("plan.duration", "s", "how long the run lasts", default_rule="path length / speed",
        bounds=POSITIVE, mode="tracking", not_fittable="it is a known input",
        not_designable="it follows the plan's length and speed: design plan.speed"),
    # [solver]
    Key("solver.method", "", "the ODE solver (Rosenbrock and ESDIRK solvers suit the stiff "
        "PD system)", kind="choice", default=_solver_name(type(_default(SolverConfig, "solver"))),
        choices=tuple(SOLVERS),
        structural=True, not_sweepable="it changes the compiled solver; run one sweep per method"),
    Key("solver.adjoint", "", "how jax.grad differentiates a run: sensitivity (forward "
        "sensitivities behind jax.grad, the cheapest measured), checkpoint (reverse mode "
        "through the steps), forward (diffrax.ForwardMode, for jax.jacfwd), interpolated "
        "(the continuous adjoint; docs/gradients.md)", kind="choice", default="sensitivity",
        choices=tuple(ADJOINTS), structural=True,
        not_sweepable="it changes the compiled gradient; sweeps do not differentiate"),
    Key("solver.rtol", "1", "relative tolerance of the adaptive step",
        default=_default(SolverConfig, "rtol"),
        bounds=POSITIVE, not_fittable="it is a numerical setting"),
    Key("solver.atol", "1", "absolute tolerance of the adaptive step (state units)",
        default=_default(SolverConfig, "atol"), bounds=POSITIVE,
        not_fittable="it is a numerical setting"),
    Key("solver.save_interval", "s", "time between saved (output) states",
        default_rule=f"t1/10, at most {DEFAULT_MAX_SAVE_INTERVALS} intervals per run",
        bounds=POSITIVE,
        not_sweepable="members share one number of saved states; set [sweep] num_save or "
        "the base's solver.save_interval", not_fittable="it is a numerical setting"),
    Key("solver.max_steps", "1", "the step budget of one run", kind="integer",
        default=_default(SolverConfig, "max_steps"),
        bounds=POSITIVE, structural=True,
        not_sweepable="it changes the compiled step budget; set it in the base"),
)  # fmt: skip

#: Keys by dotted name.
BY_NAME: dict[str, Key] = {k.name: k for k in KEYS}
#: Top-level tables and keys, in order.
TABLES: tuple[str, ...] = tuple(dict.fromkeys(k.table for k in KEYS if k.table))
TOP_LEVEL: tuple[str, ...] = (*(k.name for k in KEYS if k.table is None), *TABLES)


def table_keys(table: str, soil_model: str | None = None) -> tuple[str, ...]:
    """The short names of a table's keys (``soil`` for one soil model if given)."""
    return tuple(k.short for k in KEYS if k.table == table and k.applies(soil_model=soil_model))


def sweepable_keys() -> tuple[str, ...]:
    return tuple(k.name for k in KEYS if k.sweepable)


def fittable_keys() -> tuple[str, ...]:
    return tuple(k.name for k in KEYS if k.fittable)


def get(name: str) -> Key:
    """The `Key` of a dotted name (`KeyError` if unknown)."""
    return BY_NAME[name]
