"""Bad input: one-line errors that name the key, through the API and the CLI."""

import json
import subprocess
import sys

import numpy as np
import pytest

import mole_jax as mj
from mole_jax.cli import main

BAD = [
    ({"robot": {"mas": 1.0}}, r"unknown key robot\.mas \(did you mean robot\.mass\?\)"),
    ({"sol": {}}, r"unknown key sol .*allowed"),
    ({"soil": {"k1": "stiff"}}, r"soil\.k1 must be a number, got str"),
    ({"soil": {"k1": True}}, r"soil\.k1 must be a number"),
    ({"robot": {"mass": 0.0}}, r"robot\.mass must be > 0, got 0"),
    ({"robot": {"length": -1.0}}, r"robot\.length must be > 0"),
    ({"robot": {"diameter": 0}}, r"robot\.diameter must be > 0"),
    ({"robot": {"a_over_b": 0.0}}, r"robot\.a_over_b must be > 0"),
    ({"robot": {"a_over_b": -2.0}}, r"robot\.a_over_b must be > 0"),
    (
        {"soil": {"model": "layered", "interfaces": [7.3, 2.0], "k1": [1, 2, 3], "k2": [1, 2, 3]}},
        r"soil\.interfaces must be strictly increasing",
    ),
    (
        {"soil": {"model": "layered", "interfaces": [2.0, 7.3], "k1": [1, 2], "k2": [1, 2, 3]}},
        r"soil\.k1 must have one value per layer: 3 for 2 interfaces, got 2",
    ),
    (
        {"soil": {"model": "layered", "interfaces": [2.0, 7.3], "k1": [1, 2, 3], "k2": [1, 2]}},
        r"soil\.k2 must have 3 values, got 2",
    ),
    ({"soil": {"model": "linear", "k1": 3.0}}, r"unknown key soil\.k1.*slope_axial"),
    ({"soil": {"model": "clay"}}, r"soil\.model must be one of 'constant', 'layered'"),
    ({"soil": {"projection": "rotated"}}, r"soil\.projection must be one of 'paper', 'tensor'"),
    ({"soil": {"memory": "none"}}, r"soil\.memory must be one of 'incremental', 'total'"),
    (
        {"plan": {"total_depth": 1.0}},
        r"plan\.total_depth \(1 m\) must be below plan\.kickoff_depth",
    ),
    ({"plan": {"speed": 0.0}}, r"plan\.speed must be > 0, got 0"),
    (
        {"drive": {"thrust": 1.0}, "control": {}},
        r"\[drive\] .* and \[control\]/\[plan\] .* exclusive",
    ),
    ({"gravity": "jupiter"}, r"gravity must be one of 'earth', 'moon', 'mars' or a number"),
    ({"control": {"kp": [1.0, 2.0]}}, r"control\.kp must have 3 values, got 2"),
    ({"control": {"actuation": "pads"}}, r"control\.actuation must be one of"),
    ({"drive": {"duration": 0.0}}, r"drive\.duration must be > 0"),
    ({"drive": {"thrust": 1.0, "thrust_bar": 1.0}}, r"drive\.thrust or drive\.thrust_bar"),
    ({"solver": {"method": "euler"}}, r"solver\.method must be one of 'rodas4p2'"),
    ({"solver": {"max_steps": 1.5}}, r"solver\.max_steps must be a positive integer"),
    ({"damping": {"cx": -1.0}}, r"damping\.cx must be >= 0"),
    ({"robot": []}, r"\[robot\] must be a table"),
]


@pytest.mark.parametrize("raw,message", BAD)
def test_bad_config_api(raw, message):
    with pytest.raises(mj.ConfigError, match=message) as info:
        mj.load_run(raw, name="case.toml")
    text = str(info.value)
    assert text.startswith("case.toml: ") and "\n" not in text


def _toml(value):
    if isinstance(value, dict):
        raise TypeError
    return json.dumps(value)


def _write_toml(path, raw):
    lines = []
    for key, value in raw.items():
        if not isinstance(value, dict):
            lines.append(f"{key} = {_toml(value)}")
    for key, value in raw.items():
        if isinstance(value, dict):
            lines.append(f"[{key}]")
            lines += [f"{k} = {_toml(v)}" for k, v in value.items()]
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("raw,message", BAD)
def test_bad_config_cli(tmp_path, capsys, raw, message):
    config = tmp_path / "bad.toml"
    _write_toml(config, raw)
    out = tmp_path / "out"
    code = main(["simulate", str(config), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert "\n" not in err and str(config) in err
    import re

    assert re.search(message, err), err
    assert not out.exists()
    assert list(tmp_path.iterdir()) == [config]  # no staging folder left behind


def test_unreadable_and_malformed_files(tmp_path, capsys):
    assert main(["simulate", str(tmp_path / "missing.toml"), "--quiet"]) == 2
    assert "cannot read file" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("[robot\nmass = 1")
    assert main(["simulate", str(bad), "--quiet"]) == 2
    assert "invalid TOML" in capsys.readouterr().err


@pytest.mark.slow
def test_failed_run_writes_nothing(tmp_path, capsys):
    config = tmp_path / "short.toml"
    config.write_text("[drive]\nthrust = 5.0\nduration = 10.0\n[solver]\nmax_steps = 3\n")
    out = tmp_path / "out"
    assert main(["simulate", str(config), "--out", str(out), "--quiet"]) == 3
    err = capsys.readouterr().err
    assert "short.toml" in err and "maximum number of solver steps" in err
    assert not out.exists() and list(tmp_path.iterdir()) == [config]


def test_defaults_and_derived_keys():
    cfg = mj.load_run({"plan": {"dls": 30.0}, "soil": {"k2_over_k1": 0.5, "k1": 20.0}})
    plan = cfg.model.driver.plan
    assert float(plan.dls[1]) == pytest.approx(30.0)
    assert cfg.resolved["plan"]["radius"] == pytest.approx(30.0 * 180 / np.pi / 30.0)
    assert float(cfg.model.regolith.profile.k2) == 10.0
    assert cfg.resolved["damping"]["cy"] == cfg.resolved["damping"]["cx"] == 10.0
    default = mj.load_run(None)
    assert default.tracking and default.resolved["gravity"] == "moon"
    assert default.duration == pytest.approx(10.006193 / 0.002, rel=1e-6)
    # Default output interval: t1/10, but at most 1,000 intervals (a Table 2 run would
    # otherwise write 25,000 rows): 1,001 rows here, t1/10 for a 60 s open-loop run.
    t1 = 2 * np.pi * np.sqrt(1.0 / 10.0)
    assert len(default.ts) == 1001
    assert default.ts[1] == pytest.approx(default.duration / 1000, rel=1e-12)
    short = mj.load_run({"drive": {"thrust": 1.0}})
    assert short.ts[1] == pytest.approx(t1 / 10, rel=1e-3)
    fine = mj.load_run({"solver": {"save_interval": t1 / 10}})
    assert len(fine.ts) == 25_182
    with pytest.raises(mj.ConfigError, match="plan.radius or plan.dls"):
        mj.load_run({"plan": {"dls": 3.0, "radius": 10.0}})
    with pytest.raises(mj.ConfigError, match="soil.k2 or soil.k2_over_k1"):
        mj.load_run({"soil": {"k2": 3.0, "k2_over_k1": 0.5}})


def test_arc_below_total_depth_is_a_warning():
    cfg = mj.load_run({"plan": {"kickoff_depth": 1.0, "total_depth": 6.0}})
    assert "lies within the arc" in cfg.resolved["plan"]["warnings"][0]
    assert float(cfg.model.driver.plan.lengths[2]) == 0.0


@pytest.mark.slow
def test_help_explains_itself():
    result = subprocess.run(
        [sys.executable, "-m", "mole_jax", "simulate", "--help"],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    assert "Table 2" in result.stdout and "trajectory.csv" in result.stdout
    top = subprocess.run(
        [sys.executable, "-m", "mole_jax", "--help"], capture_output=True, text=True, check=True
    )
    assert "simulate" in top.stdout and "deg/30 m" in top.stdout


def test_shipped_examples_are_valid():
    import pathlib

    root = pathlib.Path(__file__).resolve().parents[1]
    cfg = mj.load_run(root / "examples" / "layered.toml")
    assert cfg.tracking and cfg.resolved["soil"]["k2"] == [0.5, 50.0, 0.5]
    spec = mj.load_sweep(root / "examples" / "sweep_dls_speed.toml")
    assert spec.axes["plan.radius"] == [30.0, 100.0, 300.0] and spec.mode == "grid"
