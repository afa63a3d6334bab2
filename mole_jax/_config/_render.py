"""The registry rendered for people: ``mole-jax config`` (TOML) and docs/configuration.md.

Both are generated from `KEYS`, so they cannot drift from what `load_run` accepts; a test
regenerates ``docs/configuration.md`` and fails when the committed file is stale.
"""

import json
import math

from ._keys import KEYS, TABLES, Key

_TITLES = {
    "robot": "the rod (paper Table 1)",
    "soil": "the regolith (Sections 2.3, 4.4; docs/model.md sections 3-4)",
    "damping": "numerical damping (Section 3.1)",
    "drive": "open-loop drive (Sections 3, 4.1): exclusive with [control] + [plan]",
    "control": "PD tracking (Eqs. 23-24; docs/model.md section 5)",
    "plan": "the planned dogleg path (Section 4.2, Fig. 13; docs/model.md section 6)",
    "solver": "numerical settings",
}


def _toml_value(value) -> str:
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, float):
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    return str(value)


def _comment(key: Key, note: str = "") -> str:
    unit = f" [{key.unit}]" if key.unit not in ("", "1") else ""
    return f"# {key.meaning}{unit}; {key.allowed()}{note}"


def _entry(key: Key, tracking: bool = True) -> list[str]:
    """A key's lines in the default configuration: a comment (meaning, unit, allowed
    values), then the key, set where the default run uses it and commented out (with an
    example or the rule of its default) where it does not."""
    active = key.applies("constant", "tracking" if tracking else "drive")
    if key.default is not None and active and not key.alternative_of:
        return [_comment(key), f"{key.short} = {_toml_value(key.default)}"]
    if key.default_rule is not None:
        return [_comment(key, f"; default: {key.default_rule}"), f"# {key.short} = ..."]
    example = key.example if key.example is not None else key.default
    note = ""
    if key.alternative_of:
        note = f"; instead of {' / '.join(key.alternative_of)}"
    elif key.soil_models is not None:
        note = f"; soil.model = {' | '.join(repr(m) for m in key.soil_models)}"
    return [_comment(key, note), f"# {key.short} = {_toml_value(example)}"]


def default_config_toml() -> str:
    """The complete default configuration as TOML: every key with its unit and allowed
    values as comments. Loading it reproduces the default run (Table 2 tracking on the
    Moon); keys the default run does not use are commented out with an example."""
    out = [
        "# mole_jax run configuration: every key, with its default (docs/configuration.md).",
        "# Units are SI unless a key says otherwise; DLS is in deg/30 m.",
        "# This is the paper's Table 2 tracking case on the Moon. For an open-loop run,",
        "# delete [control] and [plan] and uncomment [drive].",
        "",
    ]
    for key in KEYS:
        if key.table is None:
            out += _entry(key)
    for table in TABLES:
        drive = table == "drive"
        out += ["", f"{'# ' if drive else ''}[{table}]  # {_TITLES[table]}"]
        for key in KEYS:
            if key.table == table:
                lines = _entry(key, tracking=not drive)
                if drive and not lines[1].startswith("#"):
                    lines[1] = "# " + lines[1]
                out += lines
    return "\n".join(out) + "\n"


def _md_default(key: Key) -> str:
    if key.default_rule is not None:
        return key.default_rule
    if key.default is None:
        return "—"
    return f"`{_toml_value(key.default)}`"


def _md_yes(flag: bool, why: str | None) -> str:
    return "yes" if flag else f"no ({why})" if why else "no"


def configuration_markdown() -> str:
    """``docs/configuration.md``: every key of the registry, by table."""
    out = [
        "# Configuration keys",
        "",
        "<!-- Generated from the key registry (mole_jax/_config/_keys.py) by",
        "     mole-jax config --markdown > docs/configuration.md",
        "     Do not edit by hand: tests/test_registry.py fails when this file is stale. -->",
        "",
        "A run configuration is a TOML file (`mole-jax simulate run.toml`); a sweep file is",
        "a run configuration plus a `[sweep]` table of dotted keys -> value lists; a",
        "calibration study names dotted keys to fit, and a design study keys to design",
        "([design.md](design.md) lists its `[design]` table). `mole-jax config` prints the",
        "complete default configuration. Units are SI unless stated; DLS is in deg/30 m; the",
        "model behind each key is in [model.md](model.md).",
        "",
        "- **structural** keys change the compiled program (one sweep per value); every",
        "  other key is data: a new value reuses the compiled solve.",
        "- A **derived** key stands for another (give one or the other); sweeping it",
        "  replaces its alternative in the base.",
        "- `[drive]` (open loop) and `[control]` + `[plan]` (PD tracking) are exclusive;",
        "  with neither, the run tracks the default plan.",
        "",
    ]
    header = "| key | unit | default | allowed | sweepable | fittable | designable | meaning |"
    rule = "|---|---|---|---|---|---|---|---|"
    groups = [("top level", [k for k in KEYS if k.table is None])]
    groups += [(f"[{t}]: {_TITLES[t]}", [k for k in KEYS if k.table == t]) for t in TABLES]
    for title, keys in groups:
        out += [f"## {title}", "", header, rule]
        for k in keys:
            meaning = k.meaning
            extras = []
            if k.structural:
                extras.append("structural")
            if k.alternative_of:
                extras.append(f"derived: instead of {', '.join(k.alternative_of)}")
            if k.soil_models is not None:
                extras.append("soil.model " + " / ".join(k.soil_models))
            if extras:
                meaning += f" ({'; '.join(extras)})"
            cells = [
                f"`{k.name}`",
                k.unit or "—",
                _md_default(k),
                k.allowed(),
                _md_yes(k.sweepable, k.not_sweepable),
                _md_yes(k.fittable, k.not_fittable),
                _md_yes(k.designable, k.why_not_designable),
                meaning,
            ]
            out.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
        out.append("")
    return "\n".join(out)
