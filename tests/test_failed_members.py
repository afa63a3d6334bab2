"""Failed members are reported as failed everywhere: a sweep some of whose members fail
exits 5, one all of whose members fail exits 3, each with a line on stderr naming them;
every metric of a failed member is blank in summary.csv and NaN in sweep.nc (only its
duration, path length and solver steps are kept), and the plots do not draw it.

One open-loop structure (1 s simulated, a step budget of 100, chunks of two): the members
that fail ask for tolerances the budget cannot reach (tolerances are data, so one compiled
chunk function serves every sweep here).
"""

import csv

import numpy as np
import pytest
import xarray as xr

from mole_jax import _sweep
from mole_jax._sweep import SUMMARY_UNITS
from mole_jax._sweep._dataset import KEPT_WHEN_FAILED
from mole_jax._sweep._plots import drawn_metric
from mole_jax.cli import main
from mole_jax.cli.sweep import ALL_FAILED, SOME_FAILED

SWEEP = """\
[drive]
thrust = 5.0
duration = 1.0
[solver]
max_steps = 100
[sweep]
mode = "zip"
"solver.rtol" = {rtol}
"solver.atol" = {atol}
num_save = 5
chunk_size = 2
"""
#: Tolerances within the step budget, and beyond it.
EASY, HARD = (1e-4, 1e-7), (1e-10, 1e-13)
METRICS = [k for k in SUMMARY_UNITS if k not in KEPT_WHEN_FAILED]


def _sweep_cli(tmp_path, name, members, capsys):
    f = tmp_path / f"{name}.toml"
    rtol, atol = ([m[i] for m in members] for i in (0, 1))
    f.write_text(SWEEP.format(rtol=rtol, atol=atol))
    out = tmp_path / name
    code = main(["sweep", str(f), "--out", str(out), "--quiet"])
    captured = capsys.readouterr()
    with open(out / "summary.csv") as fh:
        rows = list(csv.DictReader(fh))
    with xr.open_dataset(out / "sweep.nc") as nc:
        ds = nc.load()
    return code, captured, rows, ds


def _assert_failed_blank(rows, ds, failed: list[int]) -> None:
    flat = _sweep.flat_members(ds)
    status = [str(s) for s in flat["status"].values]
    assert [i for i, s in enumerate(status) if s != "ok"] == failed
    csv_metrics = [c for c in _sweep.SUMMARY_CSV_COLUMNS if c not in (*KEPT_WHEN_FAILED, "status")]
    for i, row in enumerate(rows):
        if i in failed:
            assert "steps" in row["status"], row["status"]
            assert all(row[c] == "" for c in csv_metrics), row
            assert row["duration"] != "", row
            assert int(row["num_steps"]) == 100  # the budget, spent
        else:
            assert row["status"] == "ok" and all(row[c] != "" for c in ("final_x", "work")), row
    for name in METRICS:
        v = np.asarray(flat[name].values, dtype=float)
        assert np.isnan(v[failed]).all(), name
    # Open loop: no plan, so these are NaN for every member; the others are finite when ok.
    planless = {"max_Rc_over_R", "mean_Rc_over_R", "rms_error", "max_error"}
    ok = [i for i in range(len(status)) if i not in failed]
    for name in set(METRICS) - planless:
        assert np.isfinite(np.asarray(flat[name].values, dtype=float)[ok]).all(), name


@pytest.mark.slow
def test_some_failed_exits_5_and_blanks_every_metric(tmp_path, capsys):
    code, captured, rows, ds = _sweep_cli(tmp_path, "some", [EASY, HARD, EASY], capsys)
    assert code == SOME_FAILED == 5
    head, *members = captured.err.strip().splitlines()
    assert head.startswith("mole-jax sweep: 1 of 3 members failed (exit status 5)"), head
    assert members == [
        "  member 1 (solver.rtol = 1e-10, solver.atol = 1e-13): " + str(ds["status"].values[1])
    ]
    assert "3 members, 1 failed" in captured.out
    _assert_failed_blank(rows, ds, [1])


def test_all_failed_exits_3(tmp_path, capsys):
    code, captured, rows, ds = _sweep_cli(tmp_path, "all", [HARD, HARD], capsys)
    assert code == ALL_FAILED == 3
    assert captured.err.startswith("mole-jax sweep: all 2 members failed (exit status 3)")
    _assert_failed_blank(rows, ds, [0, 1])


def test_the_plots_do_not_draw_failed_members():
    """The plots take a failed member's metric as NaN (not drawn), whatever it holds."""
    ds = xr.Dataset({"max_F_over_P": ("member", [0.1, 0.2])})
    drawn = drawn_metric(ds, "max_F_over_P", np.array([True, False]))
    assert drawn[0] == 0.1 and np.isnan(drawn[1])
