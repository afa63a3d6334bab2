"""A design study: a run configuration plus a ``[design]`` table, validated up front.

The file is a run configuration (inline, or ``base = "run.toml"`` relative to the study
file, with inline tables overriding it, as sweeps take) and a ``[design]`` table:

- ``minimize = "METRIC"`` or ``maximize = "METRIC"``: the objective, one of the metrics
  of ``summary.json`` (`METRICS`);
- ``[design.variables]``: dotted design keys -> ``[lo, hi]`` bounds, or a table
  ``{min = lo, max = hi, scale = "log" | "linear"}``; a list key (``control.kp``) makes
  one variable per component, ``control.kp[1]`` one component. The start is the
  configuration's value;
- ``[[design.constraint]]``: ``metric``, and ``max`` and/or ``min``;
- ``[design.scenarios]``: a sweep-like table of non-design keys -> value lists
  (``mode = "grid" | "zip"``); the objective is then aggregated over them
  (``aggregate = "mean" | "max"``) and every constraint holds in every scenario;
- options: ``starts``, ``seed``, ``lockstep``, ``num_save``, ``max_iterations``, ``tolerance``,
  ``temperature``.

Every fact is checked before any work, and every error names the key (`DesignError`).
"""

import dataclasses
import math
import pathlib
import re
from typing import Any

import numpy as np

from .._config import BY_NAME, ConfigError, load_run, read_toml, resolve_values
from .._errors import closest
from ._metrics import METRICS, TRACKING_ONLY


class DesignError(ConfigError):
    """A bad design study: the one-line message names the key."""


#: The ``[design]`` options: name -> (default, meaning). ``docs/design.md`` lists them.
OPTIONS: dict[str, tuple[Any, str]] = {
    "aggregate": ("mean", "how the objective combines the scenarios: 'mean' or 'max'"),
    "starts": (1, "optimisations from this many starts: the configured one, then random"),
    "seed": (0, "seed of the random starts"),
    "lockstep": (
        False,
        "run the starts as one batch, their evaluations one vmapped call (a second "
        "compiled program)",
    ),
    "num_save": (None, "saved times per run (default: the configuration's own)"),
    "max_iterations": (100, "SLSQP iterations per start and temperature"),
    "tolerance": (1e-8, "SLSQP's tolerance on the scaled objective"),
    "temperature": (
        [1e-3, 1e-4],
        "smooth-maximum temperatures, relative to each metric's scale, tried in turn "
        "(each warm-starts the next)",
    ),
}
_TABLE_KEYS = ("minimize", "maximize", "variables", "constraint", "scenarios", *OPTIONS)
_KEY_RE = re.compile(r"^([A-Za-z_][A-Za-z0-9_.]*?)(?:\[(\d+)\])?$")


@dataclasses.dataclass(frozen=True)
class Variable:
    """One scalar design variable: a key or one component of a list key, its bounds (in
    the key's unit), its scale, and its start (the configuration's value)."""

    name: str  # "robot.lateral_arm", "control.kp[1]"
    key: str
    index: int | None
    lo: float
    hi: float
    log: bool
    start: float

    @property
    def unit(self) -> str:
        unit = BY_NAME[self.key].unit
        parts = [u.strip() for u in unit.split(",")]
        if self.index is not None and len(parts) > 1:
            return parts[self.index]
        return unit

    def to_unit(self, x):
        """The value ``x`` mapped to ``[0, 1]`` (log-linear where `log`)."""
        if self.log:
            return np.log(x / self.lo) / np.log(self.hi / self.lo)
        return (x - self.lo) / (self.hi - self.lo)


@dataclasses.dataclass(frozen=True)
class Constraint:
    """``lo <= metric <= hi`` in every scenario (either bound may be None)."""

    metric: str
    lo: float | None
    hi: float | None

    def describe(self) -> str:
        parts = []
        if self.lo is not None:
            parts.append(f"{self.metric} >= {self.lo:g}")
        if self.hi is not None:
            parts.append(f"{self.metric} <= {self.hi:g}")
        return " and ".join(parts)


@dataclasses.dataclass(frozen=True)
class DesignStudy:
    """A validated design study (see the module docstring).

    ``base`` is the run configuration at the start; ``scenarios`` maps keys to one value
    per scenario (already expanded: grid or zip), empty for one scenario.
    """

    name: str
    base: dict
    variables: tuple[Variable, ...]
    objective: str
    sense: float  # +1 minimise, -1 maximise
    constraints: tuple[Constraint, ...]
    scenarios: dict[str, list]
    aggregate: str = OPTIONS["aggregate"][0]
    starts: int = OPTIONS["starts"][0]
    seed: int = OPTIONS["seed"][0]
    lockstep: bool = OPTIONS["lockstep"][0]
    num_save: int | None = OPTIONS["num_save"][0]
    max_iterations: int = OPTIONS["max_iterations"][0]
    tolerance: float = OPTIONS["tolerance"][0]
    temperature: tuple[float, ...] = tuple(OPTIONS["temperature"][0])
    warnings: tuple[str, ...] = ()

    @property
    def num_scenarios(self) -> int:
        return len(next(iter(self.scenarios.values()))) if self.scenarios else 1

    def scenario_label(self, s: int) -> str:
        if not self.scenarios:
            return "base"
        return ", ".join(f"{k} = {_fmt(v[s])}" for k, v in self.scenarios.items())


def _fmt(v) -> str:
    return f"{v:g}" if isinstance(v, int | float) else str(v)


def _flatten(table: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in table.items():
        if isinstance(v, dict) and not {"min", "max", "scale"} & set(v):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _number(where: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise DesignError(f"{where} must be a finite number, got {v!r}")
    return float(v)


def _bounds(where: str, bounds: Any, key) -> tuple[float, float, bool]:
    """A design variable's ``[lo, hi]`` (or ``{min, max, scale}``) checked against its
    key's allowed values: ``(lo, hi, log)``, ``log`` whether it is searched on a log
    scale (``scale = "auto"``: where ``lo > 0`` and the range spans a decade)."""
    log = None
    if isinstance(bounds, dict):
        unknown = set(bounds) - {"min", "max", "scale"}
        if unknown:
            raise DesignError(
                f"{where}: unknown entries {sorted(unknown)} (allowed: min, max, scale)"
            )
        scale = bounds.get("scale", "auto")
        if scale not in ("auto", "log", "linear"):
            raise DesignError(f"{where}.scale must be 'log' or 'linear', got {scale!r}")
        log = None if scale == "auto" else scale == "log"
        bounds = [bounds.get("min"), bounds.get("max")]
    if not isinstance(bounds, list) or len(bounds) != 2:
        raise DesignError(f"{where}: bounds must be [lo, hi], got {bounds!r}")
    lo, hi = (_number(f"{where} bound", b) for b in bounds)
    if not lo < hi:
        raise DesignError(f"{where}: bounds the wrong way round: [{lo:g}, {hi:g}] (need lo < hi)")
    for b in (lo, hi):
        if not key.bounds.contains(b):
            raise DesignError(
                f"{where}: bound {b:g} outside the key's allowed values ({key.bounds.describe()})"
            )
    if log and lo <= 0:
        raise DesignError(f"{where}: scale = 'log' needs lo > 0, got {lo:g}")
    if log is None:
        log = lo > 0 and hi / lo >= 10
    return lo, hi, log


def _variables(table: Any, base: dict) -> tuple[tuple[Variable, ...], list[str]]:
    if not isinstance(table, dict) or not table:
        raise DesignError(
            "design.variables: give a table of design keys -> [lo, hi], e.g. "
            '"robot.lateral_arm" = [0.1, 0.9]'
        )
    run = load_run(base, name="design")
    start_values = resolve_values(base)
    soil_model = run.structure.soil_model
    mode = run.structure.mode
    out, warnings = [], []
    for spec, bounds in _flatten(table).items():
        where = f"design.variables.{spec}"
        m = _KEY_RE.match(spec)
        key = BY_NAME.get(m.group(1)) if m else None
        if key is None:
            hint = closest(
                m.group(1) if m else spec, [k.name for k in BY_NAME.values() if k.designable]
            )
            raise DesignError(
                f"{where}: unknown key" + (f" (did you mean {hint!r}?)" if hint else "")
            )
        if not key.designable:
            raise DesignError(f"{where}: not designable ({key.why_not_designable})")
        if not key.applies(soil_model, mode):
            what = f"soil.model = {soil_model!r}" if key.soil_models else f"a {mode} run"
            raise DesignError(f"{where}: the configuration has no such key ({what})")
        lo, hi, log = _bounds(where, bounds, key)
        values = np.atleast_1d(np.asarray(start_values.v[key.name][0], dtype=float))
        index = None if m.group(2) is None else int(m.group(2))
        is_list = key.is_list(soil_model)
        if index is not None and not is_list:
            raise DesignError(f"{where}: {key.name} is not a list")
        if index is not None and index >= values.size:
            raise DesignError(
                f"{where}: {key.name} has {values.size} components (0-{values.size - 1})"
            )
        components = (
            [index] if index is not None else (list(range(values.size)) if is_list else [None])
        )
        for c in components:
            name = key.name if c is None else f"{key.name}[{c}]"
            if any(v.name == name for v in out):
                raise DesignError(f"{where}: {name} is given twice")
            start = float(values[0 if c is None else c])
            if not lo <= start <= hi:
                repaired = min(max(start, lo), hi)
                warnings.append(
                    f"design.variables.{name}: the configured start {start:g} "
                    f"lies outside [{lo:g}, {hi:g}]; starting from {repaired:g}"
                )
                start = repaired
            out.append(Variable(name, key.name, c, lo, hi, bool(log), start))
    return tuple(out), warnings


def _constraints(entries: Any, tracking: bool) -> tuple[Constraint, ...]:
    if entries is None:
        return ()
    if isinstance(entries, dict):
        entries = [entries]
    if not isinstance(entries, list):
        raise DesignError("design.constraint must be an array of tables ([[design.constraint]])")
    out = []
    for i, c in enumerate(entries):
        where = f"design.constraint[{i}]"
        if not isinstance(c, dict):
            raise DesignError(f"{where} must be a table with metric, max and/or min")
        unknown = set(c) - {"metric", "max", "min"}
        if unknown:
            raise DesignError(
                f"{where}: unknown entries {sorted(unknown)} (allowed: metric, max, min)"
            )
        name = _metric(f"{where}.metric", c.get("metric"), tracking)
        lo = None if "min" not in c else _number(f"{where}.min", c["min"])
        hi = None if "max" not in c else _number(f"{where}.max", c["max"])
        if lo is None and hi is None:
            raise DesignError(f"{where}: give max and/or min for {name}")
        if lo is not None and hi is not None and not lo < hi:
            raise DesignError(f"{where}: min {lo:g} must be below max {hi:g}")
        out.append(Constraint(name, lo, hi))
    return tuple(out)


def _metric(where: str, name: Any, tracking: bool) -> str:
    if name not in METRICS:
        hint = closest(str(name), METRICS) if isinstance(name, str) else None
        raise DesignError(
            f"{where}: unknown metric {name!r}"
            + (f" (did you mean {hint!r}?)" if hint else "")
            + f"; metrics: {', '.join(METRICS)}"
        )
    if name in TRACKING_ONLY and not tracking:
        raise DesignError(f"{where}: {name} needs a plan (PD tracking); this is an open-loop run")
    return name


def _scenarios(table: Any, variables: tuple[Variable, ...], base: dict) -> dict[str, list]:
    if table is None:
        return {}
    if not isinstance(table, dict):
        raise DesignError("design.scenarios must be a table of keys -> value lists")
    table = dict(table)
    mode = table.pop("mode", "grid")
    from .._sweep._spec import SweepSpec, check_spec

    axes = _flatten(table)
    design_keys = {v.key for v in variables}
    for k in axes:
        if k in design_keys:
            raise DesignError(f"design.scenarios.{k}: a design variable cannot also be a scenario")
    spec = SweepSpec(base=base, axes=axes, mode=mode)
    try:
        check_spec(spec)
    except ConfigError as e:
        raise DesignError(str(e).replace("sweep", "design.scenarios", 1)) from None
    return spec.columns()


def study_from_dict(raw: dict, *, name: str = "design") -> DesignStudy:
    """Validate a parsed study (a run configuration plus a ``[design]`` table)."""
    raw = dict(raw)
    table = raw.pop("design", None)
    if not isinstance(table, dict):
        raise DesignError("no [design] table (minimize or maximize, variables, constraints)")
    for k in table:
        if k not in _TABLE_KEYS:
            hint = closest(k, _TABLE_KEYS)
            raise DesignError(
                f"design.{k}: unknown key"
                + (f" (did you mean {hint!r}?)" if hint else "")
                + f"; allowed: {', '.join(_TABLE_KEYS)}"
            )
    study_name = raw.get("name", name)
    run = load_run(raw, name=study_name)
    tracking = run.tracking
    senses = [s for s in ("minimize", "maximize") if s in table]
    if len(senses) != 1:
        raise DesignError('design: give exactly one of minimize = "METRIC" or maximize = "METRIC"')
    objective = _metric(f"design.{senses[0]}", table[senses[0]], tracking)
    variables, warnings = _variables(table.get("variables"), raw)
    constraints = _constraints(table.get("constraint"), tracking)
    scenarios = _scenarios(table.get("scenarios"), variables, raw)
    opts = {}
    for key, (default, _) in OPTIONS.items():
        v = table.get(key, default)
        where = f"design.{key}"
        if key == "aggregate" and v not in ("mean", "max"):
            raise DesignError(f"{where} must be 'mean' or 'max', got {v!r}")
        if key in ("starts", "max_iterations") and (
            isinstance(v, bool) or not isinstance(v, int) or v < 1
        ):
            raise DesignError(f"{where} must be an integer >= 1, got {v!r}")
        if key == "lockstep" and not isinstance(v, bool):
            raise DesignError(f"{where} must be true or false, got {v!r}")
        if key == "seed" and (isinstance(v, bool) or not isinstance(v, int)):
            raise DesignError(f"{where} must be an integer, got {v!r}")
        if (
            key == "num_save"
            and v is not None
            and (isinstance(v, bool) or not isinstance(v, int) or v < 2)
        ):
            raise DesignError(f"{where} must be an integer >= 2, got {v!r}")
        if key == "tolerance":
            v = _number(where, v)
            if v <= 0:
                raise DesignError(f"{where} must be > 0, got {v:g}")
        if key == "temperature":
            v = [v] if isinstance(v, int | float) and not isinstance(v, bool) else v
            if not isinstance(v, list) or not v:
                raise DesignError(f"{where} must be a number or a list of numbers")
            v = tuple(_number(where, t) for t in v)
            if any(t <= 0 for t in v):
                raise DesignError(f"{where}: temperatures must be > 0, got {list(v)}")
        opts[key] = v
    study = DesignStudy(
        name=str(study_name),
        base=raw,
        variables=variables,
        objective=objective,
        sense=1.0 if senses[0] == "minimize" else -1.0,
        constraints=constraints,
        scenarios=scenarios,
        warnings=tuple(warnings),
        **opts,
    )
    # Every scenario with the start's values, validated as a batch before any solve.
    try:
        resolve_values(raw, scenarios or None)
    except ConfigError as e:
        raise DesignError(f"design.scenarios: {e}") from None
    return study


def load_design(path: str | pathlib.Path) -> DesignStudy:
    """Read and validate a design study file (see the module docstring)."""
    path = pathlib.Path(path)
    raw = read_toml(path)
    if "base" in raw:
        ref = raw.pop("base")
        if not isinstance(ref, str):
            raise DesignError(f"{path}: base must be a file name (string), got {ref!r}")
        base_path = path.parent / ref
        if not base_path.is_file():
            raise DesignError(f"{path}: base file {base_path} not found")
        from .._sweep._spec import _deep_merge

        raw = _deep_merge(read_toml(base_path), raw)
    try:
        return study_from_dict(raw, name=path.stem)
    except ConfigError as e:
        # The run's own messages name it by the study's name; the file's path says more.
        message = str(e).removeprefix(f"{path.stem}: ")
        raise DesignError(f"{path}: {message}") from None
