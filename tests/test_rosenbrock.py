"""The Rosenbrock solvers: order, stiff accuracy, dense output, the block linear solve,
the structure of the model's Jacobian that the block solve relies on, and jumps."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mole_jax as mj
from mole_jax._simulate import with_stage_loop

METHODS = {"ros3": (mj.Ros3, 3), "rodas4p": (mj.Rodas4P, 4), "rodas4p2": (mj.Rodas4P2, 4)}


def _order(steps, errors):
    return np.polyfit(np.log(steps), np.log(errors), 1)[0]


def _fixed(solver, vf, y0, t1, n, saveat=None):
    return diffrax.diffeqsolve(
        diffrax.ODETerm(vf), solver, 0.0, t1, t1 / n, y0, max_steps=n + 1,
        saveat=saveat or diffrax.SaveAt(t1=True),
    )  # fmt: skip


def _nonautonomous(t, y, args):
    # y1' = cos(t) y1, y2' = y1 - y2 sin(t): exercises the df/dt term of each stage.
    return jnp.stack([jnp.cos(t) * y[0], y[0] - jnp.sin(t) * y[1]])


@pytest.mark.slow
@pytest.mark.parametrize("name", list(METHODS))
def test_order_nonstiff(name):
    """y1 = exp(sin t) exactly; the order is measured on y1 at t = 2."""
    cls, order = METHODS[name]
    y0 = jnp.array([1.0, 0.0])
    ns = [20, 40, 80, 160]  # from 20 steps on, in the asymptotic regime
    exact = np.exp(np.sin(2.0))
    errors = [
        abs(float(_fixed(cls(mj.DenseLU()), _nonautonomous, y0, 2.0, n).ys[-1, 0]) - exact)
        for n in ns
    ]  # fmt: skip
    assert order - 0.2 < _order(2.0 / np.array(ns), errors) < order + 0.4, errors


@pytest.mark.slow
@pytest.mark.parametrize("name,low", [("rodas4p", 2.8), ("rodas4p2", 2.8)])
def test_prothero_robinson_keeps_order(name, low):
    """A stiff mode driven by a smooth forcing, y' = lam (y - sin t) + cos t, lam = -1e6:
    the PD loop tracking the plan is of this kind. Rodas4P(2) keep order 3 here; ROS3
    drops to 2 (and Rodas3, not shipped, to 1), which is what made them take ~0.25 s
    steps on the Table 2 arc."""
    cls, _ = METHODS[name]

    def vf(t, y, args):
        return -1e6 * (y - jnp.sin(t)) + jnp.cos(t)

    ns = [10, 20, 40, 80]
    errors = [
        abs(float(_fixed(cls(mj.DenseLU()), vf, jnp.zeros(1), 1.0, n).ys[-1, 0]) - np.sin(1.0))
        for n in ns
    ]  # fmt: skip
    assert _order(1.0 / np.array(ns), errors) > low, errors
    ros3 = [
        abs(float(_fixed(mj.Ros3(mj.DenseLU()), vf, jnp.zeros(1), 1.0, n).ys[-1, 0]) - np.sin(1.0))
        for n in ns
    ]  # fmt: skip
    assert _order(1.0 / np.array(ns), ros3) < 2.3, ros3


@pytest.mark.slow
def test_dense_output_order():
    """Rodas4P2's interpolant (from its stages, no extra evaluation) is 3rd order:
    errors at mid-step times shrink at least 8x per halving."""
    y0 = jnp.array([1.0, 0.0])
    errors = []
    for n in [10, 20, 40]:
        ts = jnp.linspace(0.0, 2.0, n + 1)[:-1] + 1.0 / n  # the middle of each step
        sol = _fixed(mj.Rodas4P2(mj.DenseLU()), _nonautonomous, y0, 2.0, n, diffrax.SaveAt(ts=ts))
        errors.append(float(jnp.max(jnp.abs(sol.ys[:, 0] - jnp.exp(jnp.sin(ts))))))
    assert _order(2.0 / np.array([10, 20, 40]), errors) > 2.8, errors


VARIANTS = {
    "table2": {},
    "lateral_total_tensor": {
        "control": {"actuation": "lateral"},
        "soil": {"memory": "total", "projection": "tensor"},
    },
    "layered_smooth": {
        "soil": {
            "model": "layered", "interfaces": [1.0], "k1": [10.0, 40.0], "k2": [5.0, 20.0],
            "transition_width": 0.05,
        },
    },
    "linear_moon": {
        "soil": {"model": "linear", "slope_axial": 5.0, "slope_lateral": 2.5}, "gravity": "moon",
    },
    "open_loop": {"drive": {"thrust_bar": 2.0, "lateral": 0.1, "duration": 500.0}},
}  # fmt: skip


def _state_and_jacobian(raw, t):
    cfg = mj.load_run(raw)
    sol = mj.simulate(cfg.model, np.linspace(0.0, t, 3))
    z = sol.ys[-1]
    jac = jax.jacfwd(lambda z: cfg.model.vector_field(jnp.asarray(t), z))(z)
    return cfg.model, z, jac


@pytest.mark.slow
@pytest.mark.parametrize("variant", list(VARIANTS))
def test_model_jacobian_has_the_block_structure(variant):
    """What `SecondOrderBlocks` relies on, for every driver, memory, projection and
    profile: dq/dt = v exactly, dm/dt independent of m and e, nothing depends on e."""
    _, _, jac = _state_and_jacobian(VARIANTS[variant], 300.0)
    jac = np.asarray(jac)
    q, v, m, e = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 11)
    np.testing.assert_array_equal(jac[q, q], 0.0)
    np.testing.assert_array_equal(jac[q, v], np.eye(3))
    np.testing.assert_array_equal(jac[q, m], 0.0)
    np.testing.assert_array_equal(jac[m, m], 0.0)
    np.testing.assert_array_equal(jac[:, e], 0.0)
    # Not vacuous: the gains or the springs couple q (or the memory) to v.
    assert np.any(jac[v, q] != 0) or np.any(jac[v, m] != 0)


@pytest.mark.parametrize("variant", list(VARIANTS))
@pytest.mark.parametrize("c", [1e-4, 4e-2, 1.0, 1e3, 1e7])
def test_block_solve_equals_dense_lu(variant, c):
    """``(c I - J) u = r`` by the 3x3 reduction equals pivoted LU to rounding, over the
    range of c = 1/(h gamma) a run meets (h from 1e-7 s to 1e4 s)."""
    _, _, jac = _state_and_jacobian(VARIANTS[variant], 300.0)
    rhs = jnp.asarray(np.random.default_rng(0).normal(size=11))
    c = jnp.asarray(c)
    blocks, dense = mj.SecondOrderBlocks(), mj.DenseLU()
    u_blocks = blocks.solve(blocks.factor(jac[:, : blocks.columns(11)], c), rhs)
    u_dense = dense.solve(dense.factor(jac, c), rhs)
    scale = float(jnp.max(jnp.abs(u_dense)))
    assert float(jnp.max(jnp.abs(u_blocks - u_dense))) < 1e-12 * scale


def test_block_solve_on_a_foreign_state_is_a_clear_error():
    with pytest.raises(ValueError, match="DenseLU"):
        _fixed(mj.Rodas4P2(), _nonautonomous, jnp.array([1.0, 0.0]), 1.0, 4)


@pytest.mark.slow
def test_dense_lu_on_the_model_equals_blocks():
    cfg = mj.load_run({})
    ts = np.linspace(0.0, cfg.duration, 41)
    blocks = mj.simulate(cfg.model, ts)
    dense = mj.simulate(cfg.model, ts, mj.SolverConfig(solver=mj.Rodas4P2(mj.DenseLU())))
    scale = np.ptp(np.asarray(blocks.ys), axis=0) + 1e-12
    diff = np.max(np.abs(np.asarray(blocks.ys) - np.asarray(dense.ys)), axis=0)
    assert np.all(diff < 1e-6 * scale), diff / scale


def test_plan_side_at_a_jump():
    """Exactly at a segment change ``J`` the plan's rate is the new segment's with
    ``closed="left"`` and the old one's with ``closed="right"`` (what the dynamics
    use); at the plan's end it is 0 (left) or still moving (right)."""
    plan = mj.Plan.dogleg()
    j = plan.segment_times[0]
    _, rate_left = plan.state(j, "left")
    _, rate_right = plan.state(j, "right")
    _, rate_after = plan.state(jnp.nextafter(j, 2 * j), "right")
    assert float(rate_right[2]) == 0.0  # vertical hold: no turn rate
    assert float(rate_left[2]) == pytest.approx(float(plan.speed * plan.curvatures[1]))
    assert float(rate_after[2]) == float(rate_left[2])
    end = plan.duration
    assert float(plan.state(end, "left")[1][0]) == 0.0
    assert float(plan.state(end, "right")[1][0]) > 0.0
    with pytest.raises(ValueError, match="closed"):
        plan.state(j, "middle")


@pytest.mark.slow
def test_jumps_cost_no_creeping():
    """The Table 2 run crosses two segment changes and ends with the plan. At the
    benchmark tolerance the default solver takes 52 steps (10 rejected); a solver that
    sees a jump inside a step creeps up to it in ~30 shrinking steps per jump."""
    cfg = mj.load_run({})
    sol = mj.simulate(cfg.model, np.linspace(0.0, cfg.duration, 121),
                      mj.SolverConfig(rtol=1e-4, atol=1e-7))  # fmt: skip
    assert int(sol.num_steps) < 70, int(sol.num_steps)
    assert int(sol.num_rejected_steps) < 20, int(sol.num_rejected_steps)


def _ending_ulps_past(duration, ulps):
    t1 = float(duration)
    for _ in range(abs(ulps)):
        t1 = float(np.nextafter(t1, np.inf if ulps > 0 else 0.0))
    ts = np.linspace(0.0, t1, 121)
    ts[-1] = t1
    return ts


def test_a_run_that_ends_ulps_past_its_plan_still_sees_the_plan():
    """A run's end ``t1`` is computed on the host, the plan's end ``J`` (a jump of the
    planned rate to 0) in the trace: they may differ by an ulp or two. The final stages
    must see the plan's last segment, ``(start, J]``, wherever ``t1`` rounds: evaluated
    at rest, the last step sees the jump, is rejected, and the solver creeps up to ``t1``
    (120 steps instead of 52 for the Table 2 run at rtol 1e-4, one ulp past ``J``)."""
    cfg = mj.load_run({})
    config = mj.SolverConfig(rtol=1e-4, atol=1e-7)
    runs = []
    for ulps in (-1, 0, 1, 3):
        sol = mj.simulate(cfg.model, _ending_ulps_past(cfg.duration, ulps), config)
        runs.append((int(sol.num_steps), np.asarray(sol.ys[-1])))
    steps = [s for s, _ in runs]
    assert steps == [steps[0]] * len(steps) and steps[0] < 70, steps
    for _, y in runs[1:]:
        np.testing.assert_allclose(y, runs[0][1], rtol=1e-9, atol=1e-12)


def test_a_run_that_ends_ulps_past_its_plan_is_accurate():
    """Where the last step over the plan's end is accepted rather than rejected, seeing
    the plan at rest cost accuracy instead of steps: for this member, 2.8e-4 m off a
    tight run at rtol 1e-4 (the accuracy target of benchmarks/RESULTS.md is 1e-5 m),
    1.9e-6 m when the run sees the plan's last segment."""
    cfg = mj.load_run({"plan": {"radius": 50.0, "speed": 0.0029}})
    tight = mj.simulate(cfg.model, _ending_ulps_past(cfg.duration, 0),
                        mj.SolverConfig(rtol=1e-10, atol=1e-13))  # fmt: skip
    for ulps in (0, 1, 3):
        ts = _ending_ulps_past(cfg.duration, ulps)
        sol = mj.simulate(cfg.model, ts, mj.SolverConfig(rtol=1e-4, atol=1e-7))
        error = np.hypot(*(np.asarray(sol.ys[:, :2]) - np.asarray(tight.ys[:, :2])).T)
        assert np.max(error) < 1e-5, (ulps, np.max(error))


@pytest.mark.parametrize("name", list(METHODS))
def test_stage_loop_equals_unrolled(name):
    """``stage_loop=True`` computes the same stages (Ros3 reuses a stage's f and has the
    Hermite dense output; DenseLU refines each solve): the same solution and the same
    gradient with respect to the initial state, to rounding, at fixed steps."""
    cls, _ = METHODS[name]
    y0 = jnp.array([1.0, 0.5])
    saveat = diffrax.SaveAt(ts=jnp.linspace(0.0, 2.0, 7))

    def run(solver, y):
        return _fixed(solver, _nonautonomous, y, 2.0, 16, saveat).ys

    def loss(solver, y):
        return jnp.sum(run(solver, y) ** 2)

    unrolled, looped = cls(mj.DenseLU()), cls(mj.DenseLU(), stage_loop=True)
    np.testing.assert_allclose(run(looped, y0), run(unrolled, y0), rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(
        jax.grad(loss, argnums=1)(looped, y0), jax.grad(loss, argnums=1)(unrolled, y0),
        rtol=1e-12,
    )  # fmt: skip


def _hlo_ops(fn, *args):
    text = jax.jit(fn).lower(*args).as_text()
    return sum(1 for line in text.splitlines() if " = " in line)


@pytest.mark.slow
def test_stage_loop_on_the_model():
    """On the Table 2 model (the block solve) the looped stages give the same run and the
    same forward-mode sensitivity, and the program holds the vector field once per step
    instead of once per stage: it has about 40 % fewer operations (what makes it compile
    faster; the times are in benchmarks/RESULTS.md, "Stages in a loop")."""
    cfg = mj.load_run(None)
    ts = jnp.linspace(0.0, 400.0, 9)

    def run(cx, loop):
        model = eqx.tree_at(lambda m: m.damping.cx, cfg.model, cx)
        solver = mj.Rodas4P2(stage_loop=loop)
        config = mj.SolverConfig(solver=solver, rtol=1e-6, atol=1e-9, adjoint=diffrax.ForwardMode())
        return mj.solve(model, ts, config).ys

    cx = jnp.asarray(cfg.model.damping.cx)
    np.testing.assert_allclose(run(cx, True), run(cx, False), rtol=1e-10, atol=1e-12)
    d_loop = jax.jacfwd(run)(cx, True)
    d_unrolled = jax.jacfwd(run)(cx, False)
    # A state the parameter does not move (lateral velocity on a vertical start: 1e-15,
    # against 1e-19 at a tight tolerance, rounding noise) is held to the largest
    # sensitivity's scale, every other entry to its own.
    floor = 1e-10 * np.max(np.abs(d_unrolled))
    np.testing.assert_allclose(d_loop, d_unrolled, rtol=1e-7, atol=floor)
    assert _hlo_ops(lambda c: run(c, True), cx) < 0.7 * _hlo_ops(lambda c: run(c, False), cx)


def test_with_stage_loop():
    """Calibration's and design's solver settings: a Rosenbrock solver gets the loop,
    everything else is kept; other solvers are returned as they are."""
    config = mj.SolverConfig(rtol=1e-5, atol=1e-8, max_steps=99)
    looped = with_stage_loop(config)
    assert looped.solver.stage_loop and not config.solver.stage_loop
    assert (looped.rtol, looped.atol, looped.max_steps) == (1e-5, 1e-8, 99)
    assert type(looped.solver) is type(config.solver)
    kvaerno = mj.SolverConfig(solver=diffrax.Kvaerno5())
    assert with_stage_loop(kvaerno) is kvaerno
    assert with_stage_loop(looped) is looped
