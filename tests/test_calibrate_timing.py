"""The default calibration answers fast (issue 21): ``fit.json`` is written with the fit
and its statistics before the profiles, so that a run stopped during them keeps it.

The study is ``tests/test_calibrate_faults.py``'s (an open-loop push, 2 s, 20 positions,
fitting ``C_x`` and ``C_theta``, profiling ``C_theta``): the same compiled program, which
that file's test leaves in the compilation cache this one's subprocess reads.
"""

import json
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
from _runs import open_loop_run_toml

import mole_jax as mj

#: Compiles or runs long: left out of the quick tier (tests/conftest.py).
pytestmark = pytest.mark.slow


_RUN_TOML_DICT = {
    "gravity": "moon",
    "soil": {"model": "constant", "k1": 10.0, "k2": 5.0},
    "damping": {"cx": 10.0, "cy": 10.0, "ctheta": 10.0},
    "drive": {"thrust": 20.0, "lateral": 0.05, "torque": 0.02, "duration": 2.0},
    "solver": {"method": "tsit5", "max_steps": 200},
}

_STUDY = """\
[fit]
parameters = ["damping.cx", "damping.ctheta"]
profile = ["damping.ctheta"]
profile_points = 5
[[reference]]
config = "run.toml"
data = "push.csv"
name = "push"
"""


def _run_study(tmp_path):
    """The study's run, data and file in ``tmp_path``; returns the output folder."""
    (tmp_path / "run.toml").write_text(open_loop_run_toml(max_steps=200))
    run = mj.load_run(str(tmp_path / "run.toml"))
    ts = np.linspace(0.0, run.duration, 21)[1:]
    x = np.asarray(mj.outputs(run.model, mj.simulate(run.model, ts, run.solver))["x"])
    noisy = x + 0.005 * np.std(x) * np.random.default_rng(21).standard_normal(ts.size)
    np.savetxt(tmp_path / "push.csv", np.stack([ts, noisy], axis=1), delimiter=",",
               header="t,x", comments="")  # fmt: skip
    (tmp_path / "study.toml").write_text(_STUDY)
    return tmp_path / "out"


def _command(tmp_path, out) -> list[str]:
    return [sys.executable, "-c", "import sys; from mole_jax.cli import main; sys.exit(main())",
            "calibrate", str(tmp_path / "study.toml"), "--out", str(out)]  # fmt: skip


def test_run_killed_during_the_profiles_keeps_the_fit(tmp_path):
    out = _run_study(tmp_path)
    proc = subprocess.Popen(
        _command(tmp_path, out), stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True
    )
    seen = []
    try:
        for line in proc.stderr:
            seen.append(line)
            if "the fit is written to" in line:
                # Killed at once: fit.json is there before the line says so; the profiles
                # and the figures' drawing follow, and nothing is written again before
                # both are done.
                os.kill(proc.pid, signal.SIGKILL)
                break
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == -signal.SIGKILL, "".join(seen)
    assert "the profiles of damping.ctheta run" in seen[-1], "".join(seen)
    doc = json.loads((out / "fit.json").read_text())
    assert set(doc["parameters"]) == {"damping.cx", "damping.ctheta"}
    assert abs(doc["parameters"]["damping.cx"] - 10.0) < 1.0, doc["parameters"]
    assert doc["std_error"]["damping.cx"] is not None
    assert doc["profiles"] == [] and doc["profiles_pending"] == ["damping.ctheta"]
    assert set(doc["phase_wall_s"]) == {"fit", "statistics"}
    assert not (out / "profiles.png").exists()


def test_the_fit_s_figures_are_drawn_while_the_profiles_run(tmp_path):
    # Not killed: the figures and fit.html of the fit are drawn in a thread beside the
    # profiles, each phase of the console's accounting is a line, and the files at the
    # end are those of the whole run.
    out = _run_study(tmp_path)
    proc = subprocess.run(_command(tmp_path, out), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "the fit's figures and fit.html are written" in proc.stderr
    doc = json.loads((out / "fit.json").read_text())
    assert doc["profiles_pending"] == [] and doc["profiles"][0]["parameter"] == "damping.ctheta"
    assert (out / "profiles.png").is_file() and (out / "fit_push.png").is_file()
    assert "are still" not in (out / "fit.html").read_text()


def test_profile_start_keeps_a_parameter_near_its_bound_there():
    # The fit of joint.toml ends with K_D2 at 10.0013 against its bound 10 (of [10, 1e5]):
    # each grid point's start must not push it off (a margin of 0.1 % of the bounds' span
    # moved it to 110, and the profile fits then spent tens of iterations walking back).
    from types import SimpleNamespace

    from mole_jax._calibrate import _profile

    free = [SimpleNamespace(signed=False, lo=10.0, hi=1e5),
            SimpleNamespace(signed=False, lo=0.0, hi=np.inf)]  # fmt: skip
    problem = SimpleNamespace(free=free, to_transformed=lambda p: p)
    q_from = np.log([10.0013, 5.0])
    # The Gauss-Newton model moves the first parameter down, into its bound, as the
    # second (profiled) goes up.
    h = np.array([[1.0, 1.0], [1.0, 1.0]])
    p = _profile.conditional_start(problem, h, q_from, 1, 50.0)
    assert p[1] == pytest.approx(50.0)
    assert 10.0 < p[0] < 10.0013, p
    # Inside its bounds, a parameter moves as the model says.
    p = _profile.conditional_start(problem, np.eye(2), np.log([500.0, 5.0]), 1, 50.0)
    assert p[0] == pytest.approx(500.0)


def test_a_few_starts_run_on_the_program_of_one_point(tmp_path):
    # Three starts of the push above: no program for their batch is compiled (its first
    # compile costs several times the one-point program's), and the starts are fitted.
    from mole_jax._calibrate import _problem

    run = mj.load_run(_RUN_TOML_DICT)
    ts = np.linspace(0.0, run.duration, 21)[1:]
    x = np.asarray(mj.outputs(run.model, mj.simulate(run.model, ts, run.solver))["x"])
    start = {**_RUN_TOML_DICT, "damping": {"cx": 20.0, "cy": 10.0, "ctheta": 15.0}}
    ref = mj.Reference(start, {"t": ts, "x": x}, name="push")
    r = mj.calibrate([ref], ["damping.cx", "damping.ctheta"], progress=False, profile=None,
                     solver=mj.LevenbergMarquardt(steps=5),
                     multistart=mj.MultiStart(starts=3, spread=2.0))  # fmt: skip
    ms = r.multistart
    assert ms["starts"] == 3 and ms["failed"] == 0
    assert r.loss_final < r.loss_history[0]
    # Each structure's first argument is the points q, (batch, parameters).
    batches = {shape[0] for (shape, _), *_ in _problem.evaluation_program.structures()}
    assert batches == {1}, batches
