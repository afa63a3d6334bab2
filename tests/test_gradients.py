"""Gradients through the diffrax solve against central finite differences."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mole_jax as mj

#: Compiles or runs long: left out of the quick tier (tests/conftest.py).
pytestmark = pytest.mark.slow

RAW = {
    "robot": {"a_over_b": 0.5},
    "control": {"actuation": "lateral"},  # so that l_F enters the motion
    "plan": {
        "kickoff_depth": 0.5,
        "radius": 20.0,
        "angle_deg": 5.0,
        "total_depth": 3.0,
        "speed": 0.01,
    },  # fmt: skip
}
# The default adjoint (forward sensitivities, whose error follows the tolerance). rtol
# 1e-8: at rtol <= 1e-9 Rodas4P2's discretised gradient (the checkpointed adjoint's) loses
# accuracy in the arc (docs/gradients.md, "Accuracy").
SOLVER = mj.SolverConfig(rtol=1e-8, atol=1e-10, max_steps=20_000)


@pytest.fixture(scope="module")
def base():
    # No save times: `_scalar` saves up to the plan's end, as the default save times do,
    # so every parameter that moves the end (the speed, the segments' lengths) moves them.
    return mj.load_run(RAW).model, None


def _scalar(model, ts):
    """A scalar mixing positions, inclination, work and the borehole ratio; ``ts=None``
    saves at 61 times up to the plan's end (which moves with the plan's parameters)."""
    if ts is None:
        ts = jnp.linspace(0.0, model.driver.plan.duration, 61)
    sol = mj.solve(model, ts, SOLVER)
    out = mj.outputs(model, sol)
    return (
        out["x"][-1] + 10 * out["y"][-1] + 100 * out["theta"][-1] + 1e-2 * out["work"][-1]
        + jnp.mean(out["Rc_over_R"]) + 1e-3 * jnp.mean(out["P"])
    )  # fmt: skip


loss = eqx.filter_jit(_scalar)
grad = eqx.filter_jit(eqx.filter_grad(_scalar))

LEAVES = {
    "robot.mass": lambda m: m.robot.mass,
    "robot.a_over_b": lambda m: m.robot.a_over_b,
    "robot.lateral_arm": lambda m: m.robot.lateral_arm,
    "robot.diameter": lambda m: m.robot.diameter,
    "soil.k1": lambda m: m.regolith.profile.k1,
    "soil.k2": lambda m: m.regolith.profile.k2,
    "soil.density": lambda m: m.regolith.density,
    "gravity": lambda m: m.regolith.gravity,
    "damping.cx": lambda m: m.damping.cx,
    "damping.cy": lambda m: m.damping.cy,
    "damping.ctheta": lambda m: m.damping.ctheta,
    "plan.speed": lambda m: m.driver.plan.speed,
}
VECTOR_LEAVES = {
    "control.kp": lambda m: m.driver.kp,
    "control.kd": lambda m: m.driver.kd,
}


def _fd(model, ts, where, index=None, rel=1e-6):
    value = where(model)
    v0 = float(value if index is None else value[index])
    h = rel * max(abs(v0), 1e-3)

    def shifted(delta):
        new = value + delta if index is None else value.at[index].add(delta)
        return float(loss(eqx.tree_at(where, model, new), ts))

    return (shifted(h) - shifted(-h)) / (2 * h)


@pytest.fixture(scope="module")
def gradient(base):
    model, ts = base
    return grad(model, ts)


@pytest.mark.parametrize("key", list(LEAVES))
def test_gradient_scalar_leaves(base, gradient, key):
    model, ts = base
    where = LEAVES[key]
    g = float(where(gradient))
    fd = _fd(model, ts, where)
    assert g == pytest.approx(fd, rel=2e-4, abs=1e-7), (key, g, fd)


@pytest.mark.parametrize("key", list(VECTOR_LEAVES))
@pytest.mark.parametrize("index", [0, 1, 2])
def test_gradient_gains(base, gradient, key, index):
    model, ts = base
    where = VECTOR_LEAVES[key]
    g = float(where(gradient)[index])
    fd = _fd(model, ts, where, index)
    assert g == pytest.approx(fd, rel=2e-4, abs=1e-9), (key, index, g, fd)


PLAN_KEYS = ("radius", "angle_deg", "kickoff_depth")


def test_gradient_plan_parameters(base, gradient):
    """Through `Plan.dogleg`: moving the arc also moves the times where the planned
    rate jumps (which the solver steps onto); diffrax differentiates through them.

    The gradient with respect to the plan's fields (from the solve) is chained with the
    Jacobian of `Plan.dogleg`, and compared with finite differences of the whole loss
    (both reuse the compiled solve: the plan's fields are data).
    """
    model, ts = base
    params = dict(RAW["plan"])
    speed = params.pop("speed")

    def plan_of(values):
        return mj.Plan.dogleg(
            **{**params, **dict(zip(PLAN_KEYS, values, strict=True))}, speed=speed
        )

    v0 = jnp.asarray([params[k] for k in PLAN_KEYS])
    jac = jax.jacfwd(lambda v: (plan_of(v).lengths, plan_of(v).curvatures))(v0)
    g_plan = gradient.driver.plan
    g = np.asarray(g_plan.lengths @ jac[0] + g_plan.curvatures @ jac[1])
    for i, key in enumerate(PLAN_KEYS):
        h = 1e-6 * abs(float(v0[i]))

        def shifted(delta, i=i):
            plan = plan_of(v0.at[i].add(delta))
            return float(loss(eqx.tree_at(lambda m: m.driver.plan, model, plan), ts))

        fd = (shifted(h) - shifted(-h)) / (2 * h)
        assert g[i] == pytest.approx(fd, rel=2e-4, abs=1e-7), (key, g[i], fd)
