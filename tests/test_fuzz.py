"""Fuzzed inputs: generated configurations, sweep files, design studies, calibration
studies and reference CSVs each give a validated object (nothing is solved) or a one-line
`ConfigError` naming the file; a rejected file gets exit status 2 from the command line,
one line on stderr, no traceback and nothing written.

The generators and the property are `benchmarks/fuzz_inputs.py`'s (which runs thousands
of examples once; docs/reliability.md, "Fuzzed inputs"). Here a bounded number of each,
seeded (``derandomize``), so a run is the same every time; then each finding of the long
run, fixed, as a regression case.
"""

import json
import pathlib
import re
import subprocess
import sys
import tempfile
import tomllib
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

import mole_jax as mj
from mole_jax._sweep import prepare

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import fuzz_inputs as fz  # noqa: E402

#: Seeded and bounded: the same examples every run, within the suite's time.
FUZZ = settings(
    derandomize=True,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


def _fuzz(kind: str, examples: int) -> None:
    """``examples`` seeded files of ``kind``: each validated, or refused in one line
    naming it (and then by the command line: exit status 2, nothing written); and some of
    each (else the property was tested on one side only)."""
    strategy, check = fz.KINDS[kind]
    seen = set()

    @settings(FUZZ, max_examples=examples)
    @given(strategy())
    def one(example):
        with tempfile.TemporaryDirectory() as tmp:
            folder = pathlib.Path(tmp)
            path, got = check(folder, example)
            seen.add(got is not None)
            if got is None:
                fz.check_cli(kind, path, folder)

    one()
    assert seen == {True, False}, seen


@settings(FUZZ, max_examples=60)
@given(fz.design_studies())
def test_the_toml_writer_round_trips(raw):
    """The generated dicts are the files' contents: `fuzz_inputs.toml_text` written, then
    read back, is the dict (NaN compared as text)."""
    assert json.dumps(tomllib.loads(fz.toml_text(raw)), sort_keys=True) == json.dumps(
        raw, sort_keys=True
    )


def test_fuzzed_configurations():
    _fuzz("config", 100)


def test_fuzzed_sweep_files():
    _fuzz("sweep", 50)


def test_fuzzed_design_studies():
    _fuzz("design", 50)


def test_fuzzed_calibration_studies():
    _fuzz("study", 50)


def test_fuzzed_reference_csvs():
    _fuzz("csv", 100)


# --------------------------------------------------------------------------------------
# The long run's findings, fixed: each as a regression case
# --------------------------------------------------------------------------------------


def _write(folder: pathlib.Path, name: str, text: str) -> pathlib.Path:
    path = folder / name
    path.write_text(text)
    return path


def _refused(fn, path: pathlib.Path, *parts: str) -> str:
    with pytest.raises(mj.ConfigError) as info:
        fn(path)
    text = str(info.value)
    assert "\n" not in text and str(path) in text, text
    for part in parts:
        assert part in text, text
    return text


def _prepared(path):
    from mole_jax._calibrate._references import prepare_reference

    return prepare_reference(mj.Reference(None, path), 0, [])


def test_a_base_configuration_error_in_a_sweep_file_names_the_file(tmp_path):
    """Issue 23: a typo in a sweep file's [plan] said "sweep: unknown key plan.sped",
    naming no file; a member's bad value named none either."""
    f = _write(tmp_path, "s.toml", '[plan]\nsped = 0.01\n[sweep]\n"plan.radius" = [30.0]\n')
    _refused(lambda p: prepare(mj.load_sweep(p)), f,
             "unknown key plan.sped (did you mean plan.speed?)")  # fmt: skip
    f = _write(tmp_path, "m.toml", '[sweep]\n"plan.radius" = [30.0, -1.0]\n')
    _refused(lambda p: prepare(mj.load_sweep(p)), f,
             "member 1 (plan.radius=-1.0): plan.radius must be > 0")  # fmt: skip
    # Given in Python, as before: "sweep: ..." and "sweep member i (...)".
    with pytest.raises(mj.SweepError, match=r"^sweep member 1 \(plan.radius=-1.0\)"):
        prepare({}, {"plan.radius": [30.0, -1.0]})


SWEEP_CASES = {
    # The long run: a sweep whose base gives a tiny save interval laid out its save times
    # before counting them (NumPy's "Maximum allowed size exceeded", or 36 TiB asked).
    "a tiny save interval": (
        '[solver]\nsave_interval = 2e-238\n[sweep]\n"plan.radius" = [30.0, 40.0]\n',
        "solver.save_interval = 2e-238 s gives",
    ),
    # Found beside it: saved states per member without the bound one run has.
    "num_save past the saved-time budget": (
        '[sweep]\nnum_save = 100000000000\n"plan.radius" = [30.0]\n',
        "sweep: num_save must be at most 2e+06",
    ),
    # And chunks of padding: chunk_size = 1e9 for one member (its arrays, 1e9 rows).
    "chunk_size far past the members": (
        '[sweep]\nchunk_size = 1000000000\n"plan.radius" = [30.0]\n',
        "sweep: chunk_size = 1000000000 is more than the sweep's members (1)",
    ),
}


@pytest.mark.parametrize("case", list(SWEEP_CASES))
def test_sweep_file_findings(tmp_path, case):
    text, part = SWEEP_CASES[case]
    f = _write(tmp_path, "s.toml", text)
    _refused(lambda p: prepare(mj.load_sweep(p)), f, part)


@pytest.mark.parametrize("table", ["[plan]\nspeed = 5e-324\n", "[plan]\ntotal_depth = 1.7e308\n"])
def test_a_plan_whose_duration_overflows_is_refused(tmp_path, table):
    """The long run, with numbers far from the defaults: a speed or a depth within its
    bounds whose plan lasts an infinite time failed on "cannot convert float NaN to
    integer" while laying out the save times; one member of a sweep likewise."""
    f = _write(tmp_path, "run.toml", table)
    _refused(mj.load_run, f, "the plan's duration", "is not finite")
    s = _write(tmp_path, "s.toml", '[sweep]\n"plan.speed" = [0.01, 5e-324]\n')
    _refused(lambda p: prepare(mj.load_sweep(p)), s, "member 1 (plan.speed=5e-324)")


@pytest.mark.parametrize(
    "raw, part",
    [
        ({"soil": {"k1": 1e300, "k2_over_k1": 1e300}}, "soil.k2 = soil.k2_over_k1 * soil.k1"),
        ({"drive": {"thrust_bar": 1e308}}, "drive.thrust = drive.thrust_bar * k1 L_B"),
    ],
)
def test_a_derived_key_that_overflows_is_refused(raw, part):
    """The long run: a derived key's value overflowed to inf (NumPy's overflow warning on
    stderr beside the one line, and an infinite stiffness or thrust accepted)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(mj.ConfigError, match=re.escape(part) + " is not finite"):
            mj.load_run(raw, name="case.toml")


def test_a_step_budget_past_what_the_solver_counts_is_refused(tmp_path):
    """Found in review of the long run's accepted files: solver.max_steps = 1e20 loaded,
    then the solve failed on an integer overflow (a traceback, after validation)."""
    f = _write(tmp_path, "run.toml", "[solver]\nmax_steps = 100000000000000000000\n")
    _refused(mj.load_run, f, "solver.max_steps must be a positive integer below 2**63")
    f = _write(tmp_path, "ok.toml", f"[solver]\nmax_steps = {2**62}\n")
    assert mj.load_run(f).solver.max_steps == 2**62


CSV_CASES = {
    # Issue 23: a bad cell said "line 11" (blank lines not counted), a duplicated time
    # "row 30" for file line 31. Every message now gives the file's line, as an editor
    # counts it, and the column.
    "text in a number cell, after a blank line": (
        "t,x\n0,0.1\n\n1,0.2\n2,abc\n",
        ["line 5, column x: not a number: 'abc'"],
    ),
    "a duplicated time": (
        "t,x\n0,0.1\n1,0.2\n1,0.3\n",
        ["column t must be strictly increasing (line 4: 1 again after 1)"],
    ),
    "times not monotone": (
        "t,x\n0,0.1\n2,0.2\n\n1,0.3\n",
        ["column t must be strictly increasing (line 5: 1 after 2)"],
    ),
    "a missing time": ("t,x\n0,0.1\n,0.2\n2,0.3\n", ["NaN or missing values (first at line 3)"]),
    "a negative time": ("t,x\n-1,0.1\n2,0.2\n", ["column t must be >= 0", "line 2: -1"]),
    "a units row": (
        "t,x,P\ns,m,N\n0,0.1,1\n1,0.2,2\n",
        ["line 2: no numbers (s, m, N): a units row?"],
    ),
    "a used column named twice": (
        "t,x,x\n0,0.1,0.2\n1,0.2,0.3\n",
        ["line 1: column x is named 2 times in the header"],
    ),
    "no time column": ("time,x\n0,1\n1,2\n", ["line 1: no column 't' (header: time, x)"]),
    "no usable column": ("t,z\n0,1\n1,2\n", ["line 1: no usable column"]),
    "a header only": ("\nt,x\n", ["no data rows (only the header, line 2)"]),
    "a row too short": ("x,t\n0.1,0\n0.2\n0.3,2\n", ["column t has NaN", "first at line 3"]),
}


@pytest.mark.parametrize("case", list(CSV_CASES))
def test_reference_csv_errors_give_the_file_line_and_column(tmp_path, case):
    text, parts = CSV_CASES[case]
    f = _write(tmp_path, "ref.csv", text)
    _refused(_prepared, f, *parts)
    if case == "a missing time":  # as arrays: the row (1-based), as before
        with pytest.raises(mj.ConfigError, match=r"first at row 2"):
            from mole_jax._calibrate._references import prepare_reference

            data = {"t": np.array([0.0, np.nan, 2.0]), "x": np.array([0.1, 0.2, 0.3])}
            prepare_reference(mj.Reference(None, data), 0, [])


def test_a_quoted_cell_over_two_lines_counts_from_its_row_start(tmp_path):
    f = _write(tmp_path, "ref.csv", 't,x,note\n0,0.1,"a\nb"\n1,abc,c\n')
    _refused(_prepared, f, "line 4, column x: not a number: 'abc'")


def test_a_rejected_file_through_the_real_command_line(tmp_path):
    """A real process (the console script's path, ``python -m mole_jax``): exit status 2,
    one line on stderr, no traceback, nothing written; for a configuration, a sweep file
    and a reference CSV (through its study)."""
    files = {
        "simulate": _write(tmp_path, "run.toml", "[plan]\nsped = 0.01\n"),
        "sweep": _write(tmp_path, "sweep.toml", '[sweep]\n"plan.radius" = [30.0, "far"]\n'),
        "calibrate": _write(
            tmp_path,
            "study.toml",
            '[fit]\nparameters = ["soil.k1"]\n[[reference]]\ndata = "ref.csv"\n',
        ),  # fmt: skip
    }
    _write(tmp_path, "ref.csv", "t,x\n0,0.1\n\n1,0.2\n2,abc\n")
    for command, f in files.items():
        out = tmp_path / f"out-{command}"
        proc = subprocess.run(
            [sys.executable, "-m", "mole_jax", command, str(f), "--out", str(out), "--quiet"],
            capture_output=True, text=True, cwd=tmp_path, timeout=120,
        )  # fmt: skip
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2, proc.stderr
        assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
        assert lines[0].startswith(f"mole-jax {command}: error: ") and str(f) in lines[0]
        assert not out.exists() and not list(tmp_path.glob(".out-*"))
    assert "line 5, column x" in lines[0]
