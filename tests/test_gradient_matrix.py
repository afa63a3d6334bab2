"""Gradients under every JAX transform, against central finite differences.

Each transform is paired with a different solver and model, so that a handful of compiled
programs covers every axis (transforms, solvers, models, adjoints) at least once:

======================================  ==========  ==========================================
transform                               solver      model
======================================  ==========  ==========================================
``jax.grad``                            Rodas4P2    test_gradients.py (every leaf, plan keys)
``jit(vmap(value_and_grad))``           Rodas4P2    PD lateral, layered soil (sharp, smooth)
``jacfwd`` (``ForwardMode``)            Rodas4P2    the same, one member
``vmap(jacfwd)`` (``ForwardMode``)      Kvaerno5    the same, smooth layers
grad of a mean over ``vmap``            Rodas4P     PD independent, total memory
``jacrev`` (vector output)              Tsit5       open loop
``vmap(jacfwd)`` (``ForwardMode``)      Tsit5       open loop
``vmap(value_and_grad)`` (interpolated  Rodas4P2    PD lateral, constant soil (test_adjoint.py)
adjoint)
``vmap(value_and_grad)`` (sensitivity   Rodas4P2    PD lateral, constant soil
adjoint)                                (loop)      (test_sensitivity.py)
``vmap(grad)`` (sensitivity adjoint)    Rodas4P2,   open loop (test_sensitivity.py)
                                        Tsit5,
                                        Kvaerno5
``jacrev`` (sensitivity adjoint)        Rodas4P2    open loop (test_sensitivity.py)
======================================  ==========  ==========================================

The tracking losses differentiate with respect to ``plan.speed`` (log) and
``plan.kickoff_depth``, which move the times where the planned rate jumps and the end of
the run, with save times that follow the plan's duration, as the default ones do. Every
batch holds members that finish at different times (other speeds, kickoffs or durations):
a finished member still runs the loop body, with an empty step, and its discarded result
must not put a NaN into the batch's gradient (`mole_jax._rosenbrock._unit_time`).

Tolerances: the gradient is the exact derivative of the discretised solve, whose step
sizes are held fixed (diffrax's controller is not differentiated) and whose error control
watches the state, not its sensitivities, so its error is not the tolerance's. It is
compared with central differences (step 1e-4) of solves at rtol 1e-10, whose noise is far
below it: at rtol 1e-8 the gradients agree to 5e-3 of each gradient's largest component or
better (1e-4 on most members); the tests allow 1e-2. The exact derivative does not depend on
the solver, so one Rodas4P2 forward program per model gives the finite differences for every
solver and transform of that model (``rtol`` is data: the same program at rtol 1e-8 gives the
values the gradients' programs must reproduce). Transforms of one loss agree with
each other to 1e-5 where they share a trace (``jacfwd`` and the batch's reverse mode).
"""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mole_jax as mj

#: Compiles or runs long: left out of the quick tier (tests/conftest.py).
pytestmark = pytest.mark.slow

FD_REL = 1e-2
SAME_REL = 1e-5
FD_STEP = 1e-4


#: One step budget for every forward program, so a reference solve at rtol 1e-10 and a
#: solve at rtol 1e-8 are the same compiled program (``rtol`` is data).
FORWARD_STEPS = 16384
#: The reverse-mode programs' step budget (it sizes their checkpoints).
REVERSE_STEPS = 8192
RTOL, REFERENCE_RTOL = 1e-8, 1e-10
#: The reverse mode of this module: through the steps (the default adjoint, forward
#: sensitivities, has its own module, test_sensitivity.py).
CHECKPOINT = diffrax.RecursiveCheckpointAdjoint()


def _tracking_model(actuation, soil, memory="incremental"):
    raw = {
        "robot": {"a_over_b": 0.5},
        "control": {"actuation": actuation},
        "soil": {**soil, "memory": memory},
        "plan": {"kickoff_depth": 0.4, "radius": 10.0, "angle_deg": 5.0, "total_depth": 1.5,
                 "speed": 0.01},
    }  # fmt: skip
    return mj.load_run(raw).model


def _tracking_loss(base, method, max_steps, **solver):
    """A smooth scalar of positions, inclination, thrust, work and tracking error, as a
    function of ``(log plan.speed, plan.kickoff_depth)``, the layers' transition width (m)
    and the solve's ``rtol`` (``atol = 1e-2 rtol``). (Not ``R_c/R``: its ``|sin|`` has a
    kink where the body is aligned with the path, which central differences straddle.)"""

    def loss(theta, width=None, rtol=RTOL):
        plan = mj.Plan.dogleg(kickoff_depth=theta[1], radius=10.0, angle_deg=5.0,
                              total_depth=1.5, speed=jnp.exp(theta[0]))  # fmt: skip
        model = eqx.tree_at(lambda m: m.driver.plan, base, plan)
        if width is not None:
            model = eqx.tree_at(lambda m: m.regolith.profile.transition_width, model, width)
        ts = jnp.linspace(0.0, plan.duration, 21)
        config = mj.SolverConfig(solver=method, rtol=rtol, atol=1e-2 * rtol,
                                 max_steps=max_steps, **solver)  # fmt: skip
        out = mj.outputs(model, mj.solve(model, ts, config))
        return (
            jnp.mean(out["x"] ** 2 + 10 * out["y"] ** 2) + 100 * out["theta"][-1]
            + 1e-2 * jnp.mean(out["P"]) + 1e-2 * out["work"][-1]
            + 1e3 * jnp.mean(out["tracking_error"] ** 2)
        )  # fmt: skip

    return loss


def _central(f, points, *args, step=FD_STEP):
    """Central differences of a batched function, one column per parameter."""
    cols = []
    for k in range(points.shape[1]):
        e = jnp.zeros(points.shape[1]).at[k].set(step)
        up, down = np.asarray(f(points + e, *args)), np.asarray(f(points - e, *args))
        cols.append((up - down) / (2 * step))
    return np.stack(cols, axis=-1)


def _assert_close(a, b, rel, label):
    """Each gradient (last axis) within ``rel`` of ``b``'s, relative to its largest
    component: a small component is compared at the scale of the large ones."""
    a, b = np.asarray(a), np.asarray(b)
    assert np.all(np.isfinite(a)), (label, a)
    scale = np.max(np.abs(b), axis=-1, keepdims=True)
    err = np.max(np.abs(a - b) / scale)
    assert err <= rel, (label, err, a, b)


# Members with other speeds and kickoffs: other jump times and durations (71 .. 150 s).
THETA = jnp.asarray([[np.log(0.01), 0.4], [np.log(0.015), 0.45], [np.log(0.02), 0.35]])


class TestLayeredRodas4P2:
    """PD lateral through two layers, sharp (width 0) and smooth (width 0.2 m), by
    Rodas4P2 (reverse and forward mode) and Kvaerno5 (forward mode)."""

    base = _tracking_model(
        "lateral", {"model": "layered", "interfaces": [0.6], "k1": [10.0, 20.0], "k2_over_k1": 0.5}
    )
    loss = staticmethod(_tracking_loss(base, mj.Rodas4P2(), REVERSE_STEPS, adjoint=CHECKPOINT))
    forward_loss = staticmethod(
        _tracking_loss(base, mj.Rodas4P2(), REVERSE_STEPS, adjoint=diffrax.ForwardMode())
    )
    kvaerno5_loss = staticmethod(
        _tracking_loss(base, diffrax.Kvaerno5(), REVERSE_STEPS, adjoint=diffrax.ForwardMode())
    )
    solve = staticmethod(_tracking_loss(base, mj.Rodas4P2(), FORWARD_STEPS))
    points = jnp.concatenate([THETA, THETA[:2]])
    widths = jnp.asarray([0.2, 0.2, 0.2, 0.0, 0.0])
    smooth = np.asarray(widths) > 0

    @pytest.fixture(scope="class")
    @classmethod
    def batched(cls):
        values, grads = jax.jit(jax.vmap(jax.value_and_grad(cls.loss)))(cls.points, cls.widths)
        return np.asarray(values), np.asarray(grads)

    @pytest.fixture(scope="class")
    @classmethod
    def forward(cls):
        """The forward solve, ``rtol`` as data: the values at rtol 1e-8, and the finite
        differences' solves at 1e-10."""
        return jax.jit(jax.vmap(cls.solve))

    @pytest.fixture(scope="class")
    @classmethod
    def exact(cls, forward):
        """Central differences of every member at rtol 1e-10."""
        rtol = jnp.full(cls.widths.shape, REFERENCE_RTOL)
        return _central(lambda p: forward(p, cls.widths, rtol), cls.points)

    def test_value_and_grad_finite_and_values_equal_the_forward(self, batched, forward):
        values, grads = batched
        assert np.all(np.isfinite(grads))
        rtol = jnp.full(self.widths.shape, RTOL)
        np.testing.assert_allclose(values, forward(self.points, self.widths, rtol), rtol=1e-12)

    def test_smooth_layers_match_finite_differences(self, batched, exact):
        _, grads = batched
        _assert_close(grads[self.smooth], exact[self.smooth], FD_REL, "smooth layers")

    def test_sharp_layers_speed_matches_finite_differences(self, batched, exact):
        """A sharp interface is a jump of the vector field in the state, which the solve
        steps over without locating: the gradient lacks the crossing's jump term, so only
        the parameter whose effect on the crossing cancels (the speed, which scales time
        alone) is compared; the kickoff's is finite, and documented as not exact."""
        _, grads = batched
        sharp = ~self.smooth
        _assert_close(grads[sharp][:, 0], exact[sharp][:, 0], FD_REL, "sharp layers, speed")

    def test_jacfwd_forward_mode_equals_reverse(self, batched):
        jac = jax.jit(jax.jacfwd(self.forward_loss))(self.points[2], self.widths[2])
        _assert_close(jac, batched[1][2], SAME_REL, "jacfwd against vmap(value_and_grad)")

    def test_kvaerno5_vmap_jacfwd_matches_finite_differences(self, exact):
        """An ESDIRK (diffrax's own Newton iterations) in forward mode, batched over
        members of different durations, against the same finite differences."""
        jac = jax.jit(jax.vmap(jax.jacfwd(self.kvaerno5_loss)))(
            self.points[self.smooth], self.widths[self.smooth]
        )
        _assert_close(jac, exact[self.smooth], FD_REL, "Kvaerno5 vmap(jacfwd)")


class TestTotalMemoryRodas4P:
    """PD independent, total memory: the gradient of a batch's mean loss."""

    base = _tracking_model("independent", {"model": "constant", "k1": 10.0, "k2": 5.0}, "total")
    loss = staticmethod(_tracking_loss(base, mj.Rodas4P(), REVERSE_STEPS, adjoint=CHECKPOINT))
    solve = staticmethod(_tracking_loss(base, mj.Rodas4P(), FORWARD_STEPS))

    def test_grad_of_mean_over_vmap(self):
        # rtol 1e-9: at 1e-8 this batch's gradient is 0.8 % of its largest component from
        # the exact one on its second member (0.13 % at 1e-9): the gradient's error is not
        # the tolerance's, and Rodas4P's gradient gains from tightening (module docstring).
        rtol = jnp.full(THETA.shape[0], 1e-9)

        def mean(th):
            return jnp.mean(jax.vmap(self.loss, in_axes=(0, None, 0))(th, None, rtol))

        grads = jax.jit(jax.grad(mean))(THETA)
        # d mean / d theta_i = (d loss_i / d theta_i) / n
        solve = jax.jit(jax.vmap(self.solve, in_axes=(0, None, 0)))
        reference = jnp.full(THETA.shape[0], REFERENCE_RTOL)
        fd = _central(lambda th: solve(th, None, reference), THETA) / THETA.shape[0]
        _assert_close(grads, fd, FD_REL, "grad of the mean")


def _solver(method, **kwargs):
    return mj.SolverConfig(solver=method, rtol=RTOL, atol=1e-2 * RTOL, max_steps=8192, **kwargs)


def _reference_solver(method):
    return mj.SolverConfig(solver=method, rtol=REFERENCE_RTOL, atol=1e-2 * REFERENCE_RTOL,
                           max_steps=FORWARD_STEPS)  # fmt: skip


class TestOpenLoopTsit5:
    """An open-loop push (not stiff): parameters ``(log C_x, log C_theta, duration)``; the
    duration is the run's end, so the save times move with it."""

    base = mj.load_run(
        {"gravity": "moon", "soil": {"model": "constant", "k1": 10.0, "k2": 5.0},
         "drive": {"thrust": 20.0, "lateral": 0.05, "torque": 0.02, "duration": 20.0}}
    ).model  # fmt: skip
    points = jnp.asarray([[np.log(10.0), np.log(100.0), 8.0], [np.log(20.0), np.log(50.0), 12.0],
                          [np.log(5.0), np.log(200.0), 5.0]])  # fmt: skip

    @staticmethod
    def _outputs(base, solver):
        def out(p):
            model = eqx.tree_at(lambda m: (m.damping.cx, m.damping.ctheta), base,
                                (jnp.exp(p[0]), jnp.exp(p[1])))  # fmt: skip
            sol = mj.solve(model, jnp.linspace(0.0, p[2], 11), solver)
            o = mj.outputs(model, sol)
            return jnp.stack([o["x"][-1], o["y"][-1] * 1e2, o["theta"][-1] * 1e2,
                              jnp.mean(o["work"])])  # fmt: skip

        return out

    def test_jacrev_and_vmap_jacfwd(self):
        reverse = self._outputs(self.base, _solver(diffrax.Tsit5(), adjoint=CHECKPOINT))
        forward = self._outputs(self.base, _solver(diffrax.Tsit5(), adjoint=diffrax.ForwardMode()))
        jac_rev = jax.jit(jax.jacrev(reverse))(self.points[0])
        jac_fwd = jax.jit(jax.vmap(jax.jacfwd(forward)))(self.points)
        batched = jax.jit(jax.vmap(self._outputs(self.base, _reference_solver(diffrax.Tsit5()))))
        fd = np.stack(
            [_central(lambda p, i=i: batched(p)[:, i], self.points) for i in range(4)], axis=1
        )
        _assert_close(jac_fwd, fd, FD_REL, "vmap(jacfwd)")
        _assert_close(jac_rev, jac_fwd[0], SAME_REL, "jacrev against jacfwd")


def test_backsolve_adjoint_is_refused():
    """A continuous adjoint that rebuilds the state backward is unstable on the stiff PD
    system; `SolverConfig` refuses it with the reason."""
    with pytest.raises(ValueError, match="BacksolveAdjoint"):
        mj.SolverConfig(adjoint=diffrax.BacksolveAdjoint())
