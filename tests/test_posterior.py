"""Posterior sampling (issue 11, section 5b): NUTS posterior standard deviations against
the Gauss-Newton ones, the prior (with the transform's Jacobian) recovered without data,
``posterior.nc`` through ArviZ, option errors.

One cheap, well-determined study: an open-loop push of 2 s (20 noisy positions and
inclinations, Tsit5; ``C_theta = 10`` keeps the rotation non-stiff, ~50 steps a run)
fitting the damping ``C_x`` (uniform prior on [0, 50] kg/s) and ``C_theta`` (log-uniform
on [1, 100] kg m^2/s). The sampler compiles once for the data
runs and once for the prior-only runs.
"""

import json
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _runs import open_loop_run_toml

import mole_jax as mj
import mole_jax.cli
from mole_jax._calibrate import _posterior, _statistics, _transforms

#: Compiles or runs long: left out of the quick tier (tests/conftest.py).
pytestmark = pytest.mark.slow

pytest.importorskip("blackjax")
az = pytest.importorskip("arviz")

TRUTH = {
    "gravity": "moon",
    "soil": {"model": "constant", "k1": 10.0, "k2": 5.0},
    "damping": {"cx": 10.0, "cy": 10.0, "ctheta": 10.0},
    "drive": {"thrust": 20.0, "lateral": 0.05, "torque": 0.02, "duration": 2.0},
    "solver": {"method": "tsit5"},
}
PARAMS = ["damping.cx", "damping.ctheta"]
BOUNDS = {"damping.cx": [0.0, 50.0], "damping.ctheta": [1.0, 100.0]}
NOISE = 0.005  # fraction of each channel's standard deviation
CHAINS, WARMUP, DRAWS = 4, 75, 100


@pytest.fixture(scope="module")
def problem():
    run = mj.load_run(TRUTH)
    ts = np.linspace(0.0, run.duration, 21)[1:]
    out = mj.outputs(run.model, mj.simulate(run.model, ts, run.solver))
    rng = np.random.default_rng(2026)
    data = {"t": ts}
    for c in ("x", "y", "theta"):
        clean = np.asarray(out[c])
        data[c] = clean + NOISE * np.std(clean) * rng.standard_normal(ts.size)
    return mj.build_problem([mj.Reference(TRUTH, data, name="push")], PARAMS, bounds=BOUNDS)


@pytest.fixture(scope="module")
def optimum(problem):
    """The least-squares optimum by Gauss-Newton steps in log p (the model is nearly
    linear at this noise level: 4 steps converge), and its Gauss-Newton errors."""
    p = np.array([10.0, 10.0])
    for _ in range(4):
        jac, res, _, ok = problem.jacobian(p)
        assert ok
        p = p * np.exp(-np.linalg.lstsq(jac, res, rcond=None)[0])
    jac, res, _, _ = problem.jacobian(p)
    stats = _statistics.statistics(jac, res, problem.refs, problem.counts, "l2", 0.1, p,
                                   problem.names)  # fmt: skip
    return p, np.array(stats.errors), stats.correlation


@pytest.fixture(scope="module")
def posterior(problem, optimum):
    sampler = mj.NUTS(chains=CHAINS, warmup=WARMUP, draws=DRAWS, seed=1)
    return mj.sample_posterior(problem, optimum[0], sampler, progress=False)


def test_posterior_sd_matches_gauss_newton(posterior, optimum):
    p_opt, errors, corr = optimum
    post = posterior
    assert post.samples.shape == (CHAINS, DRAWS, 2)
    # Converged chains and enough independent draws: with bulk ESS >= 200 the Monte Carlo
    # relative error of an sd estimate is about 1/sqrt(2 ESS) <= 5 %, so the 25 % bound
    # below is 5 of those errors (a failure is a real disagreement, not bad luck).
    for name in post.names:
        assert post.rhat[name] < 1.05, post.rhat
        assert post.ess_bulk[name] >= 200, post.ess_bulk
    assert post.divergences == 0
    ratio = post.sd / errors
    np.testing.assert_allclose(ratio, 1.0, atol=0.25, err_msg=f"posterior/GN sd {ratio}")
    # The posterior mean sits at the optimum within a few Monte Carlo errors, and the
    # correlation agrees with the Gauss-Newton one.
    mc_error = post.sd / np.sqrt(np.array([post.ess_bulk[n] for n in post.names]))
    assert np.all(np.abs(post.mean - p_opt) < 5 * mc_error), (post.mean, p_opt, mc_error)
    r = np.corrcoef(post.samples.reshape(-1, 2).T)[0, 1]
    assert abs(r - corr[0, 1]) < 0.15, (r, corr[0, 1])
    # The noise was estimated (0.5 % of each channel's spread) and is reported.
    noise = post.noise["push"]
    assert set(noise) == {"x", "y", "theta"} and all(v["estimated"] for v in noise.values())
    s = post.summary()
    assert s["parameters"]["damping.cx"]["q05"] < s["parameters"]["damping.cx"]["q95"]
    assert json.dumps(s)  # JSON-ready for fit.json


def test_prior_is_recovered_without_data(problem, optimum):
    # No likelihood: the draws must follow the priors in natural units, which holds only
    # if the density in u includes log |dp/du| (flat in u would pile up at the bounds).
    sampler = mj.NUTS(chains=CHAINS, warmup=WARMUP, draws=250, seed=3)
    post = mj.sample_posterior(problem, optimum[0], sampler, prior_only=True, progress=False)
    cx, ctheta = post.samples.reshape(-1, 2).T
    ess = min(post.ess_bulk.values())
    assert ess > 300, post.ess_bulk
    tol = 4 * math.sqrt(0.25 / ess)  # four binomial standard errors of a fraction
    for q in (0.1, 0.5, 0.9):
        # Uniform on [0, 50] and log-uniform on [1, 100]: the q-quantiles.
        assert abs(np.mean(cx < 50.0 * q) - q) < tol, (q, np.mean(cx < 50 * q))
        assert abs(np.mean(ctheta < 100.0**q) - q) < tol, (q, np.mean(ctheta < 100.0**q))
    assert post.priors["damping.cx"].startswith("uniform on [0, 50]")
    assert post.priors["damping.ctheta"].startswith("log-uniform on [1, 100]")


@pytest.mark.parametrize(
    "kind,lo,hi,density",
    [
        ("logistic", 0.0, 50.0, lambda p: -math.log(50.0)),
        ("loglogistic", 10.0, 1000.0, lambda p: -math.log(p * math.log(100.0))),
        ("log", 2.0, math.inf, lambda p: -math.log(p - 2.0)),
        ("softplus", 2.0, math.inf, lambda p: -math.log(p - 2.0)),
    ],
)
def test_log_prior_in_u_is_prior_times_jacobian(kind, lo, hi, density):
    args = (jnp.array([lo]), jnp.array([hi if math.isfinite(hi) else 1.0]), jnp.array([3.0]))
    for u in (-4.0, -0.3, 0.0, 1.7, 6.0):
        p, dp = jax.jvp(lambda v: _transforms.to_natural(v, (kind,), *args), (jnp.array([u]),),
                        (jnp.array([1.0]),))  # fmt: skip
        expected = density(float(p[0])) + math.log(abs(float(dp[0])))
        got = float(_posterior.log_prior_u(jnp.array([u]), (kind,)))
        assert got == pytest.approx(expected, rel=1e-9, abs=1e-9), (kind, u)


def test_posterior_nc_round_trip(posterior, tmp_path):
    path = posterior.write(tmp_path / "posterior.nc")
    assert path.is_file() and sorted(p.name for p in tmp_path.iterdir()) == ["posterior.nc"]
    idata = az.from_netcdf(path)
    assert {"posterior", "sample_stats", "unconstrained_posterior"} <= set(idata.groups())
    for j, name in enumerate(posterior.names):
        np.testing.assert_array_equal(idata.posterior[name].values, posterior.samples[..., j])
    assert idata.posterior["damping.cx"].attrs["units"] == "kg/s"
    stats = idata.sample_stats
    for key in ("diverging", "acceptance_rate", "step_size", "tree_depth", "lp", "energy"):
        assert stats[key].shape == (CHAINS, DRAWS), key
    assert int(stats["diverging"].values.sum()) == posterior.divergences
    # ArviZ's own diagnostics on what it read agree with those stored.
    rhat = az.rhat(idata)
    for name in posterior.names:
        assert float(rhat[name]) == pytest.approx(posterior.rhat[name], rel=1e-12)
    attrs = idata.posterior.attrs
    assert json.loads(attrs["priors"]) == posterior.priors
    assert json.loads(attrs["noise"])["push"]["x"]["units"] == "m"
    diag = json.loads(attrs["diagnostics"])
    assert (
        diag["divergences"] == posterior.divergences and "rhat" in diag["parameters"]["damping.cx"]
    )
    # The corner plot, with the Gauss-Newton ellipses.
    png = posterior.corner_plot(tmp_path / "corner.png", covariance=np.diag(posterior.sd**2))
    assert png.stat().st_size > 10_000


def test_forward_and_reverse_gradients_of_the_log_density_agree(problem, optimum):
    """The sampler's gradient in forward mode (the default for few parameters) equals
    reverse mode's, and a gradient check by central differences."""
    from mole_jax._calibrate._posterior import _density

    p, errors, _ = optimum
    u = problem.to_transformed(p)
    target = _density.Target(
        objective=problem.objective, kappa=(jnp.full(6, 1.0 / NOISE),), weight=jnp.ones(1),
        center=jnp.asarray(u), sqrt_cov=jnp.diag(jnp.asarray([0.01, 0.02])), prior_only=False,
    )  # fmt: skip
    z = jnp.array([0.7, -0.4])
    (vf, okf), gf = jax.jit(lambda z: _density.value_and_grad(target, z, "forward"))(z)
    (vr, okr), gr = jax.jit(lambda z: _density.value_and_grad(target, z, "reverse"))(z)
    assert bool(okf) and bool(okr)
    assert float(vf) == pytest.approx(float(vr), rel=1e-12)
    np.testing.assert_allclose(np.asarray(gf), np.asarray(gr), rtol=1e-8)
    value = jax.jit(lambda z: target(z)[0])
    h = 1e-4
    fd = [(value(z + h * e) - value(z - h * e)) / (2 * h) for e in jnp.eye(2)]
    np.testing.assert_allclose(np.asarray(gf), np.asarray(fd), rtol=1e-5)
    assert _density.FORWARD_MAX >= 2  # this problem's sampler uses forward mode


def test_failed_point_has_minus_inf_and_zero_gradient(problem, optimum):
    target = _posterior._density.Target(
        objective=problem.objective, kappa=(jnp.zeros(6),), weight=jnp.zeros(1),
        center=jnp.zeros(2), sqrt_cov=jnp.eye(2), prior_only=True,
    )  # fmt: skip
    f = jax.value_and_grad(_posterior._density.guarded(target))
    value, grad = f(jnp.array([0.5, -1.0]))
    assert np.isfinite(float(value)) and np.all(np.isfinite(np.asarray(grad)))
    value, grad = f(jnp.array([_posterior.U_BOX + 1.0, 0.0]))  # outside the box
    assert float(value) == -math.inf and np.all(np.asarray(grad) == 0.0)


@pytest.mark.parametrize(
    "options,match",
    [
        ({"chain": 4}, r"unknown key posterior\.chain \(did you mean posterior\.chains\?\)"),
        ({"chains": 0}, r"posterior\.chains must be a positive integer, got 0"),
        ({"draws": 2.5}, r"posterior\.draws must be a positive integer"),
        ({"warmup": -1}, r"posterior\.warmup must be a non-negative integer"),
        ({"seed": True}, r"posterior\.seed must be a non-negative integer"),
        ({"target_accept": 1.0}, r"posterior\.target_accept must be a number in \(0, 1\)"),
        ({"max_tree_depth": 20}, r"posterior\.max_tree_depth must be an integer in 1\.\.15"),
        ({"noise": 0.1}, r"posterior\.noise must be a table"),
        (
            {"noise": {"push": {"z": 0.1}}},
            r"posterior\.noise\.push\.z is not a channel; "
            r"channels: x, y, theta, P, F, M",
        ),
        ({"noise": {"push": {"x": -1.0}}}, r"posterior\.noise\.push\.x must be a positive"),
    ],
)
def test_option_errors(tmp_path, options, match):
    # A study's [posterior] table builds `NUTS`; its errors name the table's key (the
    # object's own name its field: NUTS.chains).
    table = "".join(f"{k} = {_toml(v)}\n" for k, v in options.items())
    (tmp_path / "study.toml").write_text(
        f'[fit]\nparameters = ["damping.cx"]\n[posterior]\n{table}'
        '[[reference]]\ndata = "missing.csv"\n'
    )
    with pytest.raises(mj.ConfigError, match=match):
        mj.load_study(tmp_path / "study.toml")
    if "chain" not in options:
        with pytest.raises(mj.ConfigError, match=match.replace("posterior", "NUTS", 1)):
            mj.NUTS(**options)


def _toml(value) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_toml(v)}" for k, v in value.items()) + " }"
    return repr(value)


def test_problem_level_errors(problem, optimum):
    p = optimum[0]
    with pytest.raises(mj.ConfigError, match=r"NUTS\.noise\.pull \(posterior\.noise\.pull\): no "):
        mj.sample_posterior(problem, p, mj.NUTS(noise={"pull": {"x": 1e-3}}), progress=False)
    with pytest.raises(mj.ConfigError, match=r"noise\.push\.P\): not a fitted channel"):
        mj.sample_posterior(problem, p, mj.NUTS(noise={"push": {"P": 1e-3}}), progress=False)
    with pytest.raises(mj.ConfigError, match=r"sampler must be mj\.NUTS\(\.\.\.\), got \{"):
        mj.sample_posterior(problem, p, {"chains": 2}, progress=False)
    unbounded = mj.build_problem([mj.Reference(TRUTH, _data(problem))], PARAMS)
    with pytest.raises(mj.ConfigError, match=r"prior_only needs finite bounds.*damping\.cx"):
        mj.sample_posterior(unbounded, p, prior_only=True, progress=False)


def test_new_sampler_values_do_not_recompile(problem, optimum):
    # Seed, warmup and draw counts, target acceptance rate: data of the compiled chunk of
    # NUTS steps, not structure (the chains and the tree depth are). On the prior alone:
    # no solves, the same program whatever the data.
    counts = []
    for k, (draws, accept) in enumerate([(30, 0.8), (55, 0.9)]):
        sampler = mj.NUTS(chains=CHAINS, warmup=WARMUP + 25 * k, draws=draws, seed=7 + k,
                          target_accept=accept)  # fmt: skip
        post = mj.sample_posterior(problem, optimum[0], sampler, prior_only=True, progress=False)
        assert post.samples.shape == (CHAINS, draws, 2)
        assert post.settings["target_accept"] == accept
        counts.append(eqx.debug.get_num_traces(_posterior._sampler.chunk))
    assert counts[1] == counts[0], counts


def test_chains_run_in_groups_equal_the_chains_in_one_batch(
    problem, optimum, posterior, monkeypatch
):
    # On more than one core the fixture's 4 chains ran as groups, each group's batch in a
    # thread of its own (`_sampler.chain_groups`); here all in one batch. Each chain's
    # arithmetic is its own either way, so the draws are the same, to rounding: XLA
    # vectorises a batch of 2 chains otherwise than one of 4 (measured: 3 of 800 draws
    # differ, by 1.3e-12).
    groups = _posterior._sampler.chain_groups(CHAINS)
    if groups == 1:
        pytest.skip("one usable core: the chains run in one batch")
    assert CHAINS % groups == 0
    monkeypatch.setattr(_posterior._sampler, "chain_groups", lambda n: 1)
    sampler = mj.NUTS(chains=CHAINS, warmup=WARMUP, draws=DRAWS, seed=1)
    one = mj.sample_posterior(problem, optimum[0], sampler, progress=False)
    np.testing.assert_allclose(one.samples, posterior.samples, rtol=1e-9, atol=0)


def test_chain_groups_divide_the_chains(monkeypatch):
    monkeypatch.setattr(_posterior._sampler, "usable_cores", lambda: 2)
    assert [_posterior._sampler.chain_groups(n) for n in (1, 2, 3, 4, 5)] == [1, 2, 1, 2, 1]
    monkeypatch.setattr(_posterior._sampler, "usable_cores", lambda: 8)
    assert [_posterior._sampler.chain_groups(n) for n in (4, 6, 9, 16)] == [4, 6, 3, 8]


def test_a_run_traces_its_chunk_of_steps_once(problem, optimum):
    # The chains' first carry (from `init_chains`) has the types of the carry a chunk
    # returns: with a weakly typed step size it did not, and the second chunk was traced
    # and compiled anew (about 12 s of a study (h) posterior).
    before = eqx.debug.get_num_traces(_posterior._sampler.chunk)
    sampler = mj.NUTS(chains=CHAINS + 1, warmup=WARMUP, draws=10, seed=3)
    mj.sample_posterior(problem, optimum[0], sampler, prior_only=True, progress=False)
    assert eqx.debug.get_num_traces(_posterior._sampler.chunk) == before + 1


def _data(problem) -> dict:
    r = problem.refs[0]
    return {"t": r.ts, **{c: r.obs[:, i] for i, c in enumerate(("x", "y", "theta"))}}


def test_warmup_schedule():
    flags = _posterior.warmup_schedule(300)
    assert flags.shape == (300, 4) and np.all(flags[:, 0] == 1)
    slow = np.flatnonzero(flags[:, 1])
    assert slow[0] == 75 and slow[-1] == 249  # fast 75, slow windows, fast 50
    ends = np.flatnonzero(flags[:, 2])
    np.testing.assert_array_equal(np.diff(np.r_[74, ends]), [25, 50, 100])
    assert np.flatnonzero(flags[:, 3]).tolist() == [299]
    assert not _posterior.warmup_schedule(10)[:, 1].any()


def test_cli_posterior_refuses_a_bad_table_before_any_work(tmp_path, capsys):
    # A bad [posterior] table is refused (exit 2, one line naming the key), with
    # --posterior or without, and nothing is written. (The sampler's own path is tested
    # through the API above; the command runs the same calls.)
    (tmp_path / "study.toml").write_text(
        '[fit]\nparameters = ["damping.cx"]\n[posterior]\nchains = 0\n'
        '[[reference]]\ndata = "missing.csv"\n'
    )
    for extra in (["--posterior"], []):
        out = tmp_path / f"out{len(extra)}"
        code = mj.cli.main(["calibrate", str(tmp_path / "study.toml"), "--out", str(out),
                            "--quiet", *extra])  # fmt: skip
        err = capsys.readouterr().err.strip()
        assert code == 2 and "posterior.chains" in err and len(err.splitlines()) == 1, err
        assert not out.exists()


def test_cli_posterior_whose_chains_diverge_keeps_the_fit(problem, posterior, tmp_path, capsys):
    # The [posterior] table claims a noise level of 1e-12 m on x, far below the fit's
    # residuals (about 1e-5 m), and warmup 0 keeps the step size at its start: nearly
    # every NUTS transition diverges (measured: 93 of 100; none with the estimated
    # noise), so no chain explores the posterior. The posterior is marked failed, the
    # fit is written, and the exit status says the run was partial. (The study has the
    # structure of `problem`, whose fit and sampler programs are already compiled.)
    assert TRUTH["damping"] == {"cx": 10.0, "cy": 10.0, "ctheta": 10.0}  # as open_loop_run_toml
    data = _data(problem)
    cols = ["t", "x", "y", "theta"]
    np.savetxt(tmp_path / "push.csv", np.stack([data[c] for c in cols], axis=1), delimiter=",",
               header=",".join(cols), comments="")  # fmt: skip
    (tmp_path / "run.toml").write_text(open_loop_run_toml())
    (tmp_path / "study.toml").write_text(
        '[fit]\nparameters = ["damping.cx", "damping.ctheta"]\nprofile = "none"\n'
        '[fit.bounds]\n"damping.cx" = [0.0, 50.0]\n"damping.ctheta" = [1.0, 100.0]\n'
        f"[posterior]\nchains = {CHAINS}\nwarmup = 0\ndraws = 25\n"
        "noise = { push = { x = 1e-12 } }\n"
        '[[reference]]\nconfig = "run.toml"\ndata = "push.csv"\nname = "push"\n'
    )
    out = tmp_path / "out"
    code = mj.cli.main(["calibrate", str(tmp_path / "study.toml"), "--out", str(out), "--quiet",
                        "--posterior"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 4, err
    doc = json.loads((out / "fit.json").read_text())
    assert doc["converged"] and set(doc["parameters"]) == set(PARAMS)
    assert all(doc["std_error"][k] is not None for k in PARAMS)
    assert list(doc["analysis_errors"]) == ["posterior"]
    assert "diverged" in doc["analysis_errors"]["posterior"], doc["analysis_errors"]
    assert "posterior" not in doc and not (out / "posterior.nc").exists()
    assert "warning: posterior failed" in err
    assert (out / "fit.html").is_file() and (out / "fit_push.png").is_file()
