"""Loading run configurations: TOML in the schema of ``docs/configuration.md``.

`load_run` turns a file (or a dict) into a `RunConfig`: a `Model`, the save times and the
solver settings, plus the fully resolved configuration (every default filled in) for
``summary.json``. `load_members` does the same for a batch: a base configuration plus
members' values of some keys (a sweep), validated as arrays and built as one batched
`Model` with one traced `build_model`, not one load per member.

Both read every fact about a key (name, default, bounds, derived keys) from the registry
(`mole_jax._config._keys.KEYS`). Every error is a `ConfigError` whose one-line message
names the file, the key and what is allowed; errors about one member of a batch are
`MemberError`s that carry the member's index.
"""

import copy
import dataclasses
import pathlib
import tomllib
from typing import Any

import numpy as np

from .._errors import ConfigError, check_known
from .._plan import radius_from_dls
from . import _values as check
from ._assemble import (
    Members,
    RunConfig,
    _build_batch,
    _build_one,
    _drive_bars,
    _finish,
    _finite,
)
from ._build import Structure
from ._keys import (
    BY_NAME,
    KEYS,
    TABLES,
    TOP_LEVEL,
    Key,
    table_keys,
)
from ._values import MemberError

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
        return _load(raw, None, label)
    except ConfigError as e:
        raise ConfigError(f"{label}: {e}") from None


def load_members(base: dict, overrides: dict[str, list], *, name: str = "sweep") -> Members:
    """Validate a base configuration with members' values of some keys, and build the
    batched model.

    ``overrides`` maps dotted keys to one value per member (all lists of one length);
    a key replaces its alternative in the base (``plan.dls`` the base's ``plan.radius``).
    Raises `MemberError` (a `ConfigError`) whose ``member`` names the offending member
    (None where the fault is not one member's).
    """
    sizes = {len(v) for v in overrides.values()}
    if len(sizes) != 1:
        raise ConfigError("load_members: every key needs one value per member")
    return _load(_without_alternatives(base, overrides), overrides, name)


def with_values(base: dict, values: dict[str, Any]) -> dict:
    """``base`` with the dotted keys of ``values`` set, each replacing its alternative
    (``plan.dls`` the base's ``plan.radius``): one member of a sweep, as a configuration."""
    raw = _without_alternatives(base, values)
    for key, value in values.items():
        table, _, short = key.rpartition(".")
        target = raw.setdefault(table, {}) if table else raw
        if not isinstance(target, dict):
            raise ConfigError(f"{key}: [{table}] is not a table")
        target[short] = copy.deepcopy(value)
    return raw


def _without_alternatives(base: dict, overrides: dict) -> dict:
    raw = copy.deepcopy(base)
    for key in overrides:
        k = BY_NAME.get(key)
        if k is None:
            continue
        alts = set(k.alternative_of) | {o.name for o in KEYS if key in o.alternative_of}
        for alt in alts - set(overrides):
            table, short = alt.split(".", 1)
            if isinstance(raw.get(table), dict):
                raw[table].pop(short, None)
    return raw


# --------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------


class _Given:
    """The values a configuration gives, each validated as ``(members or 1, ...)``."""

    def __init__(self, raw: dict, overrides: dict[str, list] | None, soil_model: str):
        self.raw, self.overrides, self.soil_model = raw, overrides or {}, soil_model
        self.values: dict[str, np.ndarray] = {}

    def present(self, name: str) -> bool:
        if name in self.overrides:
            return True
        table, _, short = name.rpartition(".")
        t = self.raw.get(table, {}) if table else self.raw
        return isinstance(t, dict) and short in t

    def raw_value(self, name: str):
        table, _, short = name.rpartition(".")
        return (self.raw.get(table, {}) if table else self.raw)[short]

    def get(self, key: Key, length: int | None = None) -> np.ndarray:
        """Validated values of a present key: ``(members, ...)``."""
        if key.name in self.values:
            return self.values[key.name]
        vals = self.overrides.get(key.name)
        if vals is None:
            vals = [self.raw_value(key.name)]
        if key.length == 3:
            length = 3
        out = check.numbers(key, vals, is_list=key.is_list(self.soil_model), length=length)
        self.values[key.name] = out
        return out


def _table(raw: dict, table: str, allowed) -> dict:
    t = raw.get(table, {})
    if not isinstance(t, dict):
        raise ConfigError(f"[{table}] must be a table, got {type(t).__name__}")
    check_known(t, allowed, prefix=f"{table}.")
    return t


def _structure(raw: dict) -> tuple[Structure, str]:
    check_known(raw, TOP_LEVEL)
    soil = _table(raw, "soil", table_keys("soil"))
    soil_model = check.choice(BY_NAME["soil.model"], soil.get("model", "constant"))
    check_known(soil, table_keys("soil", soil_model), prefix="soil.")
    for table in TABLES:
        if table != "soil":
            _table(raw, table, table_keys(table))
    tracking = "drive" not in raw
    if not tracking and ("control" in raw or "plan" in raw):
        raise ConfigError(
            "[drive] (open loop) and [control]/[plan] (PD tracking) are exclusive; give one"
        )

    def pick(name: str):
        key = BY_NAME[name]
        table, short = name.split(".")
        value = raw.get(table, {}).get(short, key.default)
        return check.integer(key, value) if key.kind == "integer" else check.choice(key, value)

    structure = Structure(
        soil_model=soil_model,
        projection=pick("soil.projection"),
        memory=pick("soil.memory"),
        tracking=tracking,
        actuation=pick("control.actuation"),
        method=pick("solver.method"),
        max_steps=pick("solver.max_steps"),
    )
    name = raw.get("name")
    return structure, name


def _numeric_keys(structure: Structure):
    for key in KEYS:
        if key.kind in ("number", "numbers", "gravity") and key.applies(
            structure.soil_model, structure.mode
        ):
            yield key


def _exclusive(given: _Given, structure: Structure) -> None:
    for key in _numeric_keys(structure):
        for alt in key.alternative_of:
            alt_key = BY_NAME[alt]
            if alt_key.applies(structure.soil_model, structure.mode) and given.present(alt):
                if given.present(key.name):
                    unit = f" ({key.unit})" if key.unit not in ("", "1") else ""
                    raise ConfigError(f"give {alt} or {key.name}{unit}, not both")


def _resolve(given: _Given, structure: Structure) -> dict[str, np.ndarray]:
    """Every primary numeric key's value, ``(members or 1, ...)``: given, derived from
    another key, or the registry's default."""
    soil = structure.soil_model
    v: dict[str, np.ndarray] = {}
    lists = soil in ("layered", "table")
    if soil == "layered":
        for name in ("soil.interfaces", "soil.k1"):
            if not given.present(name):
                raise ConfigError(f"soil.model = 'layered' needs {name}")
        d = given.get(BY_NAME["soil.interfaces"])
        check.strictly_increasing("soil.interfaces", d)
        n = d.shape[1] + 1
        k1 = given.get(BY_NAME["soil.k1"])
        if k1.shape[1] != n:
            raise MemberError(
                f"soil.k1 must have one value per layer: {n} for {n - 1} interfaces, "
                f"got {k1.shape[1]}"
            )
        v["soil.interfaces"] = d
    elif soil == "table":
        for name in ("soil.depth", "soil.k1"):
            if not given.present(name):
                raise ConfigError(f"soil.model = 'table' needs {name}")
        d = given.get(BY_NAME["soil.depth"])
        if d.shape[1] < 2:
            raise MemberError("soil.depth needs at least 2 depths")
        check.strictly_increasing("soil.depth", d)
        n = d.shape[1]
        given.get(BY_NAME["soil.k1"], length=n)
        v["soil.depth"] = d
    for key in _numeric_keys(structure):
        if key.alternative_of or key.name in v:
            continue
        length = n if lists and key.name in ("soil.k1", "soil.k2") else None
        if given.present(key.name):
            v[key.name] = given.get(key, length)
        elif key.default is not None and length is None:
            v[key.name] = check.numbers(key, [key.default], is_list=key.kind == "numbers")
    # Derived keys (the registry's alternative_of), then defaults that follow other keys.
    _derive(given, structure, v)
    return v


def _derive(given: _Given, structure: Structure, v: dict) -> None:
    soil = structure.soil_model
    if "damping.cy" not in v:
        v["damping.cy"] = v["damping.cx"]
    lateral, axial = ("soil.k2", "soil.k1")
    if soil == "linear":
        lateral, axial = ("soil.slope_lateral", "soil.slope_axial")
    if given.present("soil.k2_over_k1"):
        ratio = given.get(BY_NAME["soil.k2_over_k1"])
        with np.errstate(over="ignore"):
            v[lateral] = ratio.reshape(-1, *(1,) * (v[axial].ndim - 1)) * v[axial]
        _finite(lateral, v[lateral], f"soil.k2_over_k1 * {axial}", True)
    elif lateral not in v:
        raise ConfigError(f"soil.model = {soil!r} needs {lateral} (or soil.k2_over_k1)")
    elif soil in ("layered", "table") and v[lateral].shape[1] != v[axial].shape[1]:
        raise MemberError(
            f"{lateral} must have {v[axial].shape[1]} values, got {v[lateral].shape[1]}"
        )
    if structure.tracking:
        if given.present("plan.dls"):
            v["plan.radius"] = np.asarray(radius_from_dls(given.get(BY_NAME["plan.dls"])))
        total, kickoff = np.broadcast_arrays(v["plan.total_depth"], v["plan.kickoff_depth"])
        bad = ~(total > kickoff)
        if bad.any():
            i = int(np.argmax(bad))
            raise MemberError(
                f"plan.total_depth ({total[i]:g} m) must be below plan.kickoff_depth "
                f"({kickoff[i]:g} m)",
                i if bad.size > 1 else None,
            )


def _size(v: dict, overrides) -> int:
    return len(next(iter(overrides.values()))) if overrides else 1


def _validate(raw: dict, overrides: dict[str, list] | None):
    """``(structure, name, given, v, size)``: ``raw``'s structure and name, the keys it and
    the ``overrides`` give, and every primary value resolved and checked (``(members,
    ...)`` arrays; ``size`` members)."""
    structure, name = _structure(raw)
    for key in overrides or {}:
        if key not in BY_NAME:
            raise ConfigError(f"unknown key {key}")
    given = _Given(raw, overrides, structure.soil_model)
    _exclusive(given, structure)
    v = _resolve(given, structure)
    return structure, name, given, v, _size(v, overrides)


def _load(raw: dict, overrides: dict[str, list] | None, label: str):
    structure, name, given, v, size = _validate(raw, overrides)
    batched = overrides is not None
    # Members' arrays broadcast to (size, ...); one run's squeezed to its own shape.
    if batched:
        v = {k: np.broadcast_to(a, (size, *a.shape[1:])) for k, a in v.items()}
        build = _build_batch
    else:
        v = {k: a[0] for k, a in v.items()}
        build = _build_one
    model, sc, lengths = build(structure, v)
    if given.present("drive.thrust_bar") or given.present("drive.torque_bar"):
        v = _drive_bars(given, v, sc, batched)
        model, sc, lengths = build(structure, v)
    return _finish(raw, given, structure, name, label, v, model, sc, lengths, size, batched)


@dataclasses.dataclass(frozen=True)
class Values:
    """A validated batch's primary key values, before any model is built (a design's
    traced map from variables to models starts here).

    ``v`` maps every primary numeric key to ``(members, ...)`` arrays (derived keys
    resolved, ``drive.thrust_bar``/``drive.torque_bar`` turned into N and N m); ``given``
    names the keys the configuration or the overrides gave (a key not given may follow
    another: ``damping.cy`` follows ``damping.cx``, ``soil.k2`` follows ``soil.k1`` by
    ``soil.k2_over_k1``).
    """

    structure: Structure
    v: dict
    given: frozenset
    size: int


def resolve_values(base: dict, overrides: dict[str, list] | None = None) -> Values:
    """Validate ``base`` with members' values of some keys (as `load_members`) and return
    their primary values, unbuilt."""
    raw = _without_alternatives(base, overrides or {})
    structure, _, given, v, size = _validate(raw, overrides)
    v = {k: np.broadcast_to(a, (size, *a.shape[1:])) for k, a in v.items()}
    if given.present("drive.thrust_bar") or given.present("drive.torque_bar"):
        _, sc, _ = _build_batch(structure, v)
        v = _drive_bars(given, v, sc, True)
    names = frozenset(k.name for k in KEYS if given.present(k.name))
    return Values(structure=structure, v=v, given=names, size=size)
