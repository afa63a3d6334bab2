"""Plan geometry, nearest-point queries, stiffness profiles and projections."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mole_jax as mj


def test_dogleg_geometry():
    plan = mj.Plan.dogleg(kickoff_depth=2.0, radius=100.0, angle_deg=3.0, total_depth=10.0)
    x, y, th, _ = plan.point(plan.length)
    assert float(x) == pytest.approx(10.0, abs=1e-12)
    assert float(th) == pytest.approx(np.deg2rad(3.0))
    arc = 100.0 * np.deg2rad(3.0)
    assert float(y) == pytest.approx(
        100 * (1 - np.cos(np.deg2rad(3)))
        + (10 - 2 - 100 * np.sin(np.deg2rad(3))) * np.tan(np.deg2rad(3))
    )
    np.testing.assert_allclose(plan.lengths[:2], [2.0, arc])
    assert float(plan.dls[1]) == pytest.approx(180 / np.pi * 30 / 100)
    assert float(mj.radius_from_dls(mj.dls_from_radius(37.0))) == pytest.approx(37.0)
    assert float(plan.duration) == pytest.approx(float(plan.length) / 0.002)


def test_negative_angle_mirrors():
    a = mj.Plan.dogleg(angle_deg=4.0)
    b = mj.Plan.dogleg(angle_deg=-4.0)
    for s in (1.0, 4.0, 9.0):
        pa, pb = a.point(jnp.asarray(s)), b.point(jnp.asarray(s))
        assert float(pa[0]) == pytest.approx(float(pb[0]))
        assert float(pa[1]) == pytest.approx(-float(pb[1]))


@pytest.mark.slow
def test_planned_state_and_rate():
    plan = mj.Plan.dogleg(speed=0.002)
    q, qdot = plan.state(jnp.asarray(2000.0))  # s = 4 m, on the arc
    assert float(jnp.hypot(qdot[0], qdot[1])) == pytest.approx(0.002)
    assert float(qdot[2]) == pytest.approx(0.002 / 100.0)
    # The rate is the time derivative of the state.
    f = lambda t: plan.state(t)[0]  # noqa: E731
    np.testing.assert_allclose(jax.jacfwd(f)(jnp.asarray(2000.0)), qdot, rtol=1e-9)
    q_end, qdot_end = plan.state(plan.duration + 10.0)
    assert float(q_end[0]) == pytest.approx(10.0) and float(jnp.abs(qdot_end).max()) == 0.0


@pytest.mark.slow
def test_nearest_matches_brute_force():
    plan = mj.Plan.dogleg(kickoff_depth=1.0, radius=5.0, angle_deg=40.0, total_depth=6.0)
    s_grid = jnp.linspace(0.0, plan.length, 20001)
    px, py, _, _ = jax.vmap(plan.point)(s_grid)
    rng = np.random.default_rng(0)
    for _ in range(30):
        s0 = rng.uniform(0, float(plan.length))
        x0, y0, th0, _ = plan.point(jnp.asarray(s0))
        off = rng.normal(scale=0.3)
        x, y = x0 - off * jnp.sin(th0) + rng.normal(scale=0.05), y0 + off * jnp.cos(th0)
        s_star, dist, _ = plan.nearest(x, y)
        d_brute = jnp.min(jnp.hypot(px - x, py - y))
        assert float(dist) <= float(d_brute) + 1e-9
        assert float(dist) == pytest.approx(float(d_brute), abs=1e-6)


def test_borehole_ratio_formula():
    model = mj.Model()
    assert float(mj.borehole_ratio(model, jnp.asarray(0.1), jnp.asarray(0.1))) == 1.0
    d = 0.01
    expected = np.cos(d) + 1.0 / 0.08 * np.sin(d)
    assert float(mj.borehole_ratio(model, jnp.asarray(d), jnp.asarray(0.0))) == pytest.approx(
        expected
    )


@pytest.mark.slow
def test_layered_profile_sharp_and_smooth():
    sharp = mj.LayeredProfile(interfaces=[2.0, 7.3], k1=[1.0, 100.0, 1.0], k2=[0.5, 50.0, 0.5])
    k1, _ = sharp.stiffness(jnp.asarray([0.0, 1.999, 2.0, 5.0, 7.3, 9.0]))
    np.testing.assert_array_equal(k1, [1, 1, 100, 100, 1, 1])  # Eq. 25
    smooth = mj.LayeredProfile(
        interfaces=[2.0, 7.3], k1=[1.0, 100.0, 1.0], k2=[0.5, 50.0, 0.5], transition_width=1e-3
    )
    k1s, _ = smooth.stiffness(jnp.asarray([1.9, 2.0, 2.1, 7.3]))
    np.testing.assert_allclose(k1s, [1.0, 50.5, 100.0, 50.5], rtol=1e-6)
    # Smooth layers give gradients with respect to the interface depths.
    g = jax.grad(
        lambda d: smooth.__class__(d, smooth.k1, smooth.k2, 0.1).stiffness(jnp.asarray(2.05))[0]
    )(jnp.asarray([2.0, 7.3]))
    assert float(g[0]) < 0 and abs(float(g[1])) < 1e-12


def test_linear_and_table_profiles():
    lin = mj.LinearProfile(slope_axial=2.0, slope_lateral=1.0)
    k1, k2 = lin.stiffness(jnp.asarray([-1.0, 0.0, 3.0]))
    np.testing.assert_array_equal(k1, [0.0, 0.0, 6.0])
    np.testing.assert_array_equal(k2, [0.0, 0.0, 3.0])
    tab = mj.TabulatedProfile(depth=[0.0, 2.0, 4.0], k1=[1.0, 3.0, 7.0], k2=[1.0, 1.0, 2.0])
    k1, k2 = tab.stiffness(jnp.asarray([-1.0, 1.0, 3.0, 9.0]))
    np.testing.assert_allclose(k1, [1.0, 2.0, 5.0, 7.0])
    np.testing.assert_allclose(k2, [1.0, 1.0, 1.5, 2.0])


def test_projections():
    k1, k2 = jnp.asarray(10.0), jnp.asarray(5.0)
    paper, tensor = mj.PaperProjection(), mj.TensorProjection()
    th = jnp.asarray(0.3)
    # Eqs. 14-15 are odd in theta: steering to -y differs from +y.
    assert float(paper(k1, k2, th)[0]) != pytest.approx(float(paper(k1, k2, -th)[0]))
    np.testing.assert_allclose(tensor(k1, k2, th), tensor(k1, k2, -th))
    # The published k1e turns negative beyond atan(k1/k2); the tensor form never does.
    beyond = jnp.arctan(k1 / k2) + 0.05
    assert float(paper(k1, k2, beyond)[0]) < 0
    thetas = jnp.linspace(-1.5, 1.5, 101)
    assert bool(jnp.all(jax.vmap(lambda t: jnp.stack(tensor(k1, k2, t)))(thetas) > 0))
    for proj in (paper, tensor):
        np.testing.assert_allclose(proj(k1, k2, jnp.asarray(0.0)), [10.0, 5.0])


def test_friction_stiffness_and_gravity():
    reg = mj.Regolith(gravity=mj.GRAVITY["earth"])
    kf = reg.friction_stiffness(jnp.asarray(0.04), jnp.asarray(1.0))
    assert float(kf) == pytest.approx(0.1 * 1500 * 9.80665 * np.pi * 0.04)
    assert mj.gravity_value("moon") == 1.62 and mj.gravity_value(3.0) == 3.0


def test_robot_geometry():
    robot = mj.Robot(a_over_b=0.25)
    assert float(robot.b) == pytest.approx(0.8) and float(robot.a) == pytest.approx(0.2)
    assert float(robot.inertia) == pytest.approx((0.2**3 + 0.8**3) / 3)
    with pytest.raises(ValueError, match=r"Robot\.mass must be > 0"):
        mj.Robot(mass=-1.0)


def test_plan_position_derivative_at_its_start_and_end_is_one_sided():
    """d q_d/dt at the plan's end, and within rounding below it, is the moving rate for
    ``closed="right"`` (what the step before the end sees), and 0 past the end; at t = 0
    it is the moving rate. A clip passes half of it, or none, at these ties, and a run
    whose save times end at the plan's end then gets part of the end's effect on its
    gradient."""
    import jax

    plan = mj.Plan.dogleg(kickoff_depth=0.4, radius=10.0, angle_deg=5.0, total_depth=1.5,
                          speed=0.01).prepare()  # fmt: skip
    end = plan.duration
    below = jnp.nextafter(end, -jnp.inf)
    _, moving = plan.state(below, "right")
    _, first = plan.state(jnp.zeros(()), "right")
    assert float(jnp.linalg.norm(moving[:2])) == pytest.approx(0.01)
    cases = [(end, "right", moving), (below, "right", moving),
             (jnp.zeros(()), "right", first), (end + 1.0, "right", 0.0 * moving),
             (end + 1.0, "left", 0.0 * moving)]  # fmt: skip
    for t, closed, expected in cases:
        dq = jax.jacfwd(lambda t, closed=closed: plan.state(t, closed)[0])(t)
        np.testing.assert_allclose(dq[:2], expected[:2], rtol=1e-12, atol=1e-15)
