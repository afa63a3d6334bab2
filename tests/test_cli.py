"""`mole-jax simulate` end to end: files, columns, summary, atomicity."""

import csv
import json

import numpy as np
import pytest

import mole_jax as mj
from mole_jax._cli import main


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "default"
    assert main(["simulate", "--out", str(out), "--quiet"]) == 0
    return out


def test_default_run_files(default_run, capsys):
    names = sorted(p.name for p in default_run.iterdir())
    assert names == ["summary.json", "trajectory.csv", "trajectory.png"]
    assert (default_run / "trajectory.png").stat().st_size > 20_000


def test_trajectory_columns(default_run):
    with open(default_run / "trajectory.csv") as f:
        reader = csv.reader(f)
        header = next(reader)
        rows = list(reader)
    assert header[: len(mj.TRAJECTORY_COLUMNS)] == list(mj.TRAJECTORY_COLUMNS)
    data = np.array([[float(v) if v else np.nan for v in row] for row in rows])
    t = data[:, 0]
    assert t[0] == 0.0 and t[-1] == pytest.approx(5003.0943, rel=1e-6)
    assert np.all(np.diff(t) > 0)
    assert not np.any(np.isinf(data))
    col = {name: data[:, i] for i, name in enumerate(header)}
    assert col["x"][-1] == pytest.approx(9.61207, rel=1e-5)  # the reference's final depth
    assert np.all(np.isfinite(col["x_ref"]))
    np.testing.assert_allclose(col["F_M"], col["M"] / 0.8, rtol=1e-9, atol=1e-15)


def test_summary(default_run):
    s = json.loads((default_run / "summary.json").read_text())
    assert s["mole_jax_version"] == mj.__version__
    assert s["configuration"]["control"]["kp"] == [1e3, 8e3, 1e4]
    assert s["solver"]["status"] == "ok" and s["solver"]["num_steps"] > 0
    m = s["metrics"]
    assert m["max_Rc_over_R"] == pytest.approx(1.0351, rel=1e-3)
    assert m["work"] > 0 and m["rms_error"] > 0
    assert s["scales"]["t1"] == pytest.approx(2 * np.pi * np.sqrt(0.1))
    assert s["columns"]["P"] == "N"


def test_open_loop_run_leaves_ref_columns_empty(tmp_path):
    config = tmp_path / "pen.toml"
    config.write_text('gravity = "earth"\n[drive]\nthrust_bar = 30.0\nduration = 20.0\n')
    out = tmp_path / "pen"
    assert main(["simulate", str(config), "--out", str(out), "--quiet"]) == 0
    with open(out / "trajectory.csv") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    assert rows[-1]["x_ref"] == "" and rows[-1]["Rc_over_R"] == ""
    assert float(rows[-1]["P"]) == pytest.approx(300.0)
    s = json.loads((out / "summary.json").read_text())
    assert s["mode"] == "open_loop" and s["metrics"]["rms_error"] is None


def test_existing_out_dir_is_updated_in_place(tmp_path):
    config = tmp_path / "pen.toml"
    config.write_text("[drive]\nthrust = 5.0\nduration = 5.0\n")
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["simulate", str(config), "--out", str(out), "--quiet"]) == 0
    assert (out / "keep.txt").read_text() == "mine"
    assert (out / "trajectory.csv").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "pen.toml"]
