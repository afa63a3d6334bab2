"""Smoke tests of benchmarks/: the quick mode runs and writes valid JSON (no timings are
asserted), and the independent scipy implementation agrees with the shared reference."""

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
sys.path.insert(0, str(BENCH))

import scipy_reference as sr  # noqa: E402

#: Compiles or runs long: left out of the quick tier (tests/conftest.py).
pytestmark = pytest.mark.slow


def test_scipy_reference_jacobian_matches_finite_differences():
    model = sr.Table2()
    for t in (10.0, 1500.0, 4000.0):
        z = np.linspace(0.1, 1.1, sr.N_STATE) * np.array(
            [1, 0.1, 0.05, 1e-3, 1e-4, 1e-5, 100, 1, 1, 10, 1]
        )
        assert sr.check_jacobian(model, t, z) < 1e-6


def test_scipy_reference_agrees_with_shared_reference(reference_dir):
    """Independent implementation (no mole_jax) against the project's reference CSV."""
    ref = np.genfromtxt(reference_dir / "table2_track.csv", delimiter=",", names=True)
    out = sr.solve_ivp(t_eval=ref["t"], method="LSODA", rtol=1e-8, atol=1e-11)
    for i, name in enumerate(("x", "y", "theta")):
        span = np.ptp(ref[name])
        assert np.max(np.abs(out["y"][:, i] - ref[name])) / span < 1e-6, name


def test_scipy_reference_agrees_with_mole_jax():
    import jax.numpy as jnp

    import mole_jax

    cfg = mole_jax.load_run(None)
    ts = np.linspace(0.0, cfg.duration, 121)
    sol = mole_jax.simulate(cfg.model, jnp.asarray(ts), cfg.solver)
    out = sr.solve_ivp(t_eval=ts, method="LSODA", rtol=1e-8, atol=1e-11)
    ys = np.asarray(sol.ys)
    np.testing.assert_allclose(ys[:, :3], out["y"][:, :3], rtol=0, atol=1e-6)
    # work and dissipation are integrated by both sides too.
    np.testing.assert_allclose(ys[-1, 9:], out["y"][-1, 9:], rtol=1e-4)


def test_fixed_step_converges():
    """The NumPy fixed-step loop is first order: halving dt halves the error."""
    ts = np.linspace(0.0, 2000.0, 21)
    fine = sr.solve_ivp(t_eval=ts, method="LSODA", rtol=1e-10, atol=1e-13, t_end=2000.0)["y"]
    errs = [
        np.max(np.abs(sr.fixed_step(t_eval=ts, dt=dt, t_end=2000.0)["y"][:, 0] - fine[:, 0]))
        for dt in (8.0, 4.0)
    ]
    assert 1.6 < errs[0] / errs[1] < 2.5


@pytest.fixture(scope="module")
def quick_results(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "results.json"
    proc = subprocess.run(
        [sys.executable, str(BENCH / "bench.py"), "--quick", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(out.read_text())


@pytest.mark.slow
def test_quick_mode_writes_valid_json(quick_results):
    r = quick_results
    for section in ("single", "batch", "gradient", "startup", "float32"):
        assert section in r, section
    # It ran the small settings (a full run searches half decades down to 1e-8 and
    # batches up to 4096 members), and recorded this machine, not another.
    search = r["single"]["methods"]["scipy_BDF"]["search"]
    assert [rtol for rtol, _ in search] == pytest.approx([1e-2, 1e-3, 1e-4, 1e-5])
    assert [row["batch"] for row in r["batch"]["mole_jax"]] == [2]
    assert r["machine"]["cores"] == os.cpu_count()
    # Structure only: every timed entry has a positive median (no speed asserted).
    single = r["single"]["methods"]
    assert {"scipy_BDF", "scipy_LSODA", "scipy_Radau", "mole_jax_kvaerno3"} <= set(single)
    for entry in single.values():
        if "timing" in entry:
            assert entry["timing"]["median_s"] > 0
    assert all(row["all_ok"] for row in r["batch"]["mole_jax"])
    for entry in r["gradient"]["adjoints"].values():
        assert entry["gradient_finite"]


@pytest.mark.slow
def test_report_renders(quick_results, tmp_path):
    import report

    text = report.render(quick_results)
    assert "## Targets" in text and "## Machine" in text and "Quick mode" in text
