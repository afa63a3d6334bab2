"""Calibration (issue 4): recovery of known parameters from noisy synthetic references,
identifiability warnings, the fit's gradient against finite differences, the CLI.

Every fit here shares one compiled structure (one PD-tracking reference of 60 times,
four free parameters), so the loss-and-gradient and the Jacobian compile once.
"""

import json
import math

import equinox as eqx
import numpy as np
import pytest

import mole_jax as mj
import mole_jax.cli
from mole_jax import _calibrate as cal
from mole_jax._calibrate import _problem, _transforms
from mole_jax._progress import AbstractProgressMeter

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
    """How often the compiled loss-and-gradient and Jacobian have been traced."""
    return {
        "loss_and_grad": eqx.debug.get_num_traces(_problem.loss_and_grad),
        "jacobian": eqx.debug.get_num_traces(_problem.jacobian),
    }


@pytest.fixture(scope="module")
def traces_before():
    return _traces()


@pytest.fixture(scope="module")
def recovery(reference, traces_before):
    return mj.calibrate(
        [mj.Reference(START_CONFIG, reference)], FITTED, optimizer="lbfgs", steps=80,
        progress=False,
    )  # fmt: skip


def test_recovers_identifiable_parameters(recovery):
    r = recovery
    assert r.converged, r.stop_reason
    assert r.loss_final < 1e-3 * r.loss_initial
    # Stated tolerances (relative): the data pin K_P1 and C_theta to < 0.1 %, C_x to
    # ~2 % and K_D1 to ~10 % (1 sigma); allow about three standard errors.
    tolerance = {"control.kp[0]": 0.01, "control.kd[0]": 0.4, "damping.cx": 0.1,
                 "damping.ctheta": 0.01}  # fmt: skip
    for key, truth in TRUTH.items():
        fit, err = r.parameters[key], r.std_error[key]
        assert abs(fit - truth) < tolerance[key] * truth, (key, fit, truth)
        # The reported standard errors cover the truth.
        assert err is not None and err > 0
        assert abs(fit - truth) < 3 * err, (key, fit, err, truth)
    assert not any("cannot determine" in w for w in r.warnings), r.warnings
    # RMS residual after the fit is at the noise level, and far below the start.
    for c in cal.CHANNELS:
        assert r.rms_after["ref0"][c] <= r.rms_before["ref0"][c] * 1.0001
    assert r.rms_after["ref0"]["P"] < 3 * NOISE * np.std(r.references[0]["data"]["P"])
    corr = np.asarray(r.correlation)
    assert corr.shape == (4, 4) and np.allclose(corr, corr.T) and np.allclose(np.diag(corr), 1)


def test_non_identifiable_combination_is_flagged(reference, recovery):
    # Friction and density enter only through k_f = mu rho g pi R L_B: their ratio is
    # undetermined. (Same structure as the recovery fit: no new compilation.)
    r = mj.calibrate(
        [mj.Reference(TRUTH_CONFIG, reference)],
        ["soil.friction", "soil.density", "damping.cx", "damping.ctheta"],
        optimizer="lbfgs", steps=3, progress=False,
    )  # fmt: skip
    flagged = [w for w in r.warnings if "cannot determine the combination" in w]
    assert flagged, r.warnings
    assert any("soil.friction" in w and "soil.density" in w for w in flagged), flagged
    assert r.std_error["soil.friction"] is None and r.std_error["soil.density"] is None
    # The well-determined ones keep finite errors.
    assert r.std_error["damping.ctheta"] is not None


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
        [mj.Reference(START_CONFIG, reference)], FITTED, optimizer="adam", steps=15,
        learning_rate=0.1, progress=False,
    )  # fmt: skip
    assert r.steps == 15 and len(r.loss_history) == 16
    assert r.loss_history[-1] < 0.2 * r.loss_history[0]
    assert r.settings["optimizer"] == "adam" and r.settings["schedule"] == "cosine"
    assert not r.converged  # 15 steps are not enough, and the report says so
    assert any("did not converge" in w for w in r.warnings)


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


def test_progress_meter_and_callback(reference, recovery):
    refs = [mj.Reference(START_CONFIG, reference)]
    meter = _RecordingMeter()
    mj.calibrate(refs, FITTED, steps=3, progress=meter)
    kinds = [e[0] for e in meter.events]
    # Three tasks: compiling, optimising (with a total), the statistics.
    assert kinds.count("init") == kinds.count("close") == 3
    assert ("init", "optimising", 3) in meter.events
    steps = [e for e in meter.events if e[0] == "step"]
    assert [e[1] for e in steps] == [1, 2, 3] and all(e[2].startswith("loss ") for e in steps)
    calls = []
    r = mj.calibrate(refs, FITTED, steps=3, progress=lambda *a: calls.append(a))
    assert [c[0] for c in calls] == [1, 2, 3] and [c[1] for c in calls] == r.loss_history[1:]


def test_compiles_once(recovery, traces_before):
    # All fits of this file (same structure, new values) used one trace of the loss.
    traces = _traces()
    assert traces["loss_and_grad"] - traces_before["loss_and_grad"] == 1
    assert traces["jacobian"] - traces_before["jacobian"] == 1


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
    l2 = np.asarray(_problem.rho(r, "l2", 0.1))
    huber = np.asarray(_problem.rho(r, "huber", 0.1))
    cauchy = np.asarray(_problem.rho(r, "cauchy", 0.1))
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
    assert study.options == {"parameters": FITTED, "optimizer": "lbfgs", "steps": 3,
                             "bounds": {"damping.cx": [1.0, math.inf]}}  # fmt: skip
    (ref,) = study.references
    assert ref.config == study_dir / "run.toml" and ref.data == study_dir / "data.csv"
    with pytest.raises(mj.ConfigError, match=r"study.toml: unknown key fit.stepz \(did you"):
        mj.load_study(_study(study_dir, fit="stepz = 3"))


def test_cli_writes_fit_json(study_dir, recovery, capsys):
    study = _study(study_dir)
    out = study_dir / "out"
    assert mj.cli.main(["calibrate", str(study), "--out", str(out), "--quiet"]) == 0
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
    assert "wrote" in capsys.readouterr().out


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
        "NaN values": dict(data="nan.csv"),
        "unknown key": dict(params=["damping.cz"]),
        "non-fittable key": dict(params=["plan.radius"]),
        "index out of range": dict(params=["control.kp[3]"]),
        "wrong type": dict(fit='learning_rate = "fast"'),
        "unknown fit option": dict(fit="stepz = 3"),
        "bad loss": dict(fit='loss = "l1"'),
        "bad optimizer": dict(fit='optimizer = "sgd"'),
        "steps not an integer": dict(fit="steps = 2.5"),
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
