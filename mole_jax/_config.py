"""Run configurations: TOML in the schema of INTERFACE.md, validated at the boundary.

`load_run` turns a file (or a dict) into a `RunConfig`: a `Model`, the save times and
the solver settings, plus the fully resolved configuration (every default filled in) for
``summary.json``. Every error is a `ConfigError` whose one-line message names the file,
the key and what is allowed.
"""

import copy
import dataclasses
import math
import pathlib
import tomllib
from typing import Any

import diffrax
import numpy as np

from ._control import TABLE2_KD, TABLE2_KP, OpenLoop, PDTracking
from ._dynamics import Damping, Model
from ._outputs import scales
from ._plan import Plan, radius_from_dls
from ._regolith import (
    GRAVITY,
    PROJECTIONS,
    ConstantProfile,
    LayeredProfile,
    LinearProfile,
    Regolith,
    TabulatedProfile,
)
from ._robot import Robot
from ._rosenbrock import Rodas4P, Rodas4P2, Ros3
from ._simulate import DEFAULT_MAX_STEPS, SolverConfig, save_times


class ConfigError(ValueError):
    """Bad input in a configuration: the message names the key and what is allowed."""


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
DEFAULT_SOLVER = "rodas4p2"

SOIL_MODELS = ("constant", "layered", "linear", "table")
_SOIL_COMMON = ("model", "projection", "memory", "friction", "density", "k2_over_k1")
_SOIL_KEYS = {
    "constant": ("k1", "k2"),
    "layered": ("interfaces", "k1", "k2", "transition_width"),
    "linear": ("slope_axial", "slope_lateral"),
    "table": ("depth", "k1", "k2"),
}
_TABLES = {
    "robot": ("mass", "length", "diameter", "lateral_arm", "a_over_b"),
    "damping": ("cx", "cy", "ctheta"),
    "drive": ("thrust", "thrust_bar", "lateral", "torque", "torque_bar", "duration"),
    "control": ("kp", "kd", "actuation"),
    "plan": ("kickoff_depth", "radius", "dls", "angle_deg", "total_depth", "speed", "duration"),
    "solver": ("method", "rtol", "atol", "save_interval", "max_steps"),
}
TOP_LEVEL = ("name", "gravity", "soil", *_TABLES)

DEFAULTS: dict[str, dict[str, Any]] = {
    "robot": {"mass": 1.0, "length": 1.0, "diameter": 0.08, "lateral_arm": 0.8, "a_over_b": 0.25},
    "damping": {"cx": 10.0, "ctheta": 100.0},
    "control": {"kp": list(TABLE2_KP), "kd": list(TABLE2_KD), "actuation": "independent"},
    "plan": {
        "kickoff_depth": 2.0, "radius": 100.0, "angle_deg": 3.0, "total_depth": 10.0,
        "speed": 0.002,
    },
    "drive": {"lateral": 0.0, "duration": 60.0},
    "solver": {
        "method": DEFAULT_SOLVER, "rtol": 1e-6, "atol": 1e-9, "max_steps": DEFAULT_MAX_STEPS,
    },
}  # fmt: skip
_SOIL_DEFAULTS = {
    "constant": {"k1": 10.0, "k2": 5.0},
    "linear": {"slope_axial": 1.0, "slope_lateral": 0.5},
    "layered": {"transition_width": 0.0},
    "table": {},
}
_SOIL_COMMON_DEFAULTS = {
    "projection": "paper", "memory": "incremental", "friction": 0.1, "density": 1500.0,
}  # fmt: skip


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """A validated run: everything `simulate` needs, plus the resolved configuration."""

    name: str
    model: Model
    ts: np.ndarray  # s, save times; ts[-1] is the end of the run
    solver: SolverConfig
    resolved: dict  # every key with its value, defaults filled in
    tracking: bool  # PD tracking (True) or open-loop drive

    @property
    def duration(self) -> float:
        return float(self.ts[-1])


# --------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------


def read_toml(path: str | pathlib.Path) -> dict:
    """Parse a TOML file; unreadable or malformed files are a `ConfigError`."""
    path = pathlib.Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ConfigError(f"{path}: cannot read file ({e.strerror or e})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: invalid TOML: {e}") from None


def load_run(
    source: str | pathlib.Path | dict | None = None, *, name: str | None = None
) -> RunConfig:
    """Validate a run configuration and build its `RunConfig`.

    **Arguments:**

    - `source`: a TOML path, an already-parsed dict, or None for the default (the
      paper's Table 2 tracking case on the Moon).
    - `name`: names the run in messages (default: the file name, or ``"default"``).
    """
    if source is None:
        raw, label = {}, name or "default"
    elif isinstance(source, dict):
        raw, label = copy.deepcopy(source), name or "config"
    else:
        raw, label = read_toml(source), name or str(source)
    try:
        return _build(raw, label)
    except ConfigError as e:
        raise ConfigError(f"{label}: {e}") from None


# --------------------------------------------------------------------------------------
# Validation helpers: each raises ConfigError("key: what is wrong")
# --------------------------------------------------------------------------------------


def _number(key: str, value: Any, *, positive=False, nonnegative=False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{key} must be a number, got {type(value).__name__} {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ConfigError(f"{key} must be finite, got {value}")
    if positive and not value > 0:
        raise ConfigError(f"{key} must be > 0, got {value:g}")
    if nonnegative and not value >= 0:
        raise ConfigError(f"{key} must be >= 0, got {value:g}")
    return value


def _numbers(key: str, value: Any, *, length: int | None = None, nonnegative=False) -> list[float]:
    if not isinstance(value, list):
        raise ConfigError(f"{key} must be a list of numbers, got {type(value).__name__} {value!r}")
    if length is not None and len(value) != length:
        raise ConfigError(f"{key} must have {length} values, got {len(value)}")
    return [_number(f"{key}[{i}]", v, nonnegative=nonnegative) for i, v in enumerate(value)]


def _choice(key: str, value: Any, allowed) -> str:
    if not isinstance(value, str) or value not in allowed:
        raise ConfigError(f"{key} must be one of {', '.join(map(repr, allowed))}; got {value!r}")
    return value


def _table(raw: dict, key: str, allowed) -> dict:
    table = raw.get(key, {})
    if not isinstance(table, dict):
        raise ConfigError(f"[{key}] must be a table, got {type(table).__name__}")
    _unknown(table, allowed, prefix=f"{key}.")
    return table


def _unknown(table: dict, allowed, prefix: str = "") -> None:
    for k in table:
        if k not in allowed:
            hint = _close(k, allowed)
            raise ConfigError(
                f"unknown key {prefix}{k}"
                + (f" (did you mean {prefix}{hint}?)" if hint else "")
                + f"; allowed: {', '.join(allowed)}"
            )


def _close(word: str, allowed) -> str | None:
    import difflib

    match = difflib.get_close_matches(word, list(allowed), n=1, cutoff=0.6)
    return match[0] if match else None


def gravity_value(value: Any) -> float:
    """A gravity name (``earth``, ``moon``, ``mars``) or a number, m/s^2."""
    if isinstance(value, str):
        if value.lower() not in GRAVITY:
            raise ConfigError(
                f"gravity must be one of {', '.join(map(repr, GRAVITY))} or a number in m/s^2; "
                f"got {value!r}"
            )
        return GRAVITY[value.lower()]
    return _number("gravity", value, nonnegative=True)


# --------------------------------------------------------------------------------------
# Building
# --------------------------------------------------------------------------------------


def _build(raw: dict, label: str) -> RunConfig:
    _unknown(raw, TOP_LEVEL)
    resolved: dict[str, Any] = {}
    name = raw.get("name", pathlib.Path(label).stem)
    if not isinstance(name, str):
        raise ConfigError(f"name must be a string, got {name!r}")
    resolved["name"] = name
    g_raw = raw.get("gravity", "moon")
    g = gravity_value(g_raw)
    resolved["gravity"] = g_raw if isinstance(g_raw, str) else g

    robot_t = _table(raw, "robot", _TABLES["robot"])
    robot_v = {k: _number(f"robot.{k}", robot_t.get(k, d), positive=True)
               for k, d in DEFAULTS["robot"].items()}  # fmt: skip
    resolved["robot"] = robot_v
    robot = Robot(**robot_v)

    regolith, resolved["soil"] = _build_soil(raw, g)

    damp_t = _table(raw, "damping", _TABLES["damping"])
    cx = _number("damping.cx", damp_t.get("cx", 10.0), nonnegative=True)
    cy = _number("damping.cy", damp_t.get("cy", cx), nonnegative=True)
    ct = _number("damping.ctheta", damp_t.get("ctheta", 100.0), nonnegative=True)
    resolved["damping"] = {"cx": cx, "cy": cy, "ctheta": ct}
    damping = Damping(cx=cx, cy=cy, ctheta=ct)

    has_drive = "drive" in raw
    has_tracking = "control" in raw or "plan" in raw
    if has_drive and has_tracking:
        raise ConfigError(
            "[drive] (open loop) and [control]/[plan] (PD tracking) are exclusive; give one"
        )
    # A provisional model gives the reference scales used by thrust_bar/torque_bar.
    provisional = Model(robot=robot, regolith=regolith, damping=damping, driver=OpenLoop())
    sc = scales(provisional)

    if has_drive:
        driver, duration, resolved["drive"] = _build_drive(raw, robot, sc)
    else:
        driver, duration, resolved["control"], resolved["plan"] = _build_tracking(raw)
    model = Model(robot=robot, regolith=regolith, damping=damping, driver=driver)

    solver_t = _table(raw, "solver", _TABLES["solver"])
    sv = dict(DEFAULTS["solver"])
    sv["method"] = _choice("solver.method", solver_t.get("method", sv["method"]), tuple(SOLVERS))
    sv["rtol"] = _number("solver.rtol", solver_t.get("rtol", sv["rtol"]), positive=True)
    sv["atol"] = _number("solver.atol", solver_t.get("atol", sv["atol"]), positive=True)
    max_steps = solver_t.get("max_steps", sv["max_steps"])
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps <= 0:
        raise ConfigError(f"solver.max_steps must be a positive integer, got {max_steps!r}")
    sv["max_steps"] = max_steps
    t1 = float(sc.t1)
    if not math.isfinite(t1) or t1 <= 0:
        raise ConfigError(
            "solver.save_interval must be given: the default t1/10 needs a positive "
            "reference axial stiffness"
        )
    interval = _number(
        "solver.save_interval", solver_t.get("save_interval", t1 / 10), positive=True
    )
    sv["save_interval"] = interval
    if duration / interval > 2_000_000:
        raise ConfigError(
            f"solver.save_interval = {interval:g} s gives {duration / interval:.3g} saved "
            "times; use a larger interval (at most 2e6 saved times)"
        )
    resolved["solver"] = sv
    solver = SolverConfig(
        solver=SOLVERS[sv["method"]](), rtol=sv["rtol"], atol=sv["atol"], max_steps=max_steps
    )
    return RunConfig(
        name=name, model=model, ts=save_times(duration, interval), solver=solver,
        resolved=resolved, tracking=not has_drive,
    )  # fmt: skip


def _build_soil(raw: dict, g: float) -> tuple[Regolith, dict]:
    soil_t = raw.get("soil", {})
    if not isinstance(soil_t, dict):
        raise ConfigError(f"[soil] must be a table, got {type(soil_t).__name__}")
    model = _choice("soil.model", soil_t.get("model", "constant"), SOIL_MODELS)
    _unknown(soil_t, (*_SOIL_COMMON, *_SOIL_KEYS[model]), prefix="soil.")
    common = {k: soil_t.get(k, d) for k, d in _SOIL_COMMON_DEFAULTS.items()}
    common["projection"] = _choice("soil.projection", common["projection"], tuple(PROJECTIONS))
    common["memory"] = _choice("soil.memory", common["memory"], ("incremental", "total"))
    common["friction"] = _number("soil.friction", common["friction"], nonnegative=True)
    common["density"] = _number("soil.density", common["density"], nonnegative=True)
    values = {**_SOIL_DEFAULTS[model], **{k: soil_t[k] for k in _SOIL_KEYS[model] if k in soil_t}}
    ratio = soil_t.get("k2_over_k1")
    lateral_key = "slope_lateral" if model == "linear" else "k2"
    if ratio is not None:
        ratio = _number("soil.k2_over_k1", ratio, nonnegative=True)
        if lateral_key in soil_t:
            raise ConfigError(f"give soil.{lateral_key} or soil.k2_over_k1, not both")
        common["k2_over_k1"] = ratio

    if model == "constant":
        k1 = _number("soil.k1", values["k1"], nonnegative=True)
        k2 = k1 * ratio if ratio is not None else _number("soil.k2", values["k2"], nonnegative=True)
        profile, vals = ConstantProfile(k1, k2), {"k1": k1, "k2": k2}
    elif model == "linear":
        sa = _number("soil.slope_axial", values["slope_axial"], nonnegative=True)
        if ratio is not None:
            sl = sa * ratio
        else:
            sl = _number("soil.slope_lateral", values["slope_lateral"], nonnegative=True)
        profile, vals = LinearProfile(sa, sl), {"slope_axial": sa, "slope_lateral": sl}
    elif model == "layered":
        for k in ("interfaces", "k1"):
            if k not in values:
                raise ConfigError(f"soil.model = 'layered' needs soil.{k}")
        if ratio is None and "k2" not in values:
            raise ConfigError("soil.model = 'layered' needs soil.k2 (or soil.k2_over_k1)")
        d = _numbers("soil.interfaces", values["interfaces"])
        if not d:
            raise ConfigError("soil.interfaces must hold at least one depth")
        if any(b <= a for a, b in zip(d, d[1:], strict=False)):
            raise ConfigError(f"soil.interfaces must be strictly increasing, got {d}")
        k1 = _numbers("soil.k1", values["k1"], nonnegative=True)
        if len(k1) != len(d) + 1:
            raise ConfigError(
                f"soil.k1 must have one value per layer: {len(d) + 1} for {len(d)} "
                f"interfaces, got {len(k1)}"
            )
        k2 = ([v * ratio for v in k1] if ratio is not None
              else _numbers("soil.k2", values["k2"], length=len(k1), nonnegative=True))  # fmt: skip
        w = _number("soil.transition_width", values["transition_width"], nonnegative=True)
        profile = LayeredProfile(interfaces=d, k1=k1, k2=k2, transition_width=w)
        vals = {"interfaces": d, "k1": k1, "k2": k2, "transition_width": w}
    else:  # table
        for k in ("depth", "k1"):
            if k not in values:
                raise ConfigError(f"soil.model = 'table' needs soil.{k}")
        if ratio is None and "k2" not in values:
            raise ConfigError("soil.model = 'table' needs soil.k2 (or soil.k2_over_k1)")
        depth = _numbers("soil.depth", values["depth"])
        if len(depth) < 2:
            raise ConfigError("soil.depth needs at least 2 depths")
        if any(b <= a for a, b in zip(depth, depth[1:], strict=False)):
            raise ConfigError(f"soil.depth must be strictly increasing, got {depth}")
        k1 = _numbers("soil.k1", values["k1"], length=len(depth), nonnegative=True)
        if ratio is not None:
            k2 = [v * ratio for v in k1]
        else:
            k2 = _numbers("soil.k2", values["k2"], length=len(depth), nonnegative=True)
        profile, vals = TabulatedProfile(depth, k1, k2), {"depth": depth, "k1": k1, "k2": k2}
    regolith = Regolith(
        profile=profile,
        projection=PROJECTIONS[common["projection"]](),
        memory=common["memory"],
        friction=common["friction"],
        density=common["density"],
        gravity=g,
    )
    return regolith, {"model": model, **vals, **common}


def _build_drive(raw: dict, robot: Robot, sc) -> tuple[OpenLoop, float, dict]:
    t = _table(raw, "drive", _TABLES["drive"])
    out: dict[str, Any] = {}
    if "thrust" in t and "thrust_bar" in t:
        raise ConfigError("give drive.thrust or drive.thrust_bar, not both")
    if "torque" in t and "torque_bar" in t:
        raise ConfigError("give drive.torque or drive.torque_bar, not both")
    k_ref = float(sc.k1)
    if "thrust_bar" in t:
        pbar = _number("drive.thrust_bar", t["thrust_bar"])
        if pbar != 0 and not k_ref > 0:
            raise ConfigError(
                "drive.thrust_bar needs a positive reference stiffness k1; give drive.thrust"
            )
        thrust = pbar * k_ref * float(robot.length)
        out["thrust_bar"] = pbar
    else:
        thrust = _number("drive.thrust", t.get("thrust", 0.0))
    out["thrust"] = thrust
    lateral = _number("drive.lateral", t.get("lateral", 0.0))
    out["lateral"] = lateral
    if "torque_bar" in t:
        mbar = _number("drive.torque_bar", t["torque_bar"])
        g_r = float(sc.g_r)
        if mbar != 0 and not g_r > 0:
            raise ConfigError(
                "drive.torque_bar needs a positive torsional stiffness G_r at the start; "
                "give drive.torque in N m"
            )
        torque = mbar * g_r
        out["torque_bar"] = mbar
    else:
        torque = _number("drive.torque", t.get("torque", 0.0))
    out["torque"] = torque
    duration = _number("drive.duration", t.get("duration", 60.0), positive=True)
    out["duration"] = duration
    return OpenLoop(thrust=thrust, lateral=lateral, torque=torque), duration, out


def _build_tracking(raw: dict) -> tuple[PDTracking, float, dict, dict]:
    c = _table(raw, "control", _TABLES["control"])
    kp = _numbers("control.kp", c.get("kp", DEFAULTS["control"]["kp"]), length=3, nonnegative=True)
    kd = _numbers("control.kd", c.get("kd", DEFAULTS["control"]["kd"]), length=3, nonnegative=True)
    act = _choice(
        "control.actuation", c.get("actuation", "independent"), ("independent", "lateral")
    )
    control = {"kp": kp, "kd": kd, "actuation": act}

    p = _table(raw, "plan", _TABLES["plan"])
    if "radius" in p and "dls" in p:
        raise ConfigError("give plan.radius or plan.dls (deg/30 m), not both")
    d = DEFAULTS["plan"]
    kickoff = _number(
        "plan.kickoff_depth", p.get("kickoff_depth", d["kickoff_depth"]), nonnegative=True
    )
    if "dls" in p:
        dls = _number("plan.dls", p["dls"], positive=True)
        radius = float(radius_from_dls(dls))
    else:
        radius = _number("plan.radius", p.get("radius", d["radius"]), positive=True)
    angle = _number("plan.angle_deg", p.get("angle_deg", d["angle_deg"]))
    if not -90.0 < angle < 90.0:
        raise ConfigError(f"plan.angle_deg must lie in (-90, 90), got {angle:g}")
    total = _number("plan.total_depth", p.get("total_depth", d["total_depth"]), positive=True)
    speed = _number("plan.speed", p.get("speed", d["speed"]), positive=True)
    if not total > kickoff:
        raise ConfigError(
            f"plan.total_depth ({total:g} m) must be below plan.kickoff_depth ({kickoff:g} m)"
        )
    arc_end = kickoff + radius * math.sin(math.radians(abs(angle)))
    warnings = []
    if total < arc_end:
        warnings.append(
            f"plan.total_depth ({total:g} m) lies within the arc, which ends at "
            f"{arc_end:.6g} m depth: the plan has no tangent hold and ends there"
        )
    plan = Plan.dogleg(kickoff, radius, angle, total, speed)
    duration = float(plan.duration)
    if "duration" in p:
        duration = _number("plan.duration", p["duration"], positive=True)
    plan_v = {
        "kickoff_depth": kickoff, "radius": radius, "dls": 30.0 * 180.0 / math.pi / radius,
        "angle_deg": angle, "total_depth": total, "speed": speed, "duration": duration,
        "path_length": float(plan.length), "warnings": warnings,
    }  # fmt: skip
    return PDTracking(plan=plan, kp=kp, kd=kd, actuation=act), duration, control, plan_v
