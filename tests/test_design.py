"""`mole_jax.design` and ``mole-jax design``: a known constrained optimum found
independently, the envelope theorem checked by re-optimising, exact metrics equal to a
run's summary, scenarios as one batch equal to one at a time, no recompiles, bad input.

The test problem has a known answer: on a short dogleg, with a damping large enough that
the axial lag (hence the tracking error) grows with the speed, the fastest plan (least
``duration``) whose maximum tracking error stays under a bound is the speed at which the
error equals the bound. A bisection on the speed through the ordinary path (`load_run`,
`simulate`, ``summary.json``'s metrics) finds it.
"""

import copy
import json

import numpy as np
import pytest

import mole_jax as mj
from mole_jax._config import load_run
from mole_jax._design import DesignError, design, study_from_dict
from mole_jax._design._metrics import smooth_max
from mole_jax._design._problem import DesignProblem
from mole_jax._run import run
from mole_jax.cli import main

#: Tests using these fixtures (compiled fits and designs) are left out of the quick
#: tier (tests/conftest.py).
SLOW_FIXTURES = ("result",)

BOUND = 0.05  # m
NUM_SAVE = 101
BASE = {
    "plan": {"kickoff_depth": 0.5, "total_depth": 1.0, "radius": 30.0, "angle_deg": 5.0,
             "speed": 0.002},
    "soil": {"k1": 1.0, "k2": 0.5, "friction": 0.0},
    "damping": {"cx": 1e4},
    "solver": {"rtol": 1e-7, "atol": 1e-10},
}  # fmt: skip


def _study(bound=BOUND, **design_extra):
    raw = copy.deepcopy(BASE)
    raw["design"] = {
        "minimize": "duration",
        "variables": {"plan.speed": [0.001, 0.02]},
        "constraint": [{"metric": "max_error", "max": bound}],
        "num_save": NUM_SAVE,
        **design_extra,
    }
    return raw


def _run_metrics(raw_base: dict, speed: float) -> dict:
    """``summary.json``'s metrics of the base at ``speed``, saved at NUM_SAVE times."""
    cfg = copy.deepcopy(raw_base)
    cfg["plan"]["speed"] = speed
    duration = load_run(cfg).duration
    cfg["solver"]["save_interval"] = duration / (NUM_SAVE - 1)
    config = load_run(cfg)
    assert config.ts.shape == (NUM_SAVE,)
    return run(config).summary["metrics"]


@pytest.fixture(scope="module")
def result():
    return design(study_from_dict(_study()))


def test_known_optimum_matches_a_bisection(result):
    lo, hi = 0.001, 0.02
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if _run_metrics(BASE, mid)["max_error"] <= BOUND:
            lo = mid
        else:
            hi = mid
    speed = result.values()["plan.speed"]
    assert result.converged, result.status
    assert speed == pytest.approx(lo, rel=1e-3)
    (c,) = result.constraints
    assert c["active"] and c["satisfied"]
    assert c["values"][0] == pytest.approx(BOUND, rel=1e-3)
    assert result.kkt_residual < 1e-6


def test_exact_metrics_equal_the_run_summary(result):
    speed = result.values()["plan.speed"]
    expected = _run_metrics(BASE, speed)
    for name, values in result.metrics.items():
        if name == "duration":
            continue
        assert values[0] == pytest.approx(expected[name], rel=1e-6, abs=1e-9), name


def test_price_is_the_derivative_of_the_optimum(result):
    """Envelope theorem: relaxing the bound by 1 % changes the optimum by price x 0.01 b."""
    db = 0.01 * BOUND
    relaxed = design(study_from_dict(_study(bound=BOUND + db)))
    price = result.constraints[0]["price"]
    assert price < 0  # a looser tracking bound allows a faster (shorter) run
    assert (relaxed.objective - result.objective) / db == pytest.approx(price, rel=0.02)


def test_sensitivity_is_the_derivative_of_the_optimum(result):
    """d duration*/d log cx at the optimum against re-optimising with cx 1 % larger."""
    (entry,) = [s for s in result.sensitivities if s["key"] == "damping.cx"]
    raw = _study()
    raw["damping"]["cx"] *= 1.01
    moved = design(study_from_dict(raw))
    fd = (moved.objective - result.objective) / np.log(1.01)
    assert entry["d_objective_d_log_key"] == pytest.approx(fd, rel=0.03)
    assert entry["d_objective_d_key"] == pytest.approx(entry["d_objective_d_log_key"] / 1e4)


def test_new_bounds_and_temperatures_do_not_recompile(result):
    before = result.problem.compilations
    r = design(study_from_dict(_study(bound=0.04, temperature=[1e-2])))
    assert r.problem.compilations == before
    assert r.converged


def test_starts_in_lockstep_equal_each_start_alone(result):
    """Multi-start lanes share one batched program (compiled once for any bounds and
    seed), and each lane's optimisation is the one its start gives alone."""
    from mole_jax._design._optimise import Scaled, run_start

    r = design(study_from_dict(_study(starts=2, seed=3, lockstep=True)))
    compiled = r.problem.compilations
    again = design(study_from_dict(_study(bound=0.045, starts=2, seed=4, lockstep=True)))
    assert again.problem.compilations == compiled
    problem = r.problem
    ev0 = problem.evaluate(r.starts[0].start, np.ones(2))
    for lane in r.starts:
        alone = run_start(Scaled(problem, ev0), lane.start)
        assert lane.feasible and alone.feasible
        np.testing.assert_allclose(lane.u, alone.u, rtol=1e-7, atol=1e-9)
        assert lane.iterations == alone.iterations


@pytest.mark.slow
def test_scenarios_run_as_one_batch_equal_to_one_at_a_time(result):
    raw = _study()
    raw["design"]["scenarios"] = {"damping.cx": [1e4, 2e4]}
    batch = DesignProblem(study_from_dict(raw))
    u = np.array([0.5])
    temps = [1.0, 1e-3]
    ev = batch.evaluate(u, temps)
    for s, cx in enumerate([1e4, 2e4]):
        one = copy.deepcopy(_study())
        one["damping"]["cx"] = cx
        single = DesignProblem(study_from_dict(one)).evaluate(u, temps)
        np.testing.assert_allclose(ev.exact[:, s], single.exact[:, 0], rtol=1e-10)
        np.testing.assert_allclose(ev.d_smooth[:, :, s], single.d_smooth[:, :, 0], rtol=1e-8)


def test_derivatives_equal_finite_differences(result):
    problem = result.problem
    u, h = np.array([0.4]), 1e-6
    temps = [1.0, 1e-3]
    ev = problem.evaluate(u, temps)
    up, down = problem.evaluate(u + h, temps), problem.evaluate(u - h, temps)
    fd = (up.smooth - down.smooth) / (2 * h)
    np.testing.assert_allclose(ev.d_smooth[0], fd, rtol=1e-4)


def test_smooth_max_is_an_upper_bound_within_tau_log_n():
    rng = np.random.default_rng(0)
    a = rng.normal(size=200)
    for tau in (1e-1, 1e-2, 1e-4):
        s = float(smooth_max(a, tau))
        assert a.max() <= s <= a.max() + tau * np.log(a.size)
    mask = np.arange(200) < 100
    assert float(smooth_max(a, 1e-6, mask)) == pytest.approx(a[:100].max(), abs=1e-5)


def test_pareto_arguments_are_refused_in_each_layers_terms(tmp_path, capsys):
    """`pareto` names its own arguments; ``mole-jax design`` names its options."""
    from mole_jax._design._pareto import ParetoArgumentError, pareto

    study = study_from_dict(_study())
    with pytest.raises(ParetoArgumentError, match=r"^pareto: metric = 'nope': unknown metric"):
        pareto(study, "nope", 4)
    with pytest.raises(ParetoArgumentError, match=r"^pareto: points = 1: must be at least 2$"):
        pareto(study, "max_error", 1)
    path = tmp_path / "study.toml"
    path.write_text(_toml(_study()))
    assert main(["design", str(path), "--pareto", "duration", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith("--pareto duration: that is the objective; give a second metric"), err


@pytest.mark.slow
def test_pareto_front_trades_the_objective_against_the_metric(tmp_path):
    from mole_jax._design._pareto import pareto, write_pareto

    raw = _study(bound=0.08)
    front = pareto(study_from_dict(raw), "max_error", 4)
    ok = front.feasible
    assert ok.all()
    # Tighter error bounds cost a longer run: the objective rises as the error falls.
    order = np.argsort(front.second)
    assert np.all(np.diff(front.objective[order]) < 0)
    assert np.all(front.second[1:] <= front.eps[1:] * (1 + 1e-6))
    assert write_pareto(front, tmp_path) == {}
    assert (tmp_path / "pareto.csv").read_text().count("\n") == 5


@pytest.mark.slow
def test_pareto_refuses_a_front_with_an_infeasible_end():
    """No plan speed tracks within 1e-9 m: the study's optimum, the front's end, is
    infeasible, and the front says so instead of spanning a grid of infeasible points."""
    from mole_jax._design._pareto import pareto

    with pytest.raises(DesignError, match=r"the front's end, the study's optimum, is infeasible"):
        pareto(study_from_dict(_study(bound=1e-9)), "max_error", 4)


@pytest.mark.slow
def test_cli_writes_the_design_and_survives_a_failing_figure(tmp_path, monkeypatch):
    import mole_jax._design._files as files

    study = tmp_path / "study.toml"
    study.write_text(_toml(_study()))
    out = tmp_path / "out"
    assert main(["design", str(study), "--out", str(out), "--quiet"]) == 0
    doc = json.loads((out / "design.json").read_text())
    assert doc["converged"] and doc["variables"][0]["name"] == "plan.speed"
    for name in ("design.html", "design.png", "convergence.png", "history.csv"):
        assert (out / name).stat().st_size > 0
    assert "design.png" in (out / "design.html").read_text()

    def broken(result, path):
        raise RuntimeError("no display")

    monkeypatch.setattr(files, "plot_design", broken)
    out2 = tmp_path / "out2"
    assert main(["design", str(study), "--out", str(out2), "--quiet"]) == 0
    doc = json.loads((out2 / "design.json").read_text())
    assert doc["converged"]
    assert "no display" in doc["output_errors"]["design.png"]
    assert not (out2 / "design.png").exists()


def _toml(raw: dict) -> str:
    lines = []
    design_t = raw["design"]
    for table, entries in raw.items():
        if table == "design":
            continue
        lines.append(f"[{table}]")
        lines += [f"{k} = {v!r}" for k, v in entries.items()]
    lines.append("[design]")
    for k, v in design_t.items():
        if k not in ("variables", "constraint", "scenarios"):
            lines.append(f"{k} = {json.dumps(v)}")
    lines.append("[design.variables]")
    lines += [f'"{k}" = {v!r}' for k, v in design_t["variables"].items()]
    for c in design_t["constraint"]:
        lines.append("[[design.constraint]]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in c.items()]
    return "\n".join(lines) + "\n"


BAD = [
    ({"minimize": "wrk"}, "unknown metric 'wrk' (did you mean 'work'?)"),
    ({"minimize": "work", "maximize": "work"}, "exactly one of minimize"),
    ({"variables": {"plan.speed": [0.02, 0.001]}}, "bounds the wrong way round"),
    ({"variables": {"plan.sped": [0.001, 0.02]}}, "unknown key (did you mean 'plan.speed'?)"),
    ({"variables": {"soil.model": [0, 1]}}, "not designable (it changes the model's structure"),
    ({"variables": {"plan.dls": [1.0, 2.0]}}, "a derived key: design plan.radius instead"),
    ({"variables": {"solver.rtol": [1e-8, 1e-6]}}, "it is a numerical setting"),
    ({"variables": {"drive.thrust": [1.0, 2.0]}}, "no such key (a tracking run)"),
    ({"variables": {"robot.mass": [-1.0, 2.0]}}, "outside the key's allowed values"),
    ({"variables": {"control.kp[3]": [1.0, 2.0]}}, "has 3 components"),
    ({"constraint": [{"metric": "max_error"}]}, "give max and/or min"),
    ({"constraint": [{"metric": "max_error", "max": 0.1, "maxx": 1}]}, "unknown entries"),
    ({"scenarios": {"plan.speed": [0.001]}}, "a design variable cannot also be a scenario"),
    ({"scenarios": {"soil.k1": [1.0, -1.0]}}, "soil.k1 must be >= 0"),
    ({"aggregate": "median"}, "design.aggregate must be 'mean' or 'max'"),
    ({"starts": 0}, "design.starts must be an integer >= 1"),
    ({"temperature": [1e-2, -1.0]}, "temperatures must be > 0"),
    ({"tolerence": 1e-6}, "design.tolerence: unknown key (did you mean 'tolerance'?)"),
]


@pytest.mark.parametrize("change, message", BAD, ids=[m for _, m in BAD])
def test_bad_studies_get_one_line_errors_naming_the_key(change, message):
    raw = _study()
    raw["design"].update(change)
    if change.get("maximize"):
        pass
    with pytest.raises(DesignError) as e:
        study_from_dict(raw)
    assert message in str(e.value)
    assert "\n" not in str(e.value)


def test_a_start_outside_the_bounds_is_repaired_with_a_warning():
    raw = _study()
    raw["plan"]["speed"] = 0.5
    study = study_from_dict(raw)
    assert study.variables[0].start == 0.02
    assert "outside [0.001, 0.02]" in study.warnings[0]


def test_open_loop_runs_refuse_tracking_metrics():
    raw = {
        "drive": {"thrust": 5.0},
        "design": {"minimize": "rms_error", "variables": {"drive.thrust": [1.0, 10.0]}},
    }
    with pytest.raises(DesignError, match="needs a plan"):
        study_from_dict(raw)


def test_design_is_public():
    assert mj.design is design and mj.load_design is not None


def test_the_docs_and_help_list_every_option_with_its_default():
    import pathlib
    import tomllib

    from mole_jax._design._study import OPTIONS
    from mole_jax.cli.design import _HELP

    docs = (pathlib.Path(__file__).parents[1] / "docs" / "design.md").read_text()
    for key, (default, _) in OPTIONS.items():
        row = next((line for line in docs.splitlines() if line.startswith(f"| `{key}` |")), None)
        assert row is not None, key
        if default is not None:
            cell = row.split("|")[2].strip().strip("`")
            assert tomllib.loads(f"v = {cell}")["v"] == default, key
        assert key in _HELP, key


def test_a_variable_at_its_bound_has_the_bound_s_price(result):
    """Below the tracking limit the fastest plan is the speed's upper bound; the bound's
    price is d duration*/d bound, checked by re-optimising with the bound moved."""

    def at(hi):
        raw = _study()
        raw["design"]["variables"] = {"plan.speed": [0.001, hi]}
        return design(study_from_dict(raw))

    r, moved = at(0.004), at(0.00404)
    (v,) = r.to_dict()["variables"]
    assert r.converged and v["at_bound"] == "upper" and v["optimum"] == pytest.approx(0.004)
    assert not r.constraints[0]["active"]
    assert v["bound_price"] == pytest.approx((moved.objective - r.objective) / 4e-5, rel=0.02)


def test_a_study_file_s_error_names_the_file_once(tmp_path):
    raw = _study()
    raw["plan"]["sped"] = raw["plan"].pop("speed")
    path = tmp_path / "lunar.toml"
    path.write_text(_toml(raw))
    with pytest.raises(DesignError) as e:
        mj.load_design(path)
    assert str(e.value).startswith(f"{path}: unknown key plan.sped (did you mean plan.speed?)")
