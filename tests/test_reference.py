"""Agreement with the independent implementation in shared/reference/ (its README: about
1e-4 of each signal's range)."""

import numpy as np
import pytest

import mole_jax as mj

#: Compiles or runs long: left out of the quick tier (tests/conftest.py).
pytestmark = pytest.mark.slow

CASES = [
    "table2_track",
    "penetration_moon_pbar5",
    "linear_lateral_tensor_track",
    "total_memory_earth_track",
]


def _load(reference_dir, case):
    cfg = mj.load_run(reference_dir / f"{case}.toml")
    ref = np.genfromtxt(reference_dir / f"{case}.csv", delimiter=",", names=True)
    return cfg, ref


@pytest.mark.parametrize("case", CASES)
def test_matches_reference(reference_dir, case):
    cfg, ref = _load(reference_dir, case)
    # The CSV's times are rounded to 10 digits; the last one then falls a hair before the
    # plan's end, where the planned rate (and so the PD forces) jump. Sample at the exact
    # times instead: linspace(0, duration, 121), as the reference's README states.
    assert ref["t"][-1] == pytest.approx(cfg.duration, rel=1e-9)
    ts = np.linspace(0.0, cfg.duration, ref.shape[0])
    # One decade tighter than the default: with lateral actuation F contains
    # K_D3/l_F * (angular-rate error), which multiplies the solver's error in omega by
    # 1.25e4 N s; at the default rtol=1e-6/atol=1e-9 F is off by 1.4e-3 of its range there
    # with Rodas4P2 (1.4e-4 with Kvaerno3; the states by < 3e-6).
    # test_defaults_meet_reference covers the default settings.
    sol = mj.simulate(cfg.model, ts, mj.SolverConfig(rtol=1e-7, atol=1e-10), name=case)
    out = mj.outputs(cfg.model, sol)
    for col in ref.dtype.names[1:]:
        span = np.ptp(ref[col])
        err = np.max(np.abs(np.asarray(out[col]) - ref[col]))
        assert err <= 1e-4 * max(span, 1e-12) + 1e-12, (col, err, span)


@pytest.mark.parametrize("case", ["table2_track", "penetration_moon_pbar5"])
def test_defaults_meet_reference(reference_dir, case):
    cfg, ref = _load(reference_dir, case)
    ts = np.linspace(0.0, cfg.duration, ref.shape[0])
    out = mj.outputs(cfg.model, mj.simulate(cfg.model, ts, cfg.solver))
    for col in ref.dtype.names[1:]:
        err = np.max(np.abs(np.asarray(out[col]) - ref[col]))
        assert err <= 1e-4 * max(np.ptp(ref[col]), 1e-12) + 1e-12, (col, err)


def test_table2_reference_tight(reference_dir):
    """At tight tolerances, positions agree to 1e-8 of their range: a misread equation
    would show far above that."""
    cfg, ref = _load(reference_dir, "table2_track")
    ts = np.linspace(0.0, cfg.duration, ref.shape[0])
    sol = mj.simulate(cfg.model, ts, mj.SolverConfig(rtol=1e-9, atol=1e-12, max_steps=40_000))
    out = mj.outputs(cfg.model, sol)
    for col in ("x", "y", "theta", "P", "M", "Rc_over_R"):
        err = np.max(np.abs(np.asarray(out[col]) - ref[col])) / np.ptp(ref[col])
        assert err < 1e-7, (col, err)


def test_shipped_copy_matches_shared(reference_dir, shared_reference_dir):
    """The shipped data (configurations and trajectories) are the independent
    implementation's, byte for byte; the README beside them is the project's own."""
    data = ("*.csv", "*.toml")
    shared = sorted(p.name for g in data for p in shared_reference_dir.glob(g))
    assert shared and shared == sorted(p.name for g in data for p in reference_dir.glob(g))
    for name in shared:
        assert (reference_dir / name).read_bytes() == (shared_reference_dir / name).read_bytes()
