"""Calibration (issue 4): recovery of known parameters from noisy synthetic references,
identifiability warnings, the fit's gradient against finite differences, the CLI.

Every fit here shares one compiled structure (one PD-tracking reference of 60 times,
four free parameters), so the loss-and-gradient and the Jacobian compile once.
"""

import json
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import mole_jax as mj
import mole_jax.cli
from mole_jax import _calibrate as cal
from mole_jax._calibrate import _loss, _problem, _transforms
from mole_jax._progress import AbstractProgressMeter

#: Tests using these fixtures (compiled fits and designs) are left out of the quick
#: tier (tests/conftest.py).
SLOW_FIXTURES = ("reference", "recovery", "lm_fit")

PLAN = {"kickoff_depth": 0.3, "radius": 5.0, "angle_deg": 5.0, "total_depth": 1.0, "speed": 0.005}
TRUTH = {"control.kp[0]": 1e3, "control.kd[0]": 100.0, "damping.cx": 10.0, "damping.ctheta": 100.0}
FITTED = list(TRUTH)
N_TIMES = 60
NOISE = 0.005  # fraction of each channel's standard deviation


def _config(kp0, kd0, cx, ctheta, **extra):
    return {
        "control": {"kp": [kp0, 8e3, 1e4], "kd": [kd0, 100.0, 1e4]},
        "damping": {"cx": cx, "ctheta": ctheta},
        "plan": dict(PLAN),
        **extra,
    }


TRUTH_CONFIG = _config(1e3, 100.0, 10.0, 100.0)
# Off by a factor of 2.5 in every fitted parameter.
START_CONFIG = _config(400.0, 250.0, 25.0, 40.0)


@pytest.fixture(scope="module")
def reference():
    """Truth run through the independent `simulate` + `outputs` path, plus noise."""
    run = mj.load_run(TRUTH_CONFIG)
    ts = np.linspace(0.0, run.duration, N_TIMES + 1)[1:]
    out = mj.outputs(run.model, mj.simulate(run.model, ts, run.solver))
    rng = np.random.default_rng(12345)
    data = {"t": ts}
    for c in cal.CHANNELS:
        clean = np.asarray(out[c])
        data[c] = clean + NOISE * np.std(clean) * rng.standard_normal(ts.size)
    return data


def _traces():
    """How often the compiled loss-and-gradient has been traced, and the residuals'
    Jacobian compiled."""
    return {
        "loss_and_grad": eqx.debug.get_num_traces(_problem.loss_and_grad),
        "evaluation": _problem.evaluation_program.compilations,
    }


@pytest.fixture(scope="module")
def traces_before():
    return _traces()


@pytest.fixture(scope="module")
def recovery(reference, traces_before):
    return mj.calibrate(
        [mj.Reference(START_CONFIG, reference)], FITTED, solver=mj.LBFGS(steps=80),
        progress=False, profile=None,
    )  # fmt: skip


def test_recovers_identifiable_parameters(recovery):
    r = recovery
    assert r.converged, r.stop_reason
    assert r.loss_final < 1e-3 * r.loss_initial
    # Stated tolerances (relative): the data pin K_P1 and C_theta to < 0.1 %, C_x to
    # ~2 % (1 sigma); allow about three standard errors.
    tolerance = {"control.kp[0]": 0.01, "damping.cx": 0.1, "damping.ctheta": 0.01}
    for key, tol in tolerance.items():
        truth, fit, err = TRUTH[key], r.parameters[key], r.std_error[key]
        assert abs(fit - truth) < tol * truth, (key, fit, truth)
        # The reported standard errors cover the truth.
        assert err is not None and err > 0
        assert abs(fit - truth) < 3 * err, (key, fit, err, truth)
    # K_D1 acts on the rate error, which is large only just after a jump of the planned
    # rate: samples 3.3 s apart cannot see the transients, and the one sample on a jump
    # (the plan's end, the last sample: two-valued forces, left out) is not fitted. The
    # report says K_D1 is poorly determined.
    assert [e["t"] for e in r.jump_samples] == [pytest.approx(r.references[0]["t"][-1])]
    assert (
        r.relative_std_error["control.kd[0]"] is None or r.relative_std_error["control.kd[0]"] > 1
    )
    assert any("control.kd[0]" in w and "poorly determined" in w for w in r.warnings)
    # RMS residual after the fit is at the noise level, and far below the start.
    for c in cal.CHANNELS:
        assert r.rms_after["ref0"][c] <= r.rms_before["ref0"][c] * 1.0001
    assert r.rms_after["ref0"]["P"] < 3 * NOISE * np.nanstd(r.references[0]["data"]["P"])
    corr = np.asarray(r.correlation)
    assert corr.shape == (4, 4) and np.allclose(corr, corr.T) and np.allclose(np.diag(corr), 1)


def test_non_identifiable_combination_is_flagged(reference, recovery):
    # Friction and density enter only through k_f = mu rho g pi R L_B: their ratio is
    # undetermined. (Same structure as the recovery fit: no new compilation.)
    r = mj.calibrate(
        [mj.Reference(TRUTH_CONFIG, reference)],
        ["soil.friction", "soil.density", "damping.cx", "damping.ctheta"],
        solver=mj.LBFGS(steps=3), progress=False,
    )  # fmt: skip
    flagged = [w for w in r.warnings if "cannot determine the combination" in w]
    assert flagged, r.warnings
    assert any("soil.friction" in w and "soil.density" in w for w in flagged), flagged
    assert r.std_error["soil.friction"] is None and r.std_error["soil.density"] is None
    # The well-determined ones keep finite errors.
    assert r.std_error["damping.ctheta"] is not None
    # By default the undetermined ones are profiled, and the profile is flat: open
    # intervals (the ratio moves freely; along the grid the other one compensates).
    profiled = {p["parameter"]: p for p in r.profiles}
    assert set(profiled) == {"soil.friction", "soil.density"}
    for p in profiled.values():
        assert not p["bounded"] and max(d for d in p["delta_chi2"] if d is not None) < 1.0, p


def test_gradient_matches_finite_differences(reference, recovery):
    # Tight tolerances (data, not structure: no recompilation) so that the adaptive
    # solver's discretisation does not blur the central differences.
    config = _config(600.0, 180.0, 15.0, 70.0, solver={"rtol": 1e-9, "atol": 1e-12})
    problem = mj.build_problem([mj.Reference(config, reference)], FITTED)
    u = problem.u0 + np.array([0.05, -0.1, 0.02, 0.1])
    _, grad, ok = problem.loss_and_grad(u)
    assert ok
    h = 1e-3
    fd = np.empty_like(grad)
    for j in range(u.size):
        e = np.zeros_like(u)
        e[j] = h
        fd[j] = (problem.loss_and_grad(u + e)[0] - problem.loss_and_grad(u - e)[0]) / (2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-4 * np.max(np.abs(fd)))


def test_adam_descends_without_recompiling(reference, recovery):
    r = mj.calibrate(
        [mj.Reference(START_CONFIG, reference)], FITTED,
        solver=mj.Adam(steps=15, learning_rate=0.1), progress=False, profile=None,
    )  # fmt: skip
    assert r.steps == 15 and len(r.loss_history) == 16
    assert r.loss_history[-1] < 0.2 * r.loss_history[0]
    assert r.settings["optimizer"] == "adam" and r.settings["schedule"] == "cosine"
    assert not r.converged  # 15 steps are not enough, and the report says so
    assert any("did not converge" in w for w in r.warnings)
    # The default gradient is the forward-mode Jacobian program's 2 J^T W r; the
    # reverse-mode program's (compiled once in this file) takes the same steps.
    rev = mj.calibrate(
        [mj.Reference(START_CONFIG, reference)], FITTED,
        solver=mj.Adam(steps=15, learning_rate=0.1, gradient="reverse"), progress=False,
        profile=None,
    )  # fmt: skip
    np.testing.assert_allclose(rev.loss_history, r.loss_history, rtol=1e-8)


class _RecordingMeter(AbstractProgressMeter):
    def __init__(self):
        self.events = []

    def init(self, label, total=None, unit=""):
        self.events.append(("init", label, total))

    def step(self, done, info=""):
        self.events.append(("step", done, info))

    def close(self, info=""):
        self.events.append(("close", info))

    def message(self, text):
        self.events.append(("message", text))


@pytest.mark.parametrize("optimizer", ["lm", "lbfgs"])
def test_progress_meter_and_callback(reference, recovery, optimizer):
    solver = mj.LevenbergMarquardt(steps=3) if optimizer == "lm" else mj.LBFGS(steps=3)
    refs = [mj.Reference(START_CONFIG, reference)]
    meter = _RecordingMeter()
    mj.calibrate(refs, FITTED, solver=solver, progress=meter, profile=None)
    kinds = [e[0] for e in meter.events]
    # Compiling, optimising (with a total), for L-BFGS the statistics' Jacobian, and the
    # statistics themselves: every phase has its line.
    label = "optimising (Levenberg-Marquardt)" if optimizer == "lm" else "optimising"
    assert kinds.count("init") == kinds.count("close") == (3 if optimizer == "lm" else 4)
    assert meter.events[-2][1].startswith("statistics")
    assert ("init", label, 3) in meter.events
    steps = [e for e in meter.events if e[0] == "step"]
    assert [e[1] for e in steps] == [1, 2, 3] and all(e[2].startswith("loss ") for e in steps)
    calls = []
    r = mj.calibrate(refs, FITTED, solver=solver, progress=lambda *a: calls.append(a),
                     profile=None)  # fmt: skip
    assert [c[0] for c in calls] == [1, 2, 3] and [c[1] for c in calls] == r.loss_history[1:]


def test_compiles_once(recovery, traces_before):
    # All fits of this file (same structure, new values) used one trace of the loss, and
    # one compilation of the residuals' Jacobian, for one point: the fits, the statistics
    # and the profiles (whose grid points run one at a time on it, not as a batch of 9
    # that would compile a second program).
    traces = _traces()
    assert traces["loss_and_grad"] - traces_before["loss_and_grad"] == 1
    shapes = {s[0][0] for s in _problem.evaluation_program.structures() if s[0][0][1] == 4}
    assert shapes == {(1, 4)}, shapes
    assert traces["evaluation"] - traces_before["evaluation"] <= len(shapes)


# --------------------------------------------------------------------------------------
# The default optimiser, real data (outliers, gaps, plan jumps), profiles
# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def lm_fit(reference, traces_before):
    return mj.calibrate([mj.Reference(START_CONFIG, reference)], FITTED, progress=False,
                        profile=None)  # fmt: skip


def test_default_converges_to_the_best_loss(lm_fit, recovery):
    # Levenberg-Marquardt (the default) from 2.5x off: converged in tens of iterations
    # (one Jacobian each), to a loss no worse than L-BFGS's, at the same values of the
    # parameters the data determine (within half a standard error: K_D1, undetermined,
    # ends elsewhere, and the others correlate with it a little).
    r = lm_fit
    assert r.settings["optimizer"] == "lm" and r.converged, r.stop_reason
    assert r.steps <= 60 and r.evaluations == r.steps + 1, (r.steps, r.evaluations)
    assert r.loss_final <= recovery.loss_final * (1 + 1e-6), (r.loss_final, recovery.loss_final)
    for name, v, e in zip(r.names, r.values, r.errors, strict=True):
        if r.relative_std_error[name] is not None and r.relative_std_error[name] < 1:
            assert abs(v - recovery.parameters[name]) < 0.5 * e, (
                name,
                v,
                recovery.parameters[name],
            )
    assert r.gauss_newton_decrement < 1e-6


def _with_outlier(reference, k=30, channel="x", size=50.0):
    data = {c: np.array(v, copy=True) for c, v in reference.items()}
    data[channel][k] += size * NOISE * np.std(reference[channel])
    return data


def test_outlier_reported_and_robust_fit_ignores_it(reference, lm_fit):
    # One gross outlier (50 noise standard deviations in x at t_30).
    data = _with_outlier(reference)
    plain = mj.calibrate([mj.Reference(START_CONFIG, data)], FITTED, progress=False,
                         profile=None)  # fmt: skip
    top = plain.outliers[0]
    assert (top["channel"], top["t"]) == ("x", float(reference["t"][30])), plain.outliers[:3]
    assert abs(top["z"]) > 20 and any("outlier" in w for w in plain.warnings)
    # z is data minus model: +50 sd injected into the data.
    assert top["z"] > 0 and top["data_minus_model"] > 0
    robust = mj.calibrate([mj.Reference(START_CONFIG, data)], FITTED, progress=False,
                          profile=None, robust=mj.Robust())  # fmt: skip
    assert robust.converged and robust.settings["loss"] == "huber"
    # The history runs through the least-squares fit and the refits: it starts at the
    # plain fit's start, and the steps count every round.
    assert robust.loss_history[0] == plain.loss_history[0]
    assert robust.steps > plain.steps and len(robust.loss_history) > robust.steps
    assert robust.outliers and robust.outliers[0]["t"] == top["t"]
    shift_plain, shift_robust = [], []
    for j, err in enumerate(lm_fit.errors):
        shift_plain.append(abs(plain.values[j] - lm_fit.values[j]) / err)
        shift_robust.append(abs(robust.values[j] - lm_fit.values[j]) / err)
    # Robust: no estimate moves by more than one standard error of the clean fit; the
    # plain fit is pulled further.
    assert max(shift_robust) < 1.0, shift_robust
    assert max(shift_plain) > max(shift_robust), (shift_plain, shift_robust)


def test_missing_values_are_left_out(reference, lm_fit):
    data = {c: np.array(v, copy=True) for c, v in reference.items()}
    data["P"][[3, 10, 11]] = np.nan
    data["x"][40] = np.nan
    problem = mj.build_problem([mj.Reference(START_CONFIG, data)], FITTED)
    (r,) = problem.refs
    # 4 missing, and the forces of the last sample (on the plan's end: a jump).
    assert r.mask.sum() == 6 * N_TIMES - 4 - 3 and np.all(np.isfinite(r.obs))
    assert any("missing values" in w and "P: 3" in w and "x: 1" in w for w in problem.warnings)
    fit = mj.calibrate([mj.Reference(START_CONFIG, data)], FITTED, progress=False,
                       profile=None)  # fmt: skip
    assert fit.converged and all(v is not None for v in fit.rms_after["ref0"].values())
    for j, err in enumerate(lm_fit.errors):
        assert abs(fit.values[j] - lm_fit.values[j]) < err
    with pytest.raises(
        mj.ConfigError, match=r"column x has NaN or missing values \(first at row 41"
    ):
        mj.build_problem([mj.Reference(START_CONFIG, data, missing="error")], FITTED)


def test_forces_on_a_plan_jump_are_left_out(reference):
    # The plan's end (the last sample, the run's duration) is a jump of the planned rate
    # to 0: the model's forces are two-valued there. Whichever side a log recorded, P, F,
    # M there are not fitted (the positions are); nowhere else.
    run = mj.load_run(TRUTH_CONFIG)
    k = N_TIMES - 1
    sol = mj.simulate(run.model, reference["t"], run.solver)
    sides = [np.asarray(run.model.driver.forces(reference["t"][k], sol.ys[k], run.model.robot, c))
             for c in ("left", "right")]  # fmt: skip
    assert abs(sides[0][0] - sides[1][0]) > 5 * NOISE * np.std(reference["P"])
    for side in sides:
        data = {c: np.array(v, copy=True) for c, v in reference.items()}
        data["P"][k], data["F"][k], data["M"][k] = side
        problem = mj.build_problem([mj.Reference(TRUTH_CONFIG, data)], FITTED)
        (r,) = problem.refs
        assert [e["t"] for e in r.jump_samples] == [float(reference["t"][k])]
        assert r.jump_samples[0]["channels"] == ["P", "F", "M"]
        assert r.mask[k].tolist() == [1, 1, 1, 0, 0, 0] and r.mask.sum() == 6 * N_TIMES - 3
        assert any("left out" in w and f"{reference['t'][k]:g}" in w for w in problem.warnings)


def test_profile_of_a_well_determined_parameter_matches_gauss_newton(reference, lm_fit):
    r = mj.calibrate([mj.Reference(START_CONFIG, reference)], FITTED, progress=False,
                     profile=mj.ProfileLikelihood(["damping.ctheta"]))  # fmt: skip
    (pr,) = r.profiles
    assert pr["parameter"] == "damping.ctheta" and pr["bounded"]
    lo, hi = pr["interval_95"]
    wlo, whi = pr["gauss_newton_95"]
    j = r.names.index("damping.ctheta")
    width = whi - wlo
    assert lo < r.values[j] < hi
    assert abs(lo - wlo) < 0.15 * width and abs(hi - whi) < 0.15 * width, (pr, wlo, whi)


# --------------------------------------------------------------------------------------
# Pieces without compilation
# --------------------------------------------------------------------------------------


def test_cy_follows_cx_unless_given(reference):
    problem = mj.build_problem([mj.Reference(START_CONFIG, reference)], ["damping.cx"])
    model = problem.objective.models(np.array([7.0]))[0]
    assert float(model.damping.cx) == 7.0 and float(model.damping.cy) == 7.0
    given = _config(400.0, 250.0, 25.0, 40.0)
    given["damping"]["cy"] = 3.0
    problem = mj.build_problem([mj.Reference(given, reference)], ["damping.cx"])
    model = problem.objective.models(np.array([7.0]))[0]
    assert float(model.damping.cx) == 7.0 and float(model.damping.cy) == 3.0


def test_shared_key_is_one_parameter_and_lists_expand(reference):
    refs = [mj.Reference(START_CONFIG, reference, name="a"),
            mj.Reference(TRUTH_CONFIG, reference, name="b")]  # fmt: skip
    problem = mj.build_problem(refs, ["control.kp", "damping.ctheta"], frozen=["control.kp[2]"])
    assert problem.names == ["control.kp[0]", "control.kp[1]", "damping.ctheta"]
    models = problem.objective.models(np.array([1.0, 2.0, 3.0]))
    for m, kp2 in zip(models, (1e4, 1e4), strict=True):
        np.testing.assert_array_equal(np.asarray(m.driver.kp), [1.0, 2.0, kp2])
        assert float(m.damping.ctheta) == 3.0


@pytest.mark.parametrize(
    "kind,lo,hi",
    [
        ("log", 0.0, 1.0),
        ("log", 2.0, 1.0),
        ("softplus", 0.0, 1.0),
        ("logistic", 0.0, 50.0),
        ("loglogistic", 1.0, 50.0),
    ],
)
def test_transforms_round_trip(kind, lo, hi):
    p = np.array([10.0])
    args = (np.array([lo]), np.array([hi]), np.array([10.0 - lo]))
    u = _transforms.from_natural(p, (kind,), *args)
    back = np.asarray(_transforms.to_natural(u, (kind,), *args))
    np.testing.assert_allclose(back, p, rtol=1e-12)


def test_robust_losses_match_l2_for_small_residuals_and_grow_slower():
    r = np.array([1e-4, 0.05, 1.0, 10.0])
    l2, huber, cauchy = (_loss.rho(np, r, kind, 0.1) for kind in _loss.LOSSES)
    # One definition serves the host (NumPy) and the traced loss (jax.numpy).
    for kind in _loss.LOSSES:
        traced = np.asarray(_loss.rho(jnp, jnp.asarray(r), kind, 0.1))
        np.testing.assert_allclose(traced, _loss.rho(np, r, kind, 0.1), rtol=1e-14)
    np.testing.assert_allclose(huber[:2], l2[:2])
    np.testing.assert_allclose(cauchy[0], l2[0], rtol=1e-6)
    np.testing.assert_allclose(huber[2:], 2 * 0.1 * r[2:] - 0.01)
    assert np.all(cauchy[2:] < huber[2:]) and np.all(huber[2:] < l2[2:])


# --------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------


def _toml_config(cfg) -> str:
    c, d, p = cfg["control"], cfg["damping"], cfg["plan"]
    lines = ["[control]", f"kp = {c['kp']}", f"kd = {c['kd']}", "[damping]"]
    lines += [f"{k} = {v}" for k, v in d.items()] + ["[plan]"]
    lines += [f"{k} = {v}" for k, v in p.items()]
    return "\n".join(lines) + "\n"


def _write_csv(path, data, columns=None):
    columns = columns or list(data)
    table = np.stack([np.asarray(data[c], dtype=float) for c in columns], axis=1)
    np.savetxt(path, table, delimiter=",", header=",".join(columns), comments="")


def _study(tmp_path, fit="", ref="", data="data.csv", params=None):
    params = params or FITTED
    keys = ", ".join(f'"{k}"' for k in params)
    text = f"[fit]\nparameters = [{keys}]\n"
    text += "" if "optimizer" in fit else 'optimizer = "lbfgs"\n'
    text += "" if "steps" in fit else "steps = 3\n"
    text += "" if "profile" in fit else 'profile = "none"\n'
    text += fit + "\n"
    text += f'[[reference]]\nconfig = "run.toml"\ndata = "{data}"\n{ref}\n'
    path = tmp_path / "study.toml"
    path.write_text(text)
    return path


@pytest.fixture
def study_dir(tmp_path, reference):
    (tmp_path / "run.toml").write_text(_toml_config(START_CONFIG))
    _write_csv(tmp_path / "data.csv", reference)
    return tmp_path


def test_load_study(study_dir):
    path = _study(study_dir, fit='[fit.bounds]\n"damping.cx" = [1.0, "inf"]')
    study = mj.load_study(path)
    assert isinstance(study, mj.Study) and study.path == path
    bounds = {"damping.cx": [1.0, math.inf]}
    # The [fit] keys build the option objects; the others pass as they are.
    assert study.options == {"parameters": FITTED, "solver": mj.LBFGS(steps=3),
                             "profile": None, "bounds": bounds}  # fmt: skip
    assert study.posterior == mj.NUTS()
    # As before the objects: one start unless the study asks for more.
    assert "multistart" not in mj.load_study(_study(study_dir, fit="seed = 3")).options
    ms = mj.load_study(_study(study_dir, fit='optimizer = "lm"\nstarts = 4')).options
    assert ms["multistart"] == mj.MultiStart(starts=4) and ms["solver"] == mj.LevenbergMarquardt(
        steps=3
    )
    (ref,) = study.references
    assert ref.config == study_dir / "run.toml" and ref.data == study_dir / "data.csv"
    with pytest.raises(mj.ConfigError, match=r"study.toml: unknown key fit.stepz \(did you"):
        mj.load_study(_study(study_dir, fit="stepz = 3"))


def test_cli_writes_fit_json(study_dir, recovery, capsys):
    study = _study(study_dir)
    out = study_dir / "out"
    assert mj.cli.main(["calibrate", str(study), "--out", str(out)]) == 0
    # Every phase has its line with its time, and the last line accounts for the total.
    captured = capsys.readouterr()
    err = captured.err
    for phase in ("compiling", "optimising", "statistics", "plots", "report and fit.json"):
        assert f"... {phase}" in err, (phase, err)
    assert err.count("done in") >= 5 and "s in all:" in err.splitlines()[-1], err
    doc = json.loads((out / "fit.json").read_text())
    for key in (
        "parameters",
        "std_error",
        "correlation",
        "loss_initial",
        "loss_final",
        "converged",
        "steps",
        "warnings",
        "rms_before",
        "rms_after",
        "loss_history",
    ):
        assert key in doc, key
    assert set(doc["parameters"]) == set(FITTED) == set(doc["std_error"])
    assert isinstance(doc["warnings"], list) and len(doc["loss_history"]) == doc["steps"] + 1
    assert doc["loss_final"] <= doc["loss_initial"]
    assert (out / "loss_history.png").is_file() and (out / "fit_data.png").is_file()
    assert doc["analysis_errors"] == {}
    assert "wrote" in captured.out


def test_cli_plot_that_raises_keeps_the_fit(study_dir, recovery, capsys, monkeypatch):
    # A plot that cannot be drawn: fit.json (with the fit), fit.html and the figures
    # drawn before it are written; the plots are marked failed; exit status 4.
    def broken(*args, **kwargs):
        raise RuntimeError("no renderer")

    monkeypatch.setattr(cal._result, "_plot_profiles", broken)
    study = _study(study_dir, fit='profile = ["damping.ctheta"]')
    out = study_dir / "out"
    code = mj.cli.main(["calibrate", str(study), "--out", str(out), "--quiet"])
    captured = capsys.readouterr()
    assert code == mole_jax.cli.calibrate.PARTIAL == 4, captured.err
    doc = json.loads((out / "fit.json").read_text())
    assert set(doc["parameters"]) == set(FITTED) and doc["loss_final"] <= doc["loss_initial"]
    assert doc["std_error"]["damping.ctheta"] is not None
    (pr,) = doc["profiles"]  # the profile itself was computed; only its figure failed
    assert pr["parameter"] == "damping.ctheta"
    assert list(doc["analysis_errors"]) == ["plots"]
    assert "RuntimeError: no renderer" in doc["analysis_errors"]["plots"]
    assert "warning: plots failed: RuntimeError: no renderer" in captured.err
    assert (out / "fit_data.png").is_file() and not (out / "profiles.png").exists()
    page = (out / "fit.html").read_text()
    assert "Analyses that failed" in page and "no renderer" in page


def test_nan_jacobian_at_the_fit_keeps_the_fit(reference, recovery, monkeypatch):
    # A NaN row in the Jacobian at the fitted values (the run reports ok): the statistics
    # cannot be computed, and need not be: the fit is returned with the statistics, and
    # the profiles that need them, marked failed; nothing reaches LAPACK, nothing raises.
    evaluate = _problem.CalibrationProblem.evaluate

    def nan_row(self, u):
        ev = evaluate(self, u)
        jac, jac_log = ev.jac.copy(), ev.jac_log.copy()
        jac[:, 7, 1] = jac_log[:, 7, 1] = np.nan
        return ev._replace(jac=jac, jac_log=jac_log)

    monkeypatch.setattr(_problem.CalibrationProblem, "evaluate", nan_row)
    r = mj.calibrate([mj.Reference(START_CONFIG, reference)], FITTED,
                     solver=mj.LBFGS(steps=3), progress=False)  # fmt: skip
    assert r.steps == 3 and r.loss_final < r.loss_initial
    assert set(r.parameters) == set(FITTED) and all(np.isfinite(r.values))
    assert set(r.analysis_errors) == {"statistics", "profiles"}
    assert "NonFiniteError" in r.analysis_errors["statistics"]
    assert "ref0.y" in r.analysis_errors["statistics"]  # row 7: the second sample's y
    assert all(e is None for e in r.errors) and r.profiles == []
    assert any("statistics failed" in w for w in r.warnings)
    doc = r.to_json()
    json.dumps(doc, allow_nan=False)  # JSON-ready: the NaN decrement is null
    assert doc["gauss_newton_decrement"] is None and doc["analysis_errors"] == r.analysis_errors


def test_failed_profile_is_marked_and_the_others_kept(reference, recovery, monkeypatch):
    # One profile raising (the LinAlgError of issue 21, here injected where the profile
    # sets up its grid: the SVD of the Gauss-Newton model's pseudo-inverse) costs that
    # profile only: the fit, the statistics and the other profile are returned, and the
    # failure is named with its reason.
    start = cal._profile.conditional_start

    def failing(problem, h, q_fit, j, value):
        if problem.names[j] == "control.kp[0]":
            raise np.linalg.LinAlgError("SVD did not converge")
        return start(problem, h, q_fit, j, value)

    monkeypatch.setattr(cal._profile, "conditional_start", failing)
    profiled = ["control.kp[0]", "damping.ctheta"]
    r = mj.calibrate([mj.Reference(START_CONFIG, reference)], FITTED,
                     solver=mj.LBFGS(steps=3), progress=False,
                     profile=mj.ProfileLikelihood(profiled))  # fmt: skip
    assert [p["parameter"] for p in r.profiles] == ["damping.ctheta"]
    assert list(r.analysis_errors) == ["profile of control.kp[0]"]
    assert r.analysis_errors["profile of control.kp[0]"].startswith("LinAlgError: SVD did not")
    assert r.std_error["control.kp[0]"] is not None and r.loss_final < r.loss_initial
    assert any("profile of control.kp[0] failed" in w for w in r.warnings)


def _bad_cases(d, reference):
    bad = dict(reference)
    _write_csv(d / "no_channels.csv", reference, ["t"])
    t = np.array(reference["t"])
    t[5] = t[4]
    _write_csv(d / "not_increasing.csv", {**reference, "t": t})
    x = np.array(reference["x"])
    x[7] = np.nan
    _write_csv(d / "nan.csv", {**bad, "x": x})
    (d / "garbage.csv").write_bytes(b"\xff\xfe\x00\x01garbage")
    return {
        "missing data file": dict(data="absent.csv"),
        "unreadable data file": dict(data="garbage.csv"),
        "no usable column": dict(data="no_channels.csv"),
        "time not increasing": dict(data="not_increasing.csv"),
        "NaN values refused": dict(data="nan.csv", ref='missing = "error"'),
        "bad missing option": dict(ref='missing = "skip"'),
        "bias of an unknown channel": dict(ref='bias = ["Q"]'),
        "offset with bad bounds": dict(ref="offset = [0.5, 1.0]"),
        "robust with adam": dict(fit='optimizer = "adam"\nrobust = true'),
        "starts not an integer": dict(fit="starts = 2.5"),
        "profile of an unknown key": dict(fit='profile = ["damping.cz"]'),
        "unknown key": dict(params=["damping.cz"]),
        "non-fittable key": dict(params=["plan.radius"]),
        "index out of range": dict(params=["control.kp[3]"]),
        "wrong type": dict(fit='learning_rate = "fast"'),
        "unknown fit option": dict(fit="stepz = 3"),
        "bad loss": dict(fit='loss = "l1"'),
        "bad optimizer": dict(fit='optimizer = "sgd"'),
        "steps not an integer": dict(fit="steps = 2.5"),
        "profile_range not a factor": dict(fit="profile_range = 0.5"),
        "profile_range not a number": dict(fit='profile_range = "wide"'),
        "bad bounds": dict(fit='[fit.bounds]\n"damping.cx" = [50.0, 100.0]'),
    }


def test_cli_bad_input_exit_2_writes_nothing(study_dir, reference, capsys):
    for label, case in _bad_cases(study_dir, reference).items():
        study = _study(study_dir, **case)
        out = study_dir / f"out_{label.replace(' ', '_')}"
        code = mj.cli.main(["calibrate", str(study), "--out", str(out), "--quiet"])
        err = capsys.readouterr().err.strip()
        assert code == 2, (label, err)
        assert not out.exists(), label
        assert len(err.splitlines()) == 1 and "error" in err, (label, err)


# --------------------------------------------------------------------------------------
# The option objects
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: mj.LevenbergMarquardt(steps=-1), r"LevenbergMarquardt\.steps must be a non-neg"),
        (lambda: mj.LBFGS(first_step=0.0), r"LBFGS\.first_step must be a positive number"),
        (
            lambda: mj.Adam(schedule="linear"),
            r"Adam\.schedule must be one of 'cosine', 'exponential', 'constant'; got 'linear'",
        ),
        (lambda: mj.Adam(patience=0), r"Adam\.patience must be a positive integer, got 0"),
        (lambda: mj.Robust(loss="l2"), r"Robust\.loss must be one of 'huber', 'cauchy'"),
        (lambda: mj.Robust(scale=-0.1), r"Robust\.scale must be a positive number"),
        (lambda: mj.MultiStart(starts=0), r"MultiStart\.starts must be a positive integer"),
        (lambda: mj.MultiStart(spread=1.0), r"MultiStart\.spread must be a finite factor > 1"),
        (
            lambda: mj.ProfileLikelihood("some"),
            r"ProfileLikelihood\.parameters must be one of 'poor', 'all'; got 'some'",
        ),
        (
            lambda: mj.ProfileLikelihood(points=2),
            r"ProfileLikelihood\.points must be an integer >= 3, got 2",
        ),
        (lambda: mj.NUTS(target_accept=1.0), r"NUTS\.target_accept must be a number in \(0, 1\)"),
        (lambda: mj.NUTS(noise={"ref0": {"Q": 1.0}}), r"NUTS\.noise\.ref0\.Q is not a channel"),
    ],
)
def test_option_objects_name_the_field_and_what_is_allowed(make, message):
    with pytest.raises(mj.ConfigError, match=message):
        make()


def test_calibrate_refuses_strings_and_options_its_solver_cannot_take(reference):
    refs = [mj.Reference(START_CONFIG, reference)]
    with pytest.raises(mj.ConfigError, match=r"solver must be mj\.LevenbergMarquardt\(\.\.\.\) "
                       r"\| mj\.Adam\(\.\.\.\) \| mj\.LBFGS\(\.\.\.\), got 'lm'"):  # fmt: skip
        mj.calibrate(refs, FITTED, solver="lm")
    with pytest.raises(mj.ConfigError, match=r"Robust\.scale None \(estimated by refits\) needs"):
        mj.calibrate(refs, FITTED, solver=mj.Adam(), robust=mj.Robust())
    with pytest.raises(mj.ConfigError, match=r"MultiStart\.starts > 1 needs solver"):
        mj.calibrate(refs, FITTED, solver=mj.LBFGS(), multistart=mj.MultiStart(starts=2))


@pytest.mark.parametrize(
    "fit, message",
    [
        ("learning_rate = -1.0", r"fit\.learning_rate must be a positive number, got -1\.0"),
        ('optimizer = "adam"\nschedule = "linear"', r"fit\.schedule must be one of 'cosine'"),
        ("start_spread = 1.0\nstarts = 2", r"fit\.start_spread must be a finite factor > 1"),
        ("profile_points = 2", r"fit\.profile_points must be an integer >= 3, got 2"),
        ('loss = "huber"\nrobust_scale = 0', r"fit\.robust_scale must be a positive number"),
        ('profile = "some"', r"fit\.profile must be one of 'poor', 'all'"),
    ],
)
def test_study_errors_name_the_file_key(study_dir, fit, message):
    with pytest.raises(mj.ConfigError, match=message):
        mj.load_study(_study(study_dir, fit=fit))


def test_study_posterior_errors_name_the_file_key(study_dir):
    path = _study(study_dir, fit="[posterior]\nchains = 0")
    with pytest.raises(mj.ConfigError, match=r"posterior\.chains must be a positive integer"):
        mj.load_study(path)
    path = _study(study_dir, fit="[posterior]\nnoise = { ref0 = { x = -1.0 } }")
    with pytest.raises(mj.ConfigError, match=r"posterior\.noise\.ref0\.x must be a positive"):
        mj.load_study(path)


def test_study_and_objects_give_the_same_fit(study_dir, lm_fit):
    # The study file's keys and the option objects they stand for: the same fit, bit for
    # bit (the same compiled program as lm_fit's).
    fit = 'optimizer = "lm"\nsteps = 4\nloss = "huber"\nrobust_scale = 0.2\nftol = 1e-7'
    study = mj.load_study(_study(study_dir, fit=fit))
    assert study.options["solver"] == mj.LevenbergMarquardt(steps=4, ftol=1e-7)
    assert study.options["robust"] == mj.Robust("huber", scale=0.2)
    from_file = mj.calibrate(study.references, progress=False, **study.options)
    refs = [mj.Reference(study_dir / "run.toml", study_dir / "data.csv")]
    direct = mj.calibrate(refs, FITTED, solver=mj.LevenbergMarquardt(steps=4, ftol=1e-7),
                          robust=mj.Robust("huber", scale=0.2), profile=None,
                          progress=False)  # fmt: skip
    np.testing.assert_array_equal(from_file.values, direct.values)
    assert from_file.loss_history == direct.loss_history and direct.steps > 0
    assert direct.settings["loss"] == "huber" and direct.settings["robust_scale"] == 0.2
    same = {k: v for k, v in direct.settings.items() if k != "scales"}
    assert {k: v for k, v in from_file.settings.items() if k != "scales"} == same


def test_new_option_values_do_not_recompile(reference, lm_fit, recovery):
    # Steps, tolerances, a robust scale or loss, the multi-start seed and spread, the
    # profile grid, L-BFGS's first step: none is structure of a compiled program.
    refs = [mj.Reference(START_CONFIG, reference)]
    before = _traces()
    for k in range(2):
        mj.calibrate(refs, FITTED, solver=mj.LevenbergMarquardt(steps=2 + k, ftol=10.0**-(6 + k),
                                                                patience=3 + k),
                     robust=mj.Robust(("huber", "cauchy")[k], scale=0.1 * (k + 1)),
                     profile=mj.ProfileLikelihood(["damping.ctheta"], points=5 + k,
                                                  range=10.0 + k),
                     progress=False)  # fmt: skip
        mj.calibrate(refs, FITTED, solver=mj.LBFGS(steps=2, first_step=0.5 + k, gtol=1e-5),
                     profile=None, progress=False)  # fmt: skip
    assert _traces() == before


def test_lbfgs_reaches_levenberg_marquardts_loss(lm_fit, recovery):
    # L-BFGS (optax, whitened by the Gauss-Newton Hessian where it stalls) converges to
    # within 0.1 % of Levenberg-Marquardt's loss, and says so after the Gauss-Newton check
    # (a stall short of the minimum leaves a decrement above 0.1 %: not converged); its
    # loss and gradient come from the Jacobian program the statistics use (the default
    # `gradient = "forward"`), so its evaluations are that program's calls.
    r = recovery
    assert r.settings["optimizer"] == "lbfgs" and r.converged, (r.stop_reason, r.warnings)
    assert r.loss_final <= lm_fit.loss_final * (1 + 1e-3), (r.loss_final, lm_fit.loss_final)
    assert r.gauss_newton_decrement < 1e-3
    assert not any("did not converge" in w or "Gauss-Newton step would" in w for w in r.warnings)


def test_lbfgs_on_the_reverse_mode_gradient_converges(reference, lm_fit, recovery):
    # `gradient="reverse"`: the loss and gradient of the reverse-mode program (compiled
    # once in this file), the Jacobian only where the whitening is computed; the same
    # minimum as Levenberg-Marquardt's.
    r = mj.calibrate([mj.Reference(START_CONFIG, reference)], FITTED,
                     solver=mj.LBFGS(steps=80, gradient="reverse"), progress=False,
                     profile=None)  # fmt: skip
    assert r.converged, (r.stop_reason, r.warnings)
    assert r.loss_final <= lm_fit.loss_final * (1 + 1e-3), (r.loss_final, lm_fit.loss_final)
