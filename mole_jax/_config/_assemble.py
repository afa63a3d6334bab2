"""Assembling a validated configuration (`mole_jax._config._load`) into a `RunConfig`
(one run) or `Members` (a batch): the model and its scales built by one compiled program,
the drive's dimensionless inputs turned into forces, each run's duration, save times and
solver, and the resolved configuration that ``summary.json`` records.

Every error is a `ConfigError` naming the key and what is allowed (a `MemberError` for
one member of a batch).
"""

import dataclasses
import functools
import math
import pathlib
from typing import Any

import jax
import numpy as np

from .._errors import ConfigError
from .._outputs import scales
from .._plan import dls_from_radius
from .._simulate import ADJOINTS, SolverConfig, save_times
from . import _values as check
from ._build import Structure, build_model
from ._keys import (
    BY_NAME,
    DEFAULT_MAX_SAVE_INTERVALS,
    MAX_SAVED_TIMES,
    SOLVERS,
    table_keys,
)
from ._values import MemberError


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """A validated run: everything `simulate` needs, plus the resolved configuration."""

    name: str
    model: Any  # Model
    ts: np.ndarray  # s, save times; ts[-1] is the end of the run
    solver: SolverConfig
    resolved: dict  # every key with its value, defaults filled in
    tracking: bool  # PD tracking (True) or open-loop drive
    structure: Structure

    @property
    def duration(self) -> float:
        return float(self.ts[-1])


@dataclasses.dataclass(frozen=True)
class Members:
    """A validated batch of runs of one structure (a sweep's members).

    ``model`` is one `Model` whose leaves have a leading axis of ``size``; the other
    arrays are per member. ``resolved`` is member 0's resolved configuration.
    """

    size: int
    structure: Structure
    model: Any  # Model, batched
    duration: np.ndarray  # s
    rtol: np.ndarray
    atol: np.ndarray
    save_interval: float | None  # s, if the configuration gives one (all members alike)
    path_length: np.ndarray  # m (NaN for open-loop runs)
    warnings: list[list[str]]
    resolved: dict
    solver: SolverConfig


def _model_and_scales(structure: Structure, v: dict):
    """The model, its `scales` and, where it tracks a plan, the plan's length (m) and
    duration (s): computed here, in the one compiled program, not by eager operations
    that would each compile on first use."""
    model = build_model(structure, v)
    plan = model.driver.plan if structure.tracking else None
    lengths = None if plan is None else (plan.length, plan.duration)
    return model, scales(model), lengths


# One compiled program builds the model (a few dozen small eager ops would each compile
# on first use, several times slower for a first sweep in a process), and
# one run is built by the same compiled arithmetic as a batch, so both agree to the bit.
_build_one = jax.jit(_model_and_scales, static_argnums=0)


@functools.partial(jax.jit, static_argnums=0)
def _build_batch(structure: Structure, v: dict):
    return jax.vmap(functools.partial(_model_and_scales, structure))(v)


def _drive_bars(given, v: dict, sc, batched: bool) -> dict:
    """``drive.thrust_bar = P / (k1 L_B)`` and ``drive.torque_bar = tau / G_r``."""
    v = dict(v)
    if given.present("drive.thrust_bar"):
        v["drive.thrust"] = _from_bar(
            given,
            "drive.thrust_bar",
            np.asarray(sc.k1),
            np.asarray(v["robot.length"]),
            "drive.thrust_bar needs a positive reference stiffness k1; give drive.thrust",
            "drive.thrust_bar * k1 L_B",
            batched,
        )
    if given.present("drive.torque_bar"):
        v["drive.torque"] = _from_bar(
            given,
            "drive.torque_bar",
            np.asarray(sc.g_r),
            1.0,
            "drive.torque_bar needs a positive torsional stiffness G_r at the start; "
            "give drive.torque in N m",
            "drive.torque_bar * G_r",
            batched,
        )
    return v


def _from_bar(given, bar: str, stiffness, length, needs: str, rule: str, batched: bool):
    """The force (or torque) of the dimensionless ``bar``: its value times ``stiffness``
    (which must be positive where the value is not 0; ``needs`` says so) and ``length``,
    refused where it overflows (``rule``)."""
    value = given.get(BY_NAME[bar])
    value = value if batched else value[0]
    bad = (value != 0) & ~(stiffness > 0)
    if np.any(bad):
        raise MemberError(needs, int(np.argmax(bad)) if batched else None)
    with np.errstate(over="ignore"):
        out = value * stiffness * length
    primary = bar.removesuffix("_bar")
    _finite(primary, out, rule, batched)
    return out


def _finite(name: str, value, rule: str, batched: bool) -> None:
    """Refuse a derived key's values that overflow (each given value within its bounds,
    ``rule``, their product, not finite); ``value``: ``(members, ...)`` where batched."""
    bad = ~np.isfinite(np.asarray(value, dtype=float))
    if bad.any():
        rows = bad.reshape(bad.shape[0], -1).any(axis=1) if batched and bad.ndim else bad
        member = int(np.argmax(rows)) if batched and np.size(rows) > 1 else None
        raise MemberError(
            f"{name} = {rule} is not finite; give {name} itself, or smaller values", member
        )


def _finish(raw, given, structure, name, label, v, model, sc, lengths, size, batched):
    """The `RunConfig` (one run) or `Members` (a batch) of validated values ``v`` and their
    built ``model``, scales ``sc`` and plan ``lengths``."""
    solver_t = raw.get("solver", {})
    duration, path_length, warnings = _duration(given, structure, v, lengths, size, batched)
    t1 = np.asarray(sc.t1)
    interval = _given_interval(solver_t, duration, batched)
    resolved = _resolved(
        raw,
        given,
        structure,
        name,
        label,
        v,
        duration,
        path_length,
        warnings,
        interval,
        t1,
        batched,
    )
    solver = _solver(solver_t, structure, v)
    if batched:
        return Members(
            size=size,
            structure=structure,
            model=model,
            duration=duration,
            rtol=np.asarray(v["solver.rtol"]),
            atol=np.asarray(v["solver.atol"]),
            save_interval=interval,
            path_length=path_length,
            warnings=warnings,
            resolved=resolved,
            solver=solver,
        )
    interval = resolved["solver"]["save_interval"]
    duration = float(duration)
    if duration / interval > MAX_SAVED_TIMES:
        raise ConfigError(
            f"solver.save_interval = {interval:g} s gives {duration / interval:.3g} saved "
            f"times; use a larger interval (at most {MAX_SAVED_TIMES:.0e} saved times)"
        )
    return RunConfig(
        name=resolved["name"],
        model=model,
        ts=save_times(duration, interval),
        solver=solver,
        resolved=resolved,
        tracking=structure.tracking,
        structure=structure,
    )


def _duration(given, structure, v, lengths, size, batched):
    """``(duration, path_length, warnings)``: each run's length (s; the plan's, or
    ``plan.duration``, or ``drive.duration``), its plan's path length (m; NaN for open
    loop) and each member's warnings about its plan."""
    if structure.tracking:
        path_length, duration = map(np.asarray, lengths)
        if given.present("plan.duration"):
            duration = np.broadcast_to(v["plan.duration"], np.shape(duration))
        warnings = _plan_warnings(v, size, batched)
    else:
        duration = np.asarray(v["drive.duration"])
        path_length = np.full(np.shape(duration), np.nan)
        warnings = [[] for _ in range(size)]
    # Values each within bounds can still overflow the plan's duration (a 1e-300 m/s speed).
    infinite = ~np.isfinite(np.atleast_1d(np.asarray(duration, dtype=float)))
    if infinite.any():
        i = int(np.argmax(infinite))
        length = float(np.atleast_1d(path_length)[i])
        raise MemberError(
            f"the plan's duration (its path length, {length:g} m, over plan.speed) is not "
            "finite; give a faster plan.speed, a shorter plan or plan.duration",
            i if batched and not infinite.all() else None,
        )
    return duration, path_length, warnings


def _given_interval(solver_t: dict, duration, batched: bool) -> float | None:
    """``solver.save_interval`` where the configuration gives it (None: the default,
    resolved with the rest), checked against a batch's number of saved times."""
    if "save_interval" not in solver_t:
        return None
    key = BY_NAME["solver.save_interval"]
    interval = float(check.numbers(key, [solver_t["save_interval"]], is_list=False)[0])
    # A batch's saved times are counted here, before a sweep lays out its arrays (one
    # run's, with the default interval too, in `_finish`).
    counts = np.atleast_1d(np.asarray(duration, dtype=float)) / interval
    if batched and np.any(counts > MAX_SAVED_TIMES):
        i = int(np.argmax(counts))
        raise MemberError(
            f"solver.save_interval = {interval:g} s gives {counts[i]:.3g} saved times; use "
            f"a larger interval (at most {MAX_SAVED_TIMES:.0e} saved times)",
            i if np.any(counts <= MAX_SAVED_TIMES) else None,  # one member's, or all's
        )
    return interval


def _solver(solver_t: dict, structure: Structure, v: dict) -> SolverConfig:
    """The `SolverConfig` of the configuration's ``[solver]`` table."""
    adjoint = check.choice(
        BY_NAME["solver.adjoint"], solver_t.get("adjoint", BY_NAME["solver.adjoint"].default)
    )
    return SolverConfig(
        solver=SOLVERS[structure.method](),
        rtol=float(np.ravel(v["solver.rtol"])[0]),
        atol=float(np.ravel(v["solver.atol"])[0]),
        max_steps=structure.max_steps,
        adjoint=ADJOINTS[adjoint](),
    )


def default_save_interval(t1: float, duration: float) -> float:
    """``t1/10``, but at most `DEFAULT_MAX_SAVE_INTERVALS` intervals over the run."""
    return max(t1 / 10, duration / DEFAULT_MAX_SAVE_INTERVALS)


def _plan_warnings(v: dict, size: int, batched: bool) -> list[list[str]]:
    kickoff, radius, angle, total = np.broadcast_arrays(
        *(
            np.atleast_1d(v[k])
            for k in ("plan.kickoff_depth", "plan.radius", "plan.angle_deg", "plan.total_depth")
        )
    )
    arc_end = kickoff + radius * np.sin(np.radians(np.abs(angle)))
    out = [[] for _ in range(size)]
    for i in np.flatnonzero(total < arc_end):
        out[i].append(
            f"plan.total_depth ({total[i]:g} m) lies within the arc, which ends at "
            f"{arc_end[i]:.6g} m depth: the plan has no tangent hold and ends there"
        )
    return out


def _py(a) -> Any:
    a = np.asarray(a)
    return a.tolist() if a.ndim else float(a)


def _resolved(
    raw, given, structure, name, label, v, duration, path_length, warnings, interval, t1, batched
) -> dict:
    """The resolved configuration of member 0 (every key with its value), for
    ``summary.json`` and a sweep's attributes."""
    first = (lambda a: np.asarray(a)[0]) if batched else (lambda a: a)
    out: dict[str, Any] = {}
    out["name"] = name if name is not None else pathlib.Path(label).stem
    if not isinstance(out["name"], str):
        raise ConfigError(f"name must be a string, got {out['name']!r}")
    g_raw = raw.get("gravity", BY_NAME["gravity"].default)
    if "gravity" in given.overrides:
        g_raw = given.overrides["gravity"][0]
    out["gravity"] = g_raw if isinstance(g_raw, str) else _py(first(v["gravity"]))
    out["robot"] = {k: _py(first(v[f"robot.{k}"])) for k in table_keys("robot")}
    soil = {"model": structure.soil_model}
    for k in table_keys("soil", structure.soil_model):
        name_k = f"soil.{k}"
        if name_k in v:
            soil[k] = _py(first(v[name_k]))
        elif name_k == "soil.k2_over_k1" and given.present(name_k):
            soil[k] = _py(given.get(BY_NAME[name_k])[0])
    soil["projection"], soil["memory"] = structure.projection, structure.memory
    out["soil"] = soil
    out["damping"] = {k: _py(first(v[f"damping.{k}"])) for k in table_keys("damping")}
    d0 = float(first(duration))
    if structure.tracking:
        out["control"] = {
            "kp": _py(first(v["control.kp"])),
            "kd": _py(first(v["control.kd"])),
            "actuation": structure.actuation,
        }
        plan = {
            k: _py(first(v[f"plan.{k}"]))
            for k in ("kickoff_depth", "radius", "angle_deg", "total_depth", "speed")
        }
        plan["dls"] = float(dls_from_radius(plan["radius"]))
        plan["duration"] = d0
        plan["path_length"] = float(first(path_length))
        plan["warnings"] = warnings[0]
        out["plan"] = {
            k: plan[k]
            for k in (
                "kickoff_depth",
                "radius",
                "dls",
                "angle_deg",
                "total_depth",
                "speed",
                "duration",
                "path_length",
                "warnings",
            )
        }
    else:
        drive = {}
        for bar, primary in (("thrust_bar", "thrust"), ("torque_bar", "torque")):
            if given.present(f"drive.{bar}"):
                drive[bar] = _py(given.get(BY_NAME[f"drive.{bar}"])[0])
            drive[primary] = _py(first(v[f"drive.{primary}"]))
            if primary == "thrust":
                drive["lateral"] = _py(first(v["drive.lateral"]))
        drive["duration"] = d0
        out["drive"] = drive
    t1_0 = float(first(t1))
    if interval is None:
        if not (math.isfinite(t1_0) and t1_0 > 0):
            raise ConfigError(
                "solver.save_interval must be given: the default t1/10 needs a positive "
                "reference axial stiffness"
            )
        interval = default_save_interval(t1_0, d0)
    out["solver"] = {
        "method": structure.method,
        "rtol": _py(first(v["solver.rtol"])),
        "atol": _py(first(v["solver.atol"])),
        "max_steps": structure.max_steps,
        "save_interval": interval,
    }
    return out
