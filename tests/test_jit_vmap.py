"""Parameters are data (no recompiles), vmap equals a loop, failures are errors."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mole_jax as mj
from mole_jax import _simulate

RAW = {"plan": {"kickoff_depth": 0.5, "radius": 20.0, "angle_deg": 5.0, "total_depth": 3.0,
                "speed": 0.01}}  # fmt: skip
N_SAVE = 41


def _variant(i):
    raw = {
        "soil": {"k1": 10.0 + 5 * i, "k2": 5.0 + i},
        "damping": {"cx": 10.0 * (1 + i)},
        "control": {"kp": [1e3 * (1 + i), 8e3, 1e4]},
        "plan": {**RAW["plan"], "radius": 20.0 + 10 * i},
    }
    return mj.load_run(raw)


def _cache_size():
    return _simulate._solve_jit._cache_size()


def test_new_values_do_not_recompile():
    cfgs = [_variant(i) for i in range(3)]
    ts = np.linspace(0.0, 250.0, N_SAVE)
    mj.simulate(cfgs[0].model, ts)
    before = _cache_size()
    finals = []
    for cfg in cfgs[1:]:
        finals.append(float(mj.simulate(cfg.model, ts).ys[-1, 1]))
    assert _cache_size() == before
    assert finals[0] != finals[1]  # the values did reach the computation
    # New tolerances are data too.
    mj.simulate(cfgs[0].model, ts, mj.SolverConfig(rtol=1e-7, atol=1e-10))
    assert _cache_size() == before


@pytest.mark.slow
def test_traced_solve_traces_once():
    """`solve` under a user's jit: one trace serves every parameter value."""

    @eqx.debug.assert_max_traces(max_traces=1)
    def final_y(model, ts):
        return mj.solve(model, ts).ys[-1, 1]

    f = eqx.filter_jit(final_y)
    ts = jnp.linspace(0.0, 250.0, N_SAVE)
    values = [float(f(_variant(i).model, ts)) for i in range(3)]
    assert len(set(values)) == 3


@pytest.mark.slow
def test_vmap_equals_loop():
    """Batched runs equal single runs. Not bit for bit: XLA fuses (and rounds) batched
    and unbatched arithmetic differently, and a rounding-level change can flip one
    accept/reject decision of the step-size controller, after which the two runs differ
    by the solver's own error. So: to 1e-7 of each state's range at rtol 1e-9 (a member
    mixed up with another differs by O(1))."""
    models = [_variant(i).model for i in range(4)]
    ts = jnp.linspace(0.0, 250.0, N_SAVE)
    config = mj.SolverConfig(rtol=1e-9, atol=1e-12)
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *models)
    batched = eqx.filter_jit(eqx.filter_vmap(mj.solve, in_axes=(0, None, None)))(
        stacked, ts, config
    )
    outs = eqx.filter_vmap(mj.outputs)(stacked, batched)
    for i, model in enumerate(models):
        single = mj.simulate(model, ts, config)
        ys = np.asarray(single.ys)
        scale = np.maximum(np.ptp(ys, axis=0), 1e-12)
        diff = np.max(np.abs(np.asarray(batched.ys[i]) - ys), axis=0)
        assert np.all(diff <= 1e-7 * scale), (i, diff / scale)
        ref = np.asarray(mj.outputs(model, single)["Rc_over_R"])
        np.testing.assert_allclose(np.asarray(outs["Rc_over_R"][i]), ref, rtol=1e-7)
    assert bool(jnp.all(batched.ok))


@pytest.mark.slow
def test_max_steps_is_an_error_naming_the_run():
    cfg = _variant(0)
    ts = np.linspace(0.0, 250.0, N_SAVE)
    with pytest.raises(
        mj.SimulationError,
        match=r"my-run: solver failed after \d+ steps \(t = [0-9.e+-]+ s reached, "
        r"[0-9.e+-]+ s not, of 250 s\): The maximum number of solver steps",
    ):
        mj.simulate(cfg.model, ts, mj.SolverConfig(max_steps=10), name="my-run")
    sol = mj.simulate(cfg.model, ts, mj.SolverConfig(max_steps=10), throw=False)
    assert not bool(sol.ok) and "maximum number" in sol.message()


def test_nan_parameter_is_an_error_not_nan_output():
    cfg = _variant(0)
    ts = np.linspace(0.0, 250.0, N_SAVE)
    k1 = cfg.model.regolith.profile.k1
    bad = eqx.tree_at(lambda m: m.regolith.profile.k1, cfg.model, jnp.full_like(k1, jnp.nan))
    with pytest.raises(mj.SimulationError, match="nan-run"):
        mj.simulate(bad, ts, name="nan-run")


def test_traced_checks():
    """Values that arrive traced (`simulate` traces every leaf of the model) are checked
    inside the solve: a status code (no host callback, so the executable is cacheable)
    that `simulate` raises as an error naming the run and the input."""
    base = _variant(0).model
    ts = np.linspace(0.0, 250.0, N_SAVE)
    # full_like: a weakly typed jnp.asarray(-1.0) would be a new signature (a recompile).
    bad = eqx.tree_at(lambda m: m.robot.mass, base, jnp.full_like(base.robot.mass, -1.0))
    with pytest.raises(mj.SimulationError, match="bad-mass: robot: mass, length and inertia"):
        mj.simulate(bad, ts, name="bad-mass")
    sol = mj.simulate(bad, ts, throw=False)
    assert not bool(sol.ok) and sol.message() == "robot: mass, length and inertia must be > 0"
    # An invalid run is not integrated: it costs a few steps, not the step budget.
    assert int(sol.num_steps) < 20
    # A dogleg's traced radius <= 0 gives a NaN curvature, which the solve names.
    curvatures = jax.jit(lambda r: mj.Plan.dogleg(0.5, r, 5.0, 3.0, 0.01).curvatures)
    assert np.isnan(curvatures(jnp.asarray(-20.0))[1])
    plan = eqx.tree_at(lambda p: p.curvatures, base.driver.plan, curvatures(jnp.asarray(-20.0)))
    with pytest.raises(mj.SimulationError, match=r"bad-plan: .*plan\.radius must be > 0"):
        mj.simulate(eqx.tree_at(lambda m: m.driver.plan, base, plan), ts, name="bad-plan")
