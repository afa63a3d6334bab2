"""Fuzzing the input files: configurations, sweep files, design studies, calibration
studies and reference CSVs, generated at random (hypothesis) and each loaded as the
command line loads it.

The property, for every generated file: the loader returns a validated object (a valid
run; nothing is solved), or raises `mole_jax.ConfigError` whose message is one line and
names the file. Any other exception (a ``TypeError`` from deep inside, say) is a
finding; so is a message over several lines or one that does not say which file. Where a
CSV error names a line, that line of the file must hold what the message says it holds.

The generators (`configs`, `sweep_files`, `design_studies`, `calibration_studies`,
`reference_csvs`) draw tables and keys (valid, misspelt, from another table, structural),
values of every type (numbers in and out of their bounds, non-finite ones, strings,
booleans, lists, lists of lists, tables), derived keys beside the keys they stand for,
and CSVs with wrong columns, units rows, non-monotone and duplicated times, text in
number cells, ragged rows and blank lines. ``tests/test_fuzz.py`` runs a bounded,
seeded number of them in the suite; this script runs many, once, and collects every
distinct finding (each is then fixed and kept as a regression case in
``tests/test_fuzz.py``)::

    python benchmarks/fuzz_inputs.py                    # 2,000 examples of each kind
    python benchmarks/fuzz_inputs.py --examples 200 --kinds config,csv --seed 1
    python benchmarks/fuzz_inputs.py --cli               # also the CLI on rejected files

``--cli`` runs ``mole-jax`` (in this process) on every rejected file: exit status 2,
one line on stderr naming the file, nothing written. Exit status 1 if anything was found.
"""

import argparse
import collections
import contextlib
import io
import json
import math
import pathlib
import re
import sys
import tempfile
import time
import traceback

import hypothesis
from hypothesis import HealthCheck, given, settings, strategies as st

import mole_jax as mj
from mole_jax._config._keys import BY_NAME, KEYS, SOIL_MODELS, TABLES

# --------------------------------------------------------------------------------------
# Writing TOML (the standard library reads it, but does not write it)
# --------------------------------------------------------------------------------------


def toml_value(v) -> str:
    """One value as TOML: numbers (``inf``, ``nan`` included), strings, booleans,
    arrays and inline tables."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"no TOML for {v!r}")


def toml_text(raw: dict) -> str:
    """A document: top-level values first, then one ``[table]`` per dict (arrays of
    tables, ``[[name]]``, for lists of dicts under the key ``reference``/``constraint``)."""
    lines = [f"{json.dumps(k)} = {toml_value(v)}" for k, v in raw.items() if not _is_table(k, v)]
    for k, v in raw.items():
        if isinstance(v, dict):
            lines += _table_lines([k], v)
        elif _is_table(k, v):
            for t in v:
                lines.append(f"[[{json.dumps(k)}]]")
                lines += [f"{json.dumps(a)} = {toml_value(b)}" for a, b in t.items()]
    return "\n".join(lines) + "\n"


def _is_table(k, v) -> bool:
    return isinstance(v, dict) or (
        isinstance(v, list) and bool(v) and all(isinstance(t, dict) for t in v)
    )


def _table_lines(path: list[str], table: dict) -> list[str]:
    head = ".".join(json.dumps(p) for p in path)
    lines = [f"[{head}]"]
    subtables = []
    for k, v in table.items():
        if isinstance(v, dict) and v:
            subtables.append((k, v))
        elif isinstance(v, list) and v and all(isinstance(t, dict) for t in v):
            subtables.append((k, v))
        else:
            lines.append(f"{json.dumps(k)} = {toml_value(v)}")
    for k, v in subtables:
        if isinstance(v, dict):
            lines += _table_lines([*path, k], v)
        else:
            for t in v:
                lines.append(f"[[{'.'.join(json.dumps(p) for p in [*path, k])}]]")
                lines += [f"{json.dumps(a)} = {toml_value(b)}" for a, b in t.items()]
    return lines


# --------------------------------------------------------------------------------------
# Values and keys
# --------------------------------------------------------------------------------------

_TEXT = st.text(alphabet="abcdefghijklmnopqrstuvwxyz_ .0123456789-", max_size=12)
_EDGE = [0.0, -0.0, -1.0, 1.0, 1e-300, -1e-300, 1e300, -1e300, math.inf, -math.inf, math.nan]


def _misspelt(word: str):
    """``word`` with one letter dropped, doubled, swapped or changed."""
    if not word:
        return st.just("x")

    @st.composite
    def draw_it(draw):
        i = draw(st.integers(0, len(word) - 1))
        how = draw(st.sampled_from(["drop", "double", "swap", "change", "case"]))
        if how == "drop":
            return word[:i] + word[i + 1 :] or "x"
        if how == "double":
            return word[: i + 1] + word[i:]
        if how == "swap" and i + 1 < len(word):
            return word[:i] + word[i + 1] + word[i] + word[i + 2 :]
        if how == "case":
            return word.upper()
        return word[:i] + draw(st.sampled_from("aeiosx")) + word[i + 1 :]

    return draw_it()


#: Positive numbers far from any default, which most bounds allow: what reaches the code
#: past validation (a tiny save interval, a huge duration).
_FAR = [5e-324, 1e-300, 1e-12, 1e12, 1e300, 1.7e308]


def _scaled(default: float):
    """Numbers around a default (a decade or so either way), simple ones, and now and then
    one far away (`_FAR`)."""
    base = abs(default) if isinstance(default, int | float) and default else 1.0
    near = st.one_of(
        st.floats(-2.0, 2.0).map(lambda e: float(base * 10.0**e)),
        st.integers(1, 100),
        st.sampled_from([0.5, 1.0, 2.0, 10.0]),
    )
    return _mostly(near, st.sampled_from(_FAR), 10)


@st.composite
def _mostly(draw, good, bad, odds: int = 12):
    """``good`` but for one draw in ``odds``, which is ``bad``."""
    return draw(bad if _rarely(draw, odds - 1) else good)


def _rarely(draw, k: int) -> bool:
    """True one draw in ``k + 1``: at 1, not 0, which hypothesis draws more often (its
    simplest value)."""
    return draw(st.integers(0, k)) == 1


def _any_number():
    return st.one_of(
        st.sampled_from(_EDGE),
        st.floats(allow_nan=True, allow_infinity=True),
        st.integers(-(10**6), 10**6),
    )


def _junk():
    """Values of a type no key takes (or takes only sometimes)."""
    return st.one_of(
        _TEXT,
        st.booleans(),
        st.just([]),
        st.lists(_TEXT, max_size=2),
        st.dictionaries(_TEXT, st.integers(0, 3), max_size=2),
        st.lists(st.lists(st.floats(-1, 1), max_size=2), max_size=2),
        st.integers(-(2**70), 2**70),
    )


def _list_value(key, n: int | None):
    inner = _scaled(key.default[0] if isinstance(key.default, list) else key.example or 1.0)
    sizes = st.integers(0, 5) if n is None else _mostly(st.just(n), st.sampled_from([n - 1, n + 1]))
    return sizes.flatmap(
        lambda k: st.lists(
            _mostly(inner, st.one_of(_any_number(), _junk()), 20), min_size=k, max_size=k
        )
    )


def value_for(key, soil_model: str = "constant", n: int | None = None):
    """Values for ``key``: mostly valid ones, then out-of-bounds, non-finite and wrong
    types. ``n``: a list key's expected length."""
    if key.kind == "choice":
        choices = list(key.choices)
        return _mostly(
            st.sampled_from(choices),
            st.one_of(st.sampled_from(choices).flatmap(_misspelt), _junk(), _any_number()),
        )
    if key.kind == "integer":
        return _mostly(
            st.integers(1, 2000),
            st.one_of(
                st.integers(-3, 3),
                st.integers(10**6, 10**20),
                st.floats(1, 1000),
                st.booleans(),
                _TEXT,
            ),
        )
    if key.kind == "string":
        return _mostly(_TEXT, st.one_of(_any_number(), _junk()))
    if key.kind == "gravity":
        return _mostly(
            st.one_of(st.sampled_from(["moon", "earth", "mars", "Moon"]), _scaled(1.62)),
            st.one_of(
                st.sampled_from(["moon", "earth", "mars"]).flatmap(_misspelt),
                _any_number(),
                _junk(),
            ),
        )
    if key.is_list(soil_model) or key.length is not None:
        length = 3 if key.length == 3 else n
        return _mostly(_list_value(key, length), st.one_of(_any_number(), _junk()))
    default = key.default if key.default is not None else key.example
    return _mostly(
        _scaled(default if isinstance(default, int | float) else 1.0),
        st.one_of(_any_number(), _junk()),
    )


#: Keys by table, every one (so that misspellings and keys of other soil models occur).
_BY_TABLE = {t: [k for k in KEYS if k.table == t] for t in TABLES}


@st.composite
def _table(draw, table: str, soil_model: str, n: int | None, tracking: bool, clean: bool):
    """One table's keys and values: a few keys of the table (mostly those of its soil
    model and mode, now and then any), now and then a misspelt one or another table's
    (never where ``clean``)."""
    keys = _BY_TABLE[table]
    mode = "tracking" if tracking else "drive"
    fitting = [k for k in keys if k.applies(soil_model, mode)] or keys
    pool = st.sampled_from(fitting) if clean else _mostly(st.sampled_from(fitting),
                                                          st.sampled_from(keys), 6)  # fmt: skip
    out = {}
    for key in draw(st.lists(pool, max_size=4, unique_by=lambda k: k.name)):
        if key.structural and key.name == "soil.model":
            continue  # drawn with the structure
        out[key.short] = draw(value_for(key, soil_model, n))
    if clean:
        return out
    if _rarely(draw, 9):
        key = draw(st.sampled_from(keys))
        out[draw(_misspelt(key.short))] = draw(value_for(key, soil_model, n))
    if _rarely(draw, 14):
        other = draw(st.sampled_from([k for k in KEYS if k.table and k.table != table]))
        out[other.short] = draw(value_for(other, soil_model, n))
    return out


@st.composite
def configs(draw, *, max_tables: int = 4, clean: bool | None = None) -> dict:
    """A run configuration as a dict: a structure (soil model, open loop or tracking),
    some of its tables with some keys each, now and then a top-level key, a misspelt
    table, or a table that is not a table (never where ``clean``, which is drawn where
    None)."""
    if clean is None:
        clean = _rarely(draw, 2)
    raw: dict = {}
    soil_model = draw(st.sampled_from([*SOIL_MODELS, "constant", "constant"]))
    n = draw(st.integers(2, 4))  # layers (layered) or depths (table)
    tracking = draw(st.booleans())
    tables = [t for t in TABLES if t != ("drive" if tracking else "plan")]
    if not tracking:
        tables = [t for t in tables if t != "control"]
    chosen = draw(st.lists(st.sampled_from(tables), max_size=max_tables, unique=True))
    if soil_model != "constant" or draw(st.booleans()):
        chosen = ["soil", *[t for t in chosen if t != "soil"]]
    if not tracking:
        chosen = ["drive", *[t for t in chosen if t != "drive"]]
    for t in chosen:
        raw[t] = draw(_table(t, soil_model, n, tracking, clean))
    if "soil" in raw:
        if soil_model != "constant" or _rarely(draw, 3):
            raw["soil"]["model"] = soil_model
        if soil_model in ("layered", "table") and not _rarely(draw, 4):
            depths = sorted(draw(st.lists(st.floats(0.5, 20.0), min_size=n, max_size=n)))
            if soil_model == "layered":
                raw["soil"].setdefault("interfaces", depths[: n - 1])
                stiff = [draw(_scaled(1e4)) for _ in range(n)]
            else:
                raw["soil"].setdefault("depth", depths)
                stiff = [draw(_scaled(1e4)) for _ in range(n)]
            raw["soil"].setdefault("k1", stiff)
            if draw(st.booleans()):
                raw["soil"].setdefault("k2", list(stiff))
            else:
                raw["soil"].setdefault("k2_over_k1", draw(_scaled(1.0)))
        if soil_model == "linear" and not _rarely(draw, 4):
            raw["soil"].setdefault("slope_axial", draw(_scaled(1e3)))
            raw["soil"].setdefault("slope_lateral", draw(_scaled(1e3)))
    # Derived keys beside what they stand for: give one or the other, never both.
    if tracking and _rarely(draw, 5):
        raw.setdefault("plan", {})["dls"] = draw(value_for(BY_NAME["plan.dls"]))
    if not tracking and _rarely(draw, 5):
        raw["drive"]["thrust_bar"] = draw(value_for(BY_NAME["drive.thrust_bar"]))
    for top in ("gravity", "name"):
        if _rarely(draw, 5):
            raw[top] = draw(value_for(BY_NAME[top]))
    if clean:
        return raw
    if _rarely(draw, 19):
        raw[draw(st.sampled_from([*TABLES, "gravity"]).flatmap(_misspelt))] = {}
    if _rarely(draw, 29):
        raw[draw(st.sampled_from(TABLES))] = draw(_junk())
    return raw


_SWEEPABLE = [k for k in KEYS if k.sweepable]


@st.composite
def _axis_values(draw, key, soil_model: str, n: int):
    if _rarely(draw, 14):
        return draw(st.one_of(_any_number(), _TEXT, st.just([])))  # not a list of values
    k = draw(st.integers(1, 3))
    return [draw(value_for(key, soil_model, n)) for _ in range(k)]


@st.composite
def sweep_files(draw) -> dict:
    """A sweep file: a configuration plus a ``[sweep]`` table of one to three axes
    (sweepable keys, now and then one that is not, misspelt, or nested as a table), a
    mode and the options, each of any type now and then."""
    raw = draw(configs(max_tables=3, clean=not _rarely(draw, 3)))
    soil = raw.get("soil", {})
    soil_model = soil.get("model", "constant") if isinstance(soil, dict) else "constant"
    soil_model = soil_model if soil_model in SOIL_MODELS else "constant"
    n = 3
    sweep: dict = {}
    for key in draw(st.lists(st.sampled_from(_SWEEPABLE), min_size=1, max_size=3,
                             unique_by=lambda k: k.name)):  # fmt: skip
        sweep[key.name] = draw(_axis_values(key, soil_model, n))
    if _rarely(draw, 7):
        key = draw(st.sampled_from(KEYS))
        sweep[draw(st.one_of(st.just(key.name), _misspelt(key.name)))] = draw(
            _axis_values(key, soil_model, n)
        )
    if _rarely(draw, 9):  # nested: [sweep.plan] radius = [...]
        key = draw(st.sampled_from([k for k in _SWEEPABLE if k.table]))
        sweep[key.table] = {draw(st.one_of(st.just(key.short), _misspelt(key.short))): draw(
            _axis_values(key, soil_model, n))}  # fmt: skip
    if _rarely(draw, 3):
        sweep["mode"] = draw(_mostly(st.sampled_from(["grid", "zip"]), _junk(), 4))
    for opt, good in (("num_save", st.integers(2, 50)), ("chunk_size", st.integers(1, 8)),
                      ("summaries_only", st.booleans())):  # fmt: skip
        if _rarely(draw, 5):
            sweep[opt] = draw(_mostly(good, st.one_of(_any_number(), _junk()), 4))
    raw["sweep"] = sweep
    if _rarely(draw, 49):
        raw["sweep"] = draw(_junk())
    return raw


_METRIC_NAMES = None


def _metrics():
    global _METRIC_NAMES
    if _METRIC_NAMES is None:
        from mole_jax._design._metrics import METRICS

        _METRIC_NAMES = list(METRICS)
    return _METRIC_NAMES


_DESIGNABLE = None


def _designable():
    global _DESIGNABLE
    if _DESIGNABLE is None:
        _DESIGNABLE = [k for k in KEYS if k.designable]
    return _DESIGNABLE


@st.composite
def _bounds(draw, key):
    """A design variable's bounds: mostly ``[lo, hi]`` about its default, now and then a
    table, reversed, one-sided, out of the key's bounds or of another type."""
    d = key.default[0] if isinstance(key.default, list) else key.default
    d = float(d) if isinstance(d, int | float) and d else 1.0
    lo = draw(_mostly(st.floats(0.1, 0.9).map(lambda f: d * f), _any_number(), 6))
    hi = draw(_mostly(st.floats(1.1, 10.0).map(lambda f: d * f), _any_number(), 6))
    if d < 0:
        lo, hi = hi, lo
    form = draw(st.integers(0, 7))
    if form == 0:
        table = {"min": lo, "max": hi}
        if draw(st.booleans()):
            table["scale"] = draw(_mostly(st.sampled_from(["log", "linear"]), _TEXT, 4))
        return table
    if form == 1:
        return draw(st.one_of(st.lists(_scaled(1.0), max_size=3), _junk(), st.just([hi, lo])))
    return [lo, hi]


@st.composite
def design_studies(draw) -> dict:
    """A design study: a configuration plus a ``[design]`` table (objective, variables,
    constraints, scenarios, options), each part now and then wrong."""
    raw = draw(configs(max_tables=3, clean=not _rarely(draw, 3)))
    design: dict = {}
    sense = draw(_mostly(st.sampled_from(["minimize", "maximize"]), st.just("minimise")))
    metric = draw(st.sampled_from(_metrics()))
    design[sense] = draw(_mostly(st.just(metric), st.one_of(_misspelt(metric), _any_number())))
    variables = {}
    for key in draw(st.lists(st.sampled_from(_designable()), min_size=1, max_size=2,
                             unique_by=lambda k: k.name)):  # fmt: skip
        name = key.name
        if key.is_list("constant") and draw(st.booleans()):
            name = f"{name}[{draw(st.integers(0, 3))}]"
        elif _rarely(draw, 19):
            name = draw(_misspelt(name))
        variables[name] = draw(_bounds(key))
    if not _rarely(draw, 19):
        design["variables"] = variables
    if draw(st.booleans()):
        constraints = []
        for _ in range(draw(st.integers(1, 2))):
            c: dict = {"metric": draw(st.one_of(st.sampled_from(_metrics()), _TEXT))}
            for side in draw(st.lists(st.sampled_from(["max", "min", "maxx"]), max_size=2,
                                      unique=True)):  # fmt: skip
                c[side] = draw(st.one_of(_scaled(1.0), _any_number(), _junk()))
            constraints.append(c)
        design["constraint"] = constraints
    if _rarely(draw, 3):
        key = draw(st.sampled_from(_SWEEPABLE))
        design["scenarios"] = {key.name: draw(_axis_values(key, "constant", 3))}
        if draw(st.booleans()):
            design["scenarios"]["mode"] = draw(st.sampled_from(["grid", "zip", "zap"]))
    for opt, good in (("starts", st.integers(1, 4)), ("seed", st.integers(0, 9)),
                      ("lockstep", st.booleans()), ("num_save", st.integers(2, 50)),
                      ("max_iterations", st.integers(1, 200)),
                      ("tolerance", st.floats(1e-12, 1e-2)),
                      ("temperature", st.lists(st.floats(1e-5, 1e-1), min_size=1, max_size=2)),
                      ("aggregate", st.sampled_from(["mean", "max"]))):  # fmt: skip
        if _rarely(draw, 7):
            design[opt] = draw(_mostly(good, st.one_of(_any_number(), _junk()), 4))
    if _rarely(draw, 29):
        design[draw(_misspelt("constraint"))] = []
    raw["design"] = design
    return raw


# --------------------------------------------------------------------------------------
# Reference CSVs and calibration studies
# --------------------------------------------------------------------------------------

_COLUMNS = ["t", "x", "y", "theta", "P", "F", "M"]


@st.composite
def reference_csvs(draw) -> str:
    """A reference CSV's text: a header (the channels, now and then a wrong, duplicated,
    padded or missing column), now and then a units row, and rows whose times are
    increasing, or not (decreasing, duplicated, negative), with now and then text, an
    empty cell, NaN or inf in a number cell, a row too short or too long, a blank line."""
    cols = draw(st.lists(st.sampled_from(_COLUMNS), min_size=1, max_size=5, unique=True))
    if not _rarely(draw, 3):
        cols = ["t", *[c for c in cols if c != "t"]]
    if _rarely(draw, 9):
        cols.append(draw(st.sampled_from(["T", " t", "x ", "time", "z", "", "x"])))
    header = ",".join(cols)
    lines = [header]
    if _rarely(draw, 7):
        units = {"t": "s", "x": "m", "y": "m", "theta": "rad", "P": "N", "F": "N", "M": "N m"}
        lines.append(",".join(units.get(c, "1") for c in cols))
    n = draw(st.integers(0, 12)) if _rarely(draw, 9) else draw(st.integers(2, 12))
    step = draw(st.sampled_from([0.5, 1.0, 10.0, 1e-3]))
    times = [i * step for i in range(n)]
    how = draw(st.integers(0, 9))
    if n >= 2 and how == 1:
        i = draw(st.integers(1, n - 1))
        times[i] = times[i - 1]  # duplicated time
    elif n >= 2 and how == 2:
        i, j = sorted(draw(st.lists(st.integers(0, n - 1), min_size=2, max_size=2, unique=True)))
        times[i], times[j] = times[j], times[i]  # not monotone
    elif n >= 1 and how == 3:
        times[0] = -step  # before the run's start
    for t in times:
        cells = [repr(t) if c == "t" else repr(draw(st.floats(-1.0, 1.0))) for c in cols]
        if _rarely(draw, 59):
            j = draw(st.integers(0, len(cells) - 1))
            cells[j] = draw(st.sampled_from(["abc", "", " ", "nan", "inf", "-inf", "1,5",
                                             "1e", "0x10", '"2.0"', "NaN"]))  # fmt: skip
        if _rarely(draw, 79):
            cells = cells[: draw(st.integers(0, max(len(cells) - 1, 0)))]
        if _rarely(draw, 79):
            cells.append("9")
        lines.append(",".join(cells))
        if _rarely(draw, 29):
            lines.append(draw(st.sampled_from(["", ",,", " "])))
    return "\n".join(lines) + "\n"


@st.composite
def calibration_studies(draw) -> tuple[dict, str]:
    """A calibration study (``[fit]`` and one ``[[reference]]`` whose ``data`` is
    ``ref.csv``, no config: Table 2) and the CSV's text."""
    fit: dict = {}
    fittable = [k.name for k in KEYS if k.fittable]
    if not _rarely(draw, 19):
        params = draw(st.lists(_mostly(st.sampled_from(fittable),
                                       st.sampled_from(fittable).flatmap(_misspelt), 8),
                               min_size=1, max_size=2, unique=True))  # fmt: skip
        fit["parameters"] = params
    for opt, good in (("optimizer", st.sampled_from(["lm", "adam", "lbfgs"])),
                      ("steps", st.integers(1, 100)), ("robust", st.booleans()),
                      ("profile", st.sampled_from(["none", "all", "poor"])),
                      ("ftol", st.floats(1e-12, 1e-3))):  # fmt: skip
        if _rarely(draw, 5):
            fit[opt] = draw(_mostly(good, st.one_of(_any_number(), _junk()), 4))
    ref: dict = {"data": "ref.csv"}
    if _rarely(draw, 5):
        ref["channels"] = draw(st.lists(st.sampled_from([*_COLUMNS[1:], "z"]), max_size=3))
    if _rarely(draw, 5):
        ref["missing"] = draw(st.one_of(st.sampled_from(["ignore", "error"]), _TEXT))
    if _rarely(draw, 7):
        ref["weight"] = draw(st.one_of(_scaled(1.0), _any_number(), _junk()))
    if _rarely(draw, 9):
        ref[draw(_misspelt("weight"))] = 1.0
    study = {"fit": fit, "reference": [ref]}
    if _rarely(draw, 14):
        study["reference"] = draw(_junk())
    return study, draw(reference_csvs())


# --------------------------------------------------------------------------------------
# The properties
# --------------------------------------------------------------------------------------


class Finding(AssertionError):
    """A violated property: ``kind`` says which, the message says how."""

    def __init__(self, kind: str, message: str):
        super().__init__(f"{kind}: {message}")
        self.kind = kind


def check_error(e: Exception, path: pathlib.Path) -> None:
    """A loader's error: a `ConfigError` of one line that names the file."""
    if not isinstance(e, mj.ConfigError):
        where = traceback.extract_tb(e.__traceback__)[-1]
        raise Finding(
            "unexpected exception",
            f"{type(e).__name__}: {e} (at {pathlib.Path(where.filename).name}:{where.lineno})",
        ) from e
    text = str(e)
    if "\n" in text:
        raise Finding("message over several lines", repr(text))
    if path.name not in text:
        raise Finding("message does not name the file", text)


def _load(fn, path: pathlib.Path, also=None):
    """``fn(path)``: the validated object, or None after checking the error (and
    ``also(error, path)``)."""
    try:
        return fn(path)
    except Exception as e:  # noqa: BLE001 (the property: what is raised)
        check_error(e, path)
        if also is not None:
            also(e, path)
        REJECTIONS[re.sub(r"[-+]?\d[\d.e+-]*", "N", str(e).replace(str(path), "FILE"))[:90]] += 1
        return None


#: How often each error (numbers blanked) was seen: ``--errors`` prints the commonest.
REJECTIONS: collections.Counter = collections.Counter()


def check_config(folder: pathlib.Path, raw: dict):
    """A configuration file: `mole_jax.load_run`'s `RunConfig`, or a named error."""
    path = folder / "run.toml"
    path.write_text(toml_text(raw))
    return path, _load(mj.load_run, path)


def check_sweep(folder: pathlib.Path, raw: dict):
    """A sweep file: `mole_jax.load_sweep` and `prepare` (members validated and built
    as a batch, nothing solved), or a named error."""
    from mole_jax._sweep import prepare

    path = folder / "sweep.toml"
    path.write_text(toml_text(raw))
    return path, _load(lambda p: prepare(mj.load_sweep(p)), path)


def check_design(folder: pathlib.Path, raw: dict):
    """A design study: `mole_jax.load_design`'s `DesignStudy`, or a named error."""
    path = folder / "study.toml"
    path.write_text(toml_text(raw))
    return path, _load(mj.load_design, path)


def check_csv(folder: pathlib.Path, text: str):
    """A reference CSV: prepared for a fit (columns read, times checked) against the
    default run, or a named error; a line the message names holds what it says."""
    from mole_jax._calibrate._references import prepare_reference

    path = folder / "ref.csv"
    path.write_text(text)
    got = _load(lambda p: prepare_reference(mj.Reference(None, p), 0, []), path, check_line)
    return path, got


def check_study(folder: pathlib.Path, example: tuple[dict, str]):
    """A calibration study: `mole_jax.load_study` and each reference prepared (data and
    configuration read and checked; nothing fitted), or a named error."""
    from mole_jax._calibrate._references import prepare_reference

    study, text = example
    path = folder / "study.toml"
    path.write_text(toml_text(study))
    (folder / "ref.csv").write_text(text)

    def load(p):
        s = mj.load_study(p)
        try:
            return [prepare_reference(r, i, []) for i, r in enumerate(s.references)]
        except mj.ConfigError as e:  # as the CLI names it
            raise mj.ConfigError(f"{p}: {e}") from None

    return path, _load(load, path)


def check_line(e: mj.ConfigError, path: pathlib.Path) -> None:
    """Where a CSV error says ``line N``, line N of the file is not blank, and holds the
    cell the message quotes (``not a number: 'abc'``) or the time it names."""
    text = str(e)
    m = re.search(r"\bline (\d+)", text)
    if not m:
        return
    lines = path.read_text().split("\n")
    n = int(m.group(1))
    if not 1 <= n <= len(lines) or not lines[n - 1].strip(", "):
        raise Finding("CSV error names a wrong line", f"{text} (the file has {len(lines)} lines)")
    quoted = re.search(r"not a number: '([^']*)'", text)
    if quoted and quoted.group(1) not in lines[n - 1]:
        raise Finding("CSV error names a wrong line", f"{text}; line {n} is {lines[n - 1]!r}")


# --------------------------------------------------------------------------------------
# The command line on rejected files
# --------------------------------------------------------------------------------------

_COMMANDS = {"config": "simulate", "sweep": "sweep", "design": "design", "study": "calibrate",
             "csv": "calibrate"}  # fmt: skip


def check_cli(kind: str, path: pathlib.Path, folder: pathlib.Path) -> None:
    """``mole-jax CMD FILE --out DIR`` (in this process) on a rejected file: exit status
    2, one line on stderr naming the file, nothing written."""
    from mole_jax.cli import main

    if kind == "csv":  # through a study naming the CSV
        study = folder / "csv_study.toml"
        study.write_text(toml_text({"fit": {"parameters": ["soil.k1"]},
                                    "reference": [{"data": path.name}]}))  # fmt: skip
        path = study
    out = folder / "out"
    before = sorted(p.name for p in folder.iterdir())
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main([_COMMANDS[kind], str(path), "--out", str(out), "--quiet"])
    lines = err.getvalue().strip().splitlines()
    if code != 2 or len(lines) != 1 or not lines[0].startswith(f"mole-jax {_COMMANDS[kind]}: "):
        raise Finding("CLI", f"exit status {code}, stderr {err.getvalue()!r}")
    if path.name not in lines[0]:
        raise Finding("CLI message does not name the file", lines[0])
    after = sorted(p.name for p in folder.iterdir())
    if after != before:
        raise Finding("CLI wrote something", f"{sorted(set(after) - set(before))}")


# --------------------------------------------------------------------------------------
# The long run
# --------------------------------------------------------------------------------------

KINDS = {
    "config": (configs, check_config),
    "sweep": (sweep_files, check_sweep),
    "design": (design_studies, check_design),
    "study": (calibration_studies, check_study),
    "csv": (reference_csvs, check_csv),
}


def _signature(f: Finding) -> str:
    """What tells two findings apart: their kind and message, numbers and quoted text
    blanked."""
    text = re.sub(r"'[^']*'|\"[^\"]*\"", "'…'", str(f))
    text = re.sub(r"[-+]?\d[\d.e+-]*", "N", text)
    return text[:160]


def run_kind(kind: str, examples: int, seed: int, cli: bool) -> dict:
    """``examples`` generated files of ``kind``; every distinct finding, with the first
    example that showed it, and the counts of valid and rejected files."""
    strategy, check = KINDS[kind]
    findings: dict[str, tuple[str, str]] = {}
    counts = collections.Counter()

    @settings(max_examples=examples, derandomize=False, database=None, deadline=None,
              suppress_health_check=list(HealthCheck))  # fmt: skip
    @given(strategy())
    def one(example):
        with tempfile.TemporaryDirectory() as tmp:
            folder = pathlib.Path(tmp)
            try:
                path, got = check(folder, example)
                counts["valid" if got is not None else "rejected"] += 1
                if got is None and cli:
                    check_cli(kind, path, folder)
            except Finding as f:
                counts["findings"] += 1
                sig = _signature(f)
                if sig not in findings:
                    findings[sig] = (str(f), repr(example))

    hypothesis.seed(seed)(one)()
    return {"counts": dict(counts), "findings": findings}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--examples", type=int, default=2000, help="examples of each kind")
    p.add_argument("--kinds", default=",".join(KINDS), help="comma-separated: " + ", ".join(KINDS))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cli", action="store_true", help="also the CLI on each rejected file")
    p.add_argument("--json", type=pathlib.Path, help="write the findings here")
    p.add_argument(
        "--errors",
        type=int,
        default=0,
        metavar="N",
        help="print the N commonest errors of each kind (how the files fail)",
    )
    args = p.parse_args(argv)
    report = {}
    found = 0
    for kind in args.kinds.split(","):
        start = time.perf_counter()
        REJECTIONS.clear()
        r = run_kind(kind, args.examples, args.seed, args.cli)
        r["wall_s"] = round(time.perf_counter() - start, 1)
        report[kind] = r
        found += len(r["findings"])
        print(f"{kind}: {r['counts']} in {r['wall_s']} s; {len(r['findings'])} distinct findings")
        for text, k in REJECTIONS.most_common(args.errors):
            print(f"  {k:5d} x {text}")
        for message, example in r["findings"].values():
            print(f"  - {message}\n    example: {example[:600]}")
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
