"""The fit is never lost (issue 21): a profile grid point whose solve really fails.

An open-loop push (2 s, 20 positions x, Tsit5) fitting the damping ``C_x`` and
``C_theta``. Tsit5 needs about ``4 C_theta`` steps (measured: 54 at ``C_theta = 10``,
431 at 100, 1267 at 300), and the solver's budget is ``max_steps = 200``: the fit at
``C_theta = 10`` solves, while its profile, which the position hardly determines and so
spans the whole plausible range (a factor 30, to 300), reaches values where the solve
exhausts its step budget. (Faults that need no real solve are injected at the unit level
in ``tests/test_lm.py``, ``tests/test_calibrate.py`` and ``tests/test_posterior.py``.)
"""

import json

import numpy as np
from _runs import open_loop_run_toml

import mole_jax as mj
import mole_jax.cli

MAX_STEPS = 200
TRUTH = {
    "gravity": "moon",
    "soil": {"model": "constant", "k1": 10.0, "k2": 5.0},
    "damping": {"cx": 10.0, "cy": 10.0, "ctheta": 10.0},
    "drive": {"thrust": 20.0, "lateral": 0.05, "torque": 0.02, "duration": 2.0},
    "solver": {"method": "tsit5", "max_steps": MAX_STEPS},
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


def test_profile_grid_point_whose_solve_fails_is_marked_and_the_fit_kept(tmp_path, capsys):
    run = mj.load_run(TRUTH)
    ts = np.linspace(0.0, run.duration, 21)[1:]
    x = np.asarray(mj.outputs(run.model, mj.simulate(run.model, ts, run.solver))["x"])
    noisy = x + 0.005 * np.std(x) * np.random.default_rng(21).standard_normal(ts.size)
    np.savetxt(tmp_path / "push.csv", np.stack([ts, noisy], axis=1), delimiter=",",
               header="t,x", comments="")  # fmt: skip
    (tmp_path / "run.toml").write_text(open_loop_run_toml(MAX_STEPS))
    (tmp_path / "study.toml").write_text(_STUDY)
    out = tmp_path / "out"
    code = mj.cli.main(["calibrate", str(tmp_path / "study.toml"), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    doc = json.loads((out / "fit.json").read_text())
    # The fit is there, and so is the profile: its grid points beyond the solver's
    # budget are marked infeasible (not fitted, no chi2), the others are solved.
    assert code == 0, (code, err, doc["analysis_errors"])
    assert doc["analysis_errors"] == {}
    assert set(doc["parameters"]) == {"damping.cx", "damping.ctheta"}
    assert abs(doc["parameters"]["damping.cx"] - 10.0) < 1.0, doc["parameters"]
    (pr,) = doc["profiles"]
    assert pr["parameter"] == "damping.ctheta"
    # Within the plausible range: a factor 30 either way of the fitted value.
    fitted = doc["parameters"]["damping.ctheta"]
    assert max(pr["values"]) <= 30.0 * fitted * (1 + 1e-9)
    assert min(pr["values"]) >= fitted / 30.0 * (1 - 1e-9)
    bad = pr["infeasible"]
    assert bad and all(v > 40.0 for v in bad), pr
    for v, d in zip(pr["values"], pr["delta_chi2"], strict=True):
        assert (d is None) == (v in bad), pr
    assert pr["explored"][1] < min(bad) and pr["interval_95"][1] is None  # open above
    assert any("could not be solved" in w and "damping.ctheta" in w for w in doc["warnings"])
    assert (out / "fit.html").is_file() and (out / "profiles.png").is_file()
