"""Sweeps: members equal single runs, grid/zip semantics, devices, memory, the paper's
Section 4.3-4.4 claims on small sweeps, and the ``sweep`` CLI's handling of bad files.

Compilations are shared: every constant-soil tracking sweep here uses ``NUM_SAVE`` saved
states and chunks of ``CHUNK`` members, so they reuse one compiled batch.
"""

import json
import os
import pathlib
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest
import xarray as xr

import mole_jax
from mole_jax import _sweep
from mole_jax.cli import main

NUM_SAVE = 201
CHUNK = 4
RADII = [30.0, 100.0, 300.0]
SPEEDS = [0.002, 0.01]
#: A short plan for tests that need no paper case (about 400 s simulated).
FAST = {"plan": {"kickoff_depth": 1.0, "total_depth": 4.0, "speed": 0.01}}


def _run(base, axes, **kw):
    kw.setdefault("num_save", NUM_SAVE)
    kw.setdefault("chunk_size", CHUNK)
    return mole_jax.sweep(base, axes, **kw)


@pytest.fixture(scope="module")
def grid():
    """The paper's plan: R_s x V_s grid (6 members: two chunks of 4, the last padded)."""
    return _run({}, {"plan.radius": RADII, "plan.speed": SPEEDS})


@pytest.fixture(scope="module")
def speeds():
    """Fig. 19's speeds on the paper's plan (one chunk of 4)."""
    return _run({}, {"plan.speed": [0.001, 0.005, 0.01, 0.02]})


def _close(a, b, rel=1e-6):
    """Equal to solver-tolerance level: batched linear algebra rounds differently, so the
    adaptive step sequence of a vmapped member may differ from a single run's."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert np.array_equal(np.isnan(a), np.isnan(b))
    ok = ~np.isnan(b)
    scale = max(float(np.max(np.abs(b[ok]))) if ok.any() else 0.0, 1e-12)
    np.testing.assert_allclose(a[ok], b[ok], rtol=0, atol=rel * scale + 1e-12)


# --------------------------------------------------------------------------------------
# Members equal single runs; layout; grid vs zip
# --------------------------------------------------------------------------------------


@pytest.mark.slow
def test_dataset_layout(grid):
    assert grid["x"].dims == ("plan.radius", "plan.speed", "progress")
    assert grid.sizes == {"plan.radius": 3, "plan.speed": 2, "progress": NUM_SAVE}
    np.testing.assert_array_equal(grid["plan.radius"].values, RADII)
    np.testing.assert_array_equal(grid["plan.speed"].values, SPEEDS)
    for c in (*mole_jax.TRAJECTORY_COLUMNS, *mole_jax.EXTRA_COLUMNS):
        assert grid[c].attrs["units"] == mole_jax.UNITS[c]
    assert grid["max_Rc_over_R"].dims == ("plan.radius", "plan.speed")
    for name in (
        "max_Rc_over_R",
        "mean_Rc_over_R",
        "max_F_over_P",
        "rms_error",
        "max_error",
        "max_P",
        "max_F",
        "total_work",
        "final_x",
        "final_y",
        "final_theta",
        "status",
        "num_steps",
    ):
        assert name in grid and "progress" not in grid[name].dims
    assert set(grid["status"].values.ravel()) == {"ok"}
    assert grid.attrs["mole_jax_version"] == mole_jax.__version__
    assert json.loads(grid.attrs["configuration"])["plan"]["radius"] == 100.0
    assert json.loads(grid.attrs["sweep"])["axes"]["plan.radius"] == RADII
    # Different durations: each member saves at progress * its own duration.
    dur = grid["duration"].values
    assert dur[0, 0] == pytest.approx(2.0 * dur[0, 1] * 0.01 / 0.002 / 2.0)
    np.testing.assert_allclose(grid["t"].values, dur[..., None] * grid["progress"].values)


@pytest.mark.slow
def test_members_equal_single_runs():
    """Every member of a grid (different durations) equals `simulate` + `outputs` of its
    own configuration. At tight tolerances: at the default rtol = 1e-6 a member's adaptive
    step sequence can differ by a few steps from a single run's (batched linear algebra
    rounds differently), which moves the stiff PD forces by up to ~1e-3 of their range."""
    tight = {"solver": {"rtol": 1e-8, "atol": 1e-11}}
    radii, speeds = [30.0, 300.0], [0.002, 0.01]
    ds = _run(tight, {"plan.radius": radii, "plan.speed": speeds})  # rtol is data: no compile
    for i, r in enumerate(radii):
        for j, v in enumerate(speeds):
            if i != j:  # the diagonal: the shortest and the longest run
                continue
            cfg = mole_jax.load_run({"plan": {"radius": r, "speed": v}, **tight})
            ts = np.linspace(0.0, cfg.duration, NUM_SAVE)
            sol = mole_jax.simulate(cfg.model, ts, cfg.solver)
            single = {k: np.asarray(a) for k, a in mole_jax.outputs(cfg.model, sol).items()}
            member = ds.isel({"plan.radius": i, "plan.speed": j})
            for c in (*mole_jax.TRAJECTORY_COLUMNS, *mole_jax.EXTRA_COLUMNS):
                _close(member[c].values, single[c], rel=1e-6)
            m = mole_jax._run.metrics(single)  # as summary.json reports it
            for k in ("max_Rc_over_R", "max_F_over_P", "rms_error", "final_theta", "max_P"):
                assert float(member[k]) == pytest.approx(m[k], rel=1e-6), k
            assert float(member["total_work"]) == pytest.approx(m["work"], rel=1e-9)
            assert str(member["status"].values) == "ok"


def test_zip_is_the_diagonal_and_grid_the_product(grid):
    z = _run({}, {"plan.radius": [30.0, 300.0], "plan.speed": SPEEDS}, mode="zip")
    assert z["x"].dims == ("member", "progress")
    np.testing.assert_array_equal(z["plan.radius"].values, [30.0, 300.0])
    np.testing.assert_array_equal(z["plan.speed"].values, SPEEDS)
    for k, (i, j) in enumerate(((0, 0), (2, 1))):
        g = grid.isel({"plan.radius": i, "plan.speed": j})
        _close(z["x"].values[k], g["x"].values, rel=1e-9)
        _close(z["Rc_over_R"].values[k], g["Rc_over_R"].values, rel=1e-9)
    # Grid order: the last key varies fastest.
    spec = _sweep.SweepSpec({}, {"a.b": [1, 2], "c.d": [3, 4]})
    columns = spec.columns()
    pairs = list(zip(columns["a.b"], columns["c.d"], strict=True))
    assert pairs == [(1, 3), (1, 4), (2, 3), (2, 4)]
    assert [tuple(spec.member_values(i).values()) for i in range(4)] == pairs


def test_derived_and_list_keys_are_sweepable():
    sw = _sweep.prepare(
        {"soil": {"model": "layered", "interfaces": [2.0, 7.3], "k2": [0.5, 50.0, 0.5]}},
        {
            "soil.k1": [[1.0, 100.0, 1.0], [1.0, 50.0, 1.0]],
            "plan.dls": [10.0, 20.0],
            "soil.k2_over_k1": [0.5],
            "gravity": ["moon", "earth", 3.71],
        },
    )
    assert sw.size == 12
    c = sw.member(-1)
    assert c.resolved["gravity"] == 3.71
    assert c.resolved["soil"]["k1"] == [1.0, 50.0, 1.0]
    assert c.resolved["soil"]["k2"] == [0.5, 25.0, 0.5]  # k2_over_k1 replaced the base's k2
    assert c.resolved["plan"]["radius"] == pytest.approx(30 * 180 / np.pi / 20.0)
    d = _sweep.prepare({"drive": {"thrust": 10.0}}, {"drive.thrust_bar": [5.0]}).member(0)
    assert d.resolved["drive"]["thrust"] == pytest.approx(50.0)  # Pbar k1 L_B


def test_structure_mismatch_names_the_key():
    base = {"soil": {"model": "layered", "interfaces": [2.0], "k2_over_k1": 0.5}}
    with pytest.raises(mole_jax.SweepError, match="soil.interfaces"):
        _sweep.prepare(
            base,
            {"soil.interfaces": [[2.0], [2.0, 5.0]], "soil.k1": [[1.0, 2.0], [1.0, 2.0, 3.0]]},
            mode="zip",
        )


# --------------------------------------------------------------------------------------
# Failures, memory, devices
# --------------------------------------------------------------------------------------


def test_failed_member_does_not_fail_the_others():
    # Tolerances are data (no recompile): the second member cannot finish in max_steps.
    ds = _run(FAST, {"solver.rtol": [1e-6, 1e-13], "solver.atol": [1e-9, 1e-16]}, mode="zip")
    status = list(ds["status"].values)
    assert status[0] == "ok"
    assert status[1] != "ok" and "step" in status[1], status[1]
    assert ds.attrs["num_failed"] == 1
    cfg = mole_jax.load_run(FAST)
    sol = mole_jax.simulate(cfg.model, np.linspace(0, cfg.duration, NUM_SAVE), cfg.solver)
    _close(ds["x"].values[0], np.asarray(mole_jax.outputs(cfg.model, sol)["x"]))


def test_chunking_and_memory_reporting(grid):
    mem = json.loads(grid.attrs["memory"])
    n_out = len(mole_jax.TRAJECTORY_COLUMNS) + len(mole_jax.EXTRA_COLUMNS)
    assert mem["bytes_per_member"] == NUM_SAVE * (mole_jax.N_STATE + n_out + 1) * 8
    assert mem["chunk_size"] == CHUNK and mem["num_chunks"] == 2
    assert mem["chunk_saved_bytes"] == CHUNK * mem["bytes_per_member"]
    # XLA's own accounting of one chunk's buffers: bounded by the chunk, not the sweep.
    assert 0 < mem["xla_peak_bytes_per_member"] < 20 * mem["bytes_per_member"]
    # A bigger sweep in the same chunks: same per-member memory, more chunks, same compile.
    sw = _sweep.prepare(
        FAST,
        {"plan.radius": list(np.linspace(30.0, 300.0, 9))},
        num_save=NUM_SAVE,
        chunk_size=CHUNK,
    )
    assert sw.num_chunks == 3 and sw.bytes_per_member == mem["bytes_per_member"]
    meter = _Recorder()
    ds = sw.run(meter)
    assert ("init", "sweep of 9 members", 3) in meter.events
    assert [e[1] for e in meter.events if e[0] == "step"] == [1, 2, 3]
    assert set(ds["status"].values) == {"ok"}
    # Same structure, same chunk: the compiled chunk is reused, not compiled again.
    assert ("init", "reusing the compiled batched solver", None) in meter.events


class _Recorder(mole_jax.AbstractProgressMeter):
    """A progress meter that records what it is told."""

    def __init__(self):
        self.events = []

    def init(self, label, total=None, unit=""):
        self.events.append(("init", label, total))

    def step(self, done, info=""):
        self.events.append(("step", done))

    def close(self, info=""):
        self.events.append(("close",))

    def message(self, text):
        self.events.append(("message", text))


@pytest.mark.slow
def test_two_cpu_devices_equal_one(grid, tmp_path):
    # mole_jax gives this process one CPU device per core: the other count runs in a
    # subprocess (the device count is fixed when JAX starts).
    ndev = len(jax.devices())
    other = 1 if ndev > 1 else 2
    script = textwrap.dedent(f"""
        import sys
        import jax
        jax.config.update("jax_enable_x64", True)
        jax.config.update("jax_numpy_dtype_promotion", "strict")
        import numpy as np, mole_jax
        mole_jax.setup()
        assert len(jax.devices()) == {other}, jax.devices()
        ds = mole_jax.sweep({{}}, {{"plan.radius": {RADII}, "plan.speed": {SPEEDS}}},
                            num_save={NUM_SAVE}, chunk_size={CHUNK})
        np.savez(sys.argv[1], x=ds["x"].values, Rc=ds["Rc_over_R"].values,
                 FP=ds["F_over_P"].values, ndev=ds.attrs["num_devices"])
    """)
    out = tmp_path / "other.npz"
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
    env["MOLE_JAX_CPU_DEVICES"] = str(other)
    proc = subprocess.run(
        [sys.executable, "-c", script, str(out)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    two = np.load(out)
    assert int(two["ndev"]) == other and grid.attrs["num_devices"] == ndev
    _close(two["x"], grid["x"].values, rel=1e-9)
    _close(two["Rc"], grid["Rc_over_R"].values, rel=1e-9)
    _close(two["FP"], grid["F_over_P"].values, rel=1e-6)


# --------------------------------------------------------------------------------------
# The paper's Section 4.3-4.4 claims (figures.md states the verdicts)
# --------------------------------------------------------------------------------------


def test_smaller_radius_gives_higher_force_ratio(grid):
    """Section 4.3.1 / Fig. 17b: higher curvature -> higher F/P (reproduced)."""
    fp = grid["max_F_over_P"].values  # (radius, speed)
    assert np.all(np.diff(fp, axis=0) < 0)
    rc = grid["max_Rc_over_R"].values
    assert np.all(np.diff(rc, axis=0) < 0)  # and a more slender borehole for larger R_s


def test_force_ratio_rises_with_speed(speeds):
    """Section 4.3.3 / Fig. 19: F/P rises with V_s (reproduced, by ~1 %); max Rc/R falls.

    Compared as the mean |F/P| over the arc: the peak is a narrow spike at the arc's end
    whose sampled height depends on where the saved states fall (at 201 saved states the
    1 and 5 mm/s peaks swap; at 401 and more the peaks rise with speed too)."""
    fp, s = speeds["F_over_P"].values, speeds["s_ref"].values
    arc = (s > 2.0) & (s < 2.0 + 100.0 * np.radians(3.0))
    mean_arc = [np.mean(np.abs(fp[i][arc[i]])) for i in range(4)]
    assert np.all(np.diff(mean_arc) > 0)
    rc = speeds["max_Rc_over_R"].values  # differences of ~1e-5: only the ends are compared
    assert rc[0] > rc[-1]
    assert set(speeds["status"].values) == {"ok"}


@pytest.mark.slow
def test_rotation_centre_ab1_smallest_ab4_largest():
    """Section 4.3.2 / Fig. 18 (lateral actuation, l_F = b): a/b = 1 gives the smallest
    peak Rc/R of {0.25, 1, 4} and a/b = 4 the largest (reproduced)."""
    ab = [0.25, 1.0, 4.0]
    ds = _run(
        {"control": {"actuation": "lateral"}},
        {"robot.a_over_b": ab, "robot.lateral_arm": [1 / (1 + r) for r in ab]},
        mode="zip",
    )
    rc = ds["max_Rc_over_R"].values
    assert rc[1] < rc[0] < rc[2]
    assert set(ds["status"].values) == {"ok"}


@pytest.mark.slow
def test_formations_fig20_uniform_and_layered():
    """Fig. 20. Uniform soils: stiffer -> larger max Rc/R ("more elongated", reproduced).
    Layered 1:100:1: pins what the model does: its max Rc/R lies between the uniform 50 and
    100 N/m soils, and its attitude error in the hard layer is not smaller than the soft
    uniform soil's (figures.md: the 'hard layer helps steering' claim is not reproduced)."""
    uni = _run({"soil": {"k2_over_k1": 0.5}}, {"soil.k1": [1.0, 50.0, 100.0]})
    lay = _run(
        {"soil": {"model": "layered", "interfaces": [2.0, 7.3], "k2_over_k1": 0.5}},
        {"soil.k1": [[1.0, 100.0, 1.0]]},
        chunk_size=1,
    )
    rc = uni["max_Rc_over_R"].values
    assert np.all(np.diff(rc) > 0)
    rc_l = float(lay["max_Rc_over_R"].values[0])
    assert rc[1] < rc_l < rc[2]

    def theta_err(ds, i):
        xr_, th, thr = (ds[k].values[i] for k in ("x_ref", "theta", "theta_ref"))
        sel = (xr_ >= 2.0) & (xr_ < 7.3)
        return np.mean(np.abs(th - thr)[sel])

    assert theta_err(lay, 0) > theta_err(uni, 0)


@pytest.fixture(scope="module")
def linear():
    slopes = _run(
        {"soil": {"model": "linear", "k2_over_k1": 0.5}}, {"soil.slope_axial": [1.0, 1.5, 2.0]}
    )
    ratios = _run(
        {"soil": {"model": "linear", "slope_axial": 1.0}}, {"soil.k2_over_k1": [0.5, 1.0, 2.0]}
    )
    return slopes, ratios


@pytest.mark.slow
def test_formations_fig21_linear_slopes(linear):
    """Fig. 21: pins the model. Steeper stiffness gradients make the attitude follow the
    plan less closely on the arc (larger |theta - theta_ref|) and raise max Rc/R and F/P;
    the paper's "higher angular deflection" holds only as this larger lag/overshoot."""
    slopes, _ = linear
    rc = slopes["max_Rc_over_R"].values
    assert np.all(np.diff(rc) > 0)
    assert np.all(np.diff(slopes["max_F_over_P"].values) > 0)
    th, thr, xr_ = (slopes[k].values for k in ("theta", "theta_ref", "x_ref"))
    arc = (xr_ > 2.0) & (xr_ < 2.0 + 100 * np.sin(np.radians(3)))
    lag = [np.mean(np.abs(th[i] - thr[i])[arc[i]]) for i in range(3)]
    assert np.all(np.diff(lag) > 0)
    assert np.all(np.diff(th.max(axis=1)) < 0)  # peak theta falls: no "higher deflection"


def test_formations_fig22_stiffness_ratio(linear):
    """Fig. 22: higher k2/k1 -> slenderer wellbore (smaller max Rc/R: reproduced, but the
    effect is small, ~1e-4) while max F/P roughly doubles per doubling of k2/k1."""
    _, ratios = linear
    rc = ratios["max_Rc_over_R"].values
    assert np.all(np.diff(rc) < 0)
    assert rc[0] - rc[-1] < 1e-3
    fp = ratios["max_F_over_P"].values
    assert np.all(fp[1:] / fp[:-1] > 1.5)


# --------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------


def _write(tmp_path, text, name="sweep.toml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


@pytest.mark.slow
def test_cli_sweep_writes_dataset_csv_and_plots(tmp_path, capsys):
    _write(
        tmp_path,
        """
        [plan]
        kickoff_depth = 1.0
        total_depth = 4.0
        speed = 0.01
    """,
        name="run.toml",
    )
    f = _write(
        tmp_path,
        f"""
        base = "run.toml"
        [sweep]
        mode = "zip"
        num_save = {NUM_SAVE}
        chunk_size = {CHUNK}
        "plan.radius" = [30.0, 300.0]
        plan.angle_deg = [3.0, -5.0]
    """,
    )
    out = tmp_path / "out"
    assert main(["sweep", str(f), "--out", str(out)]) == 0
    cap = capsys.readouterr()
    assert "1/1 chunks" in cap.err
    assert {p.name for p in out.iterdir()} >= {
        "sweep.nc",
        "summary.csv",
        "sweep_depth.png",
        "sweep_metrics.png",
    }
    ds = xr.open_dataset(out / "sweep.nc")
    assert ds["x"].dims == ("member", "progress")
    np.testing.assert_array_equal(ds["plan.angle_deg"].values, [3.0, -5.0])
    lines = (out / "summary.csv").read_text().splitlines()
    header = lines[0].split(",")
    assert header[:2] == ["plan.radius", "plan.angle_deg"] and header[-1] == "member"
    for col in (
        "final_x",
        "final_y",
        "final_theta",
        "max_Rc_over_R",
        "max_F_over_P",
        "rms_error",
        "max_P",
        "work",
        "status",
    ):
        assert col in header
    assert len(lines) == 3 and lines[2].split(",")[header.index("status")] == "ok"
    row = lines[2].split(",")
    assert float(row[header.index("final_theta")]) == pytest.approx(
        float(ds["final_theta"].values[1]), rel=1e-9
    )
    # The wall time's parts, in the dataset and on the console: prepare, compile, run.
    timing = json.loads(ds.attrs["timing"])
    assert {"prepare_s", "compile_s", "run_s", "write_s", "total_s", "program"} <= set(timing)
    assert 0 < timing["prepare_s"] and 0 < timing["write_s"] < timing["run_s"] < timing["total_s"]
    assert f"{timing['prepare_s']:.2f} s prepare + {timing['compile_s']:.2f} s compile" in cap.out
    ds.close()


BAD = {
    "unknown key": ('"plan.radiuss" = [30.0]', "plan.radiuss"),
    "soil model": ('"soil.model" = ["constant", "linear"]', "soil.model"),
    "actuation": ('"control.actuation" = ["lateral"]', "control.actuation"),
    "ragged zip": (
        'mode = "zip"\n"plan.radius" = [30.0, 100.0]\n"plan.speed" = [0.01]',
        "plan.speed",
    ),
    "empty list": ('"plan.radius" = []', "plan.radius"),
    "not a list": ('"plan.radius" = 30.0', "plan.radius"),
    "bad value": ('"plan.radius" = [30.0, -1.0]', "plan.radius"),
    "flat list key": ('"control.kp" = [1e3, 8e3, 1e4]', "control.kp"),
    "no axes": ('mode = "grid"', "no axes"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_cli_bad_sweep_files(tmp_path, capsys, case):
    body, key = BAD[case]
    f = _write(tmp_path, f"[plan]\nspeed = 0.01\n\n[sweep]\n{body}\n")
    out = tmp_path / "out"
    assert main(["sweep", str(f), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("mole-jax sweep: error:") and key in err
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]


def test_cli_missing_base_file(tmp_path, capsys):
    f = _write(tmp_path, 'base = "nope.toml"\n[sweep]\n"plan.radius" = [30.0]\n')
    assert main(["sweep", str(f), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "nope.toml" in err and not (tmp_path / "out").exists()


def test_sweep_spec_from_nested_toml_keys(tmp_path):
    f = _write(tmp_path, "[sweep]\nplan.radius = [30.0, 100.0]\nrobot.a_over_b = [1.0]\n")
    spec = mole_jax.load_sweep(f)
    assert spec.axes == {"plan.radius": [30.0, 100.0], "robot.a_over_b": [1.0]}
    assert pathlib.Path(f).exists()


def test_sweep_function_takes_order_and_dask_options():
    """`mole_jax.sweep` passes ``order``, ``workers`` and ``scheduler`` on: Dask needs a
    store every worker can reach, and an unknown order is refused (before any solve)."""
    with pytest.raises(mole_jax.SweepError, match="needs a store"):
        mole_jax.sweep(FAST, {"plan.radius": [30.0, 300.0]}, workers=2)
    with pytest.raises(mole_jax.SweepError, match="needs a store"):
        mole_jax.sweep(FAST, {"plan.radius": [30.0, 300.0]}, scheduler="tcp://127.0.0.1:1")
    with pytest.raises(ValueError, match="order must be one of"):
        mole_jax.sweep(FAST, {"plan.radius": [30.0, 300.0]}, order="random")


def test_a_base_file_s_error_names_the_file(tmp_path):
    base = tmp_path / "base.toml"
    base.write_text("[plan]\nsped = 0.01\n")
    with pytest.raises(mole_jax.SweepError) as e:
        mole_jax.sweep(base, {"plan.radius": [10.0, 20.0]})
    assert str(e.value).startswith(f"{base}: unknown key plan.sped")
