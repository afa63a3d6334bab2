"""The key registry: one source of truth for every configuration key.

What it must guarantee: the docs and ``mole-jax config`` are generated from it (and
current); a batch of members built from arrays equals the members loaded one by one;
defaults are the constructors' own; derived keys resolve the same way in both paths.
"""

import dataclasses
import pathlib
import re
import tomllib

import jax
import numpy as np
import pytest

import mole_jax as mj
from mole_jax import _config
from mole_jax._config import BY_NAME, KEYS, MemberError, load_members, load_run

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_configuration_md_is_current():
    path = ROOT / "docs" / "configuration.md"
    assert path.read_text() == _config.configuration_markdown(), (
        "docs/configuration.md is stale: regenerate it (see its header)"
    )


# The paper's Table 1 rod, written out here (not read from the registry): unit, default.
TABLE_1 = {
    "robot.mass": ("kg", 1.0),
    "robot.length": ("m", 1.0),
    "robot.diameter": ("m", 0.08),
    "robot.lateral_arm": ("m", 0.8),
    "robot.a_over_b": ("1", 0.25),
}


def _documented(text: str) -> dict:
    """The key tables of the markdown read back: key -> (unit, literal default or None)."""
    rows = {}
    for m in re.finditer(r"^\| `([^`]+)` \| ([^|]*) \| ([^|]*) \|", text, re.MULTILINE):
        assert m[1] not in rows, f"{m[1]} is documented twice"
        default = m[3].strip()
        literal = len(default) > 2 and default[0] == default[-1] == "`"
        value = tomllib.loads(f"v = {default[1:-1]}")["v"] if literal else None
        rows[m[1]] = (m[2].strip(), value)
    return rows


def _flat(tree: dict, prefix: str = ""):
    for name, value in tree.items():
        if isinstance(value, dict):
            yield from _flat(value, f"{prefix}{name}.")
        else:
            yield f"{prefix}{name}", value


def test_configuration_md_documents_the_loaders_defaults():
    """Read back, the tables state Table 1, and every value the loader resolves for a
    default tracking run, an open-loop run and each soil model is a documented key whose
    documented default (where it is a literal) is the one the loader used."""
    rows = _documented(_config.configuration_markdown())
    for name, fact in TABLE_1.items():
        assert rows[name] == fact, name
    layered = {"model": "layered", "interfaces": [1.0], "k1": [1.0, 2.0], "k2": [1.0, 2.0]}
    runs = [None, {"drive": {}}, {"soil": {"model": "linear"}}, {"soil": layered}]
    # What the loader reports about a plan, not a key one sets.
    reported = {"plan.path_length", "plan.warnings"}
    for raw in runs:
        given = dict(_flat(raw or {}))
        for name, value in _flat(load_run(raw).resolved):
            if name in reported:
                continue
            assert name in rows, f"{name} is resolved but not documented"
            default = rows[name][1]
            if default is not None and name not in given:
                assert value == pytest.approx(default), name


def test_default_toml_has_every_key_and_loads_as_the_default_run():
    text = _config.default_config_toml()
    for key in KEYS:
        assert f"{key.short} = " in text, key.name
    cfg, default = load_run(tomllib.loads(text), name="default"), load_run(None)
    assert cfg.structure == default.structure
    np.testing.assert_array_equal(cfg.ts, default.ts)
    for a, b in zip(jax.tree.leaves(cfg.model), jax.tree.leaves(default.model), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert cfg.resolved == default.resolved


def test_every_commented_example_loads():
    """Each key the default run leaves out loads with its documented example, in a
    configuration where it applies."""
    contexts = {
        "soil.interfaces": {"soil": {"model": "layered", "k1": [1.0, 100.0, 1.0],
                                     "k2": [0.5, 50.0, 0.5]}},
        "soil.transition_width": {"soil": {"model": "layered", "interfaces": [2.0, 7.3],
                                           "k1": [1.0, 100.0, 1.0], "k2": [0.5, 50.0, 0.5]}},
        "soil.depth": {"soil": {"model": "table", "k1": [1.0, 2.0, 3.0], "k2": [1.0, 1.0, 1.0]}},
        "soil.slope_axial": {"soil": {"model": "linear"}},
        "soil.slope_lateral": {"soil": {"model": "linear"}},
        "soil.k2_over_k1": {},
    }  # fmt: skip
    for key in KEYS:
        value = key.example if key.example is not None else key.default
        if key.name not in contexts and (value is None or key.default is not None):
            continue
        raw = dict(contexts.get(key.name, {}))
        if key.mode == "drive":
            raw["drive"] = {}
        table, short = key.name.split(".")
        raw.setdefault(table, {})
        raw[table] = {**raw[table], short: value}
        if key.name == "soil.k2_over_k1":
            raw[table] = {"k2_over_k1": value}
        load_run(raw, name=key.name)


def test_defaults_are_the_constructors_own():
    assert BY_NAME["damping.cx"].default == float(mj.Damping().cx)
    assert BY_NAME["damping.ctheta"].default == float(mj.Damping().ctheta)
    assert BY_NAME["robot.a_over_b"].default == float(mj.Robot().a_over_b)
    assert BY_NAME["soil.k1"].default == float(mj.ConstantProfile().k1)
    assert BY_NAME["control.kp"].default == list(mj.TABLE2_KP)
    assert BY_NAME["solver.method"].default == "rodas4p2"
    assert BY_NAME["gravity"].default == "moon"


def test_registry_is_consistent():
    for key in KEYS:
        assert not (key.fittable and key.not_fittable), key.name
        assert not (key.structural and key.sweepable), key.name
        for alt in key.alternative_of:
            assert alt in BY_NAME, (key.name, alt)
        if key.fittable:
            assert key.leaf is not None, key.name
        if key.kind == "choice":
            assert key.default in key.choices, key.name
    assert set(mj.SOLVERS) == set(BY_NAME["solver.method"].choices)


def _leaves(model):
    return [np.asarray(x) for x in jax.tree.leaves(model)]


CASES = [
    ({}, {"plan.radius": [30.0, 100.0, 300.0], "robot.a_over_b": [0.25, 1.0, 4.0]}),
    ({}, {"plan.dls": [5.0, 17.19], "soil.k2_over_k1": [0.25, 2.0], "damping.cx": [1.0, 30.0]}),
    ({"damping": {"cy": 3.0}}, {"gravity": ["moon", "earth", 3.71], "control.kp": [
        [1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]]}),
    ({"drive": {"thrust": 10.0, "duration": 5.0}},
     {"drive.thrust_bar": [5.0, 0.5], "drive.torque_bar": [0.1, 0.2], "soil.k1": [10.0, 40.0]}),
    ({"soil": {"model": "layered", "interfaces": [2.0, 7.3], "k2_over_k1": 0.5}},
     {"soil.k1": [[1.0, 100.0, 1.0], [1.0, 50.0, 2.0]], "plan.total_depth": [8.0, 12.0]}),
    ({"soil": {"model": "linear"}, "control": {"actuation": "lateral"}},
     {"soil.slope_axial": [1.0, 3.0], "plan.speed": [0.001, 0.01], "solver.rtol": [1e-4, 1e-8]}),
]  # fmt: skip


@pytest.mark.parametrize("base,columns", CASES)
def test_batch_equals_members_loaded_one_by_one(base, columns):
    members = load_members(base, columns)
    n = members.size
    assert n == len(next(iter(columns.values())))
    batch = _leaves(members.model)
    for i in range(n):
        one = load_run(_config.with_values(base, {k: v[i] for k, v in columns.items()}))
        for a, b in zip(batch, _leaves(one.model), strict=True):
            np.testing.assert_array_equal(a[i], b)
        assert members.duration[i] == one.duration
        assert members.rtol[i] == one.solver.rtol
        assert members.warnings[i] == one.resolved.get("plan", {}).get("warnings", [])
    first = _config.with_values(base, {k: v[0] for k, v in columns.items()})
    assert members.resolved == load_run(first, name="sweep").resolved


def test_batch_errors_name_the_member():
    with pytest.raises(MemberError, match=r"plan\.radius must be > 0, got -2") as info:
        load_members({}, {"plan.radius": [1.0, 2.0, -2.0]})
    assert info.value.member == 2
    with pytest.raises(MemberError, match=r"control\.kp\[1\] must be >= 0") as info:
        load_members({}, {"control.kp": [[1.0, 1.0, 1.0], [1.0, -1.0, 1.0]]})
    assert info.value.member == 1
    with pytest.raises(MemberError, match="must be below plan.kickoff_depth") as info:
        load_members({}, {"plan.total_depth": [10.0, 1.0]})
    assert info.value.member == 1
    with pytest.raises(mj.SweepError, match=r"sweep member 1 \(gravity=\"pluto\"\): gravity"):
        mj.prepare_sweep({}, {"gravity": ["moon", "pluto"]})


def test_ten_thousand_members_are_built_without_a_loop():
    """One traced build for the whole batch: 10,000 members' models in one pytree."""
    r = list(np.linspace(30.0, 300.0, 100))
    a = list(np.linspace(0.25, 4.0, 100))
    spec = mj.SweepSpec({}, {"plan.radius": r, "robot.a_over_b": a})
    members = load_members({}, spec.columns())
    assert members.size == 10_000
    assert members.model.driver.plan.lengths.shape == (10_000, 3)
    assert members.model.robot.a_over_b.shape == (10_000,)
    i = 4321
    one = load_run(_config.with_values({}, spec.member_values(i)))
    for x, y in zip(_leaves(members.model), _leaves(one.model), strict=True):
        np.testing.assert_array_equal(x[i], y)


def test_structural_keys_are_not_sweepable_and_say_why():
    for key in KEYS:
        if key.structural:
            with pytest.raises(mj.SweepError, match="not sweepable"):
                mj.prepare_sweep({}, {key.name: [key.default]})


def test_registry_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        BY_NAME["robot.mass"].default = 2.0


def test_config_command_reproduces_the_default_run(tmp_path, capsys):
    """``mole-jax config > run.toml && mole-jax simulate run.toml`` is the default run."""
    from mole_jax.cli import main

    assert main(["config"]) == 0
    (tmp_path / "run.toml").write_text(capsys.readouterr().out)
    assert (
        main(["simulate", str(tmp_path / "run.toml"), "--out", str(tmp_path / "a"), "--quiet"]) == 0
    )
    assert main(["simulate", "--out", str(tmp_path / "b"), "--quiet"]) == 0
    a = (tmp_path / "a" / "trajectory.csv").read_text()
    assert a == (tmp_path / "b" / "trajectory.csv").read_text()
    assert len(a.splitlines()) == 1002  # header + 1,001 saved times (the default interval)
