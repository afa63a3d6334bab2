"""The planned path: constant-curvature segments travelled at constant speed (Section 4.2)."""

import equinox as eqx
import jax
import jax.numpy as jnp

from ._custom_types import Array, ScalarLike
from ._misc import as_float, is_concrete, safe_cosc, safe_sinc

#: ``DLS = (180/pi) * 30 / R_s``: degrees per 30 m (also quoted per 100 ft).
DLS_LENGTH = 30.0

# Below this |curvature| (1/m) a segment is treated as straight in nearest-point queries.
_STRAIGHT = 1e-12


def dls_from_radius(radius: ScalarLike) -> Array:
    """Dogleg severity, deg/30 m, of an arc of radius ``R_s`` (m)."""
    return jnp.rad2deg(DLS_LENGTH / as_float(radius))


def radius_from_dls(dls: ScalarLike) -> Array:
    """Arc radius ``R_s`` (m) of a dogleg severity given in deg/30 m."""
    return DLS_LENGTH / jnp.deg2rad(as_float(dls))


class Plan(eqx.Module):
    """A planned path of constant-curvature segments, travelled at constant speed.

    The path starts at the surface, vertical: ``(x, y, theta) = (0, 0, 0)``. Segment ``i``
    has arc length ``L_i`` and curvature ``kappa_i = dtheta/ds`` (1/m, positive turns
    towards +y). The planned point moves as ``s(t) = V_s t``, held at the path's end
    (docs/model.md section 6), so ``q_d = (x_p(s), y_p(s), theta_p(s))`` and
    ``qdot_d = V_s (cos theta_p, sin theta_p, kappa(s))``.

    **Arguments:**

    - `lengths`: segment arc lengths, m, shape ``(n,)`` (``n`` is structure).
    - `curvatures`: segment curvatures, 1/m, shape ``(n,)``.
    - `speed`: ``V_s``, m/s.

    Use `Plan.dogleg` for the paper's vertical-arc-tangent plan (Fig. 13).
    """

    lengths: Array = eqx.field(converter=as_float)
    curvatures: Array = eqx.field(converter=as_float)
    speed: Array = eqx.field(converter=as_float)

    def __check_init__(self):
        if self.lengths.ndim != 1 or self.lengths.shape != self.curvatures.shape:
            raise ValueError("Plan: lengths and curvatures must be 1-D of equal length")
        if is_concrete(self.lengths) and not bool(jnp.all(self.lengths >= 0)):
            raise ValueError(f"Plan.lengths must be >= 0, got {self.lengths}")
        if is_concrete(self.speed) and not bool(self.speed > 0):
            raise ValueError(f"Plan.speed must be > 0, got {self.speed}")

    @classmethod
    def dogleg(
        cls,
        kickoff_depth: ScalarLike = 2.0,
        radius: ScalarLike = 100.0,
        angle_deg: ScalarLike = 3.0,
        total_depth: ScalarLike = 10.0,
        speed: ScalarLike = 0.002,
    ) -> "Plan":
        """The dogleg plan of Fig. 13: vertical hold, arc, tangent hold.

        **Arguments:**

        - `kickoff_depth`: depth where the arc starts, m (the vertical hold's length).
        - `radius`: arc radius ``R_s``, m (DLS = 1718.9 / R_s deg/30 m).
        - `angle_deg`: the arc's turn ``theta_R``, degrees; negative turns towards -y.
        - `total_depth`: true vertical depth where the plan ends, m.
        - `speed`: ``V_s``, m/s.

        Traceable: all arguments may be JAX arrays (sweeps, gradients). The tangent's
        length is ``(total_depth - kickoff - R_s sin|theta_R|) / cos theta_R``. Where the
        arc alone reaches below ``total_depth`` the tangent has length 0 and the plan ends
        at the arc's end, below ``total_depth`` (the arc is the design; it is not cut).
        """
        kickoff = as_float(kickoff_depth)
        radius = as_float(radius)
        angle = jnp.deg2rad(as_float(angle_deg))
        total = as_float(total_depth)
        arc_depth = radius * jnp.sin(jnp.abs(angle))
        tangent = jnp.maximum((total - kickoff - arc_depth) / jnp.cos(angle), 0.0)
        if all(is_concrete(v) for v in (kickoff, radius, angle, total)):
            if not bool(kickoff >= 0):
                raise ValueError(f"Plan.dogleg: kickoff_depth must be >= 0, got {kickoff}")
            if not bool(radius > 0):
                raise ValueError(f"Plan.dogleg: radius must be > 0, got {radius}")
            if not bool(jnp.abs(angle) < jnp.pi / 2):
                raise ValueError("Plan.dogleg: angle_deg must lie in (-90, 90) degrees")
            if not bool(total > kickoff):
                raise ValueError(
                    f"Plan.dogleg: total_depth ({total}) must be below kickoff_depth ({kickoff})"
                )
        lengths = jnp.stack([kickoff, radius * jnp.abs(angle), tangent])
        # A traced radius <= 0 makes the arc's curvature NaN, which the solve reports as
        # invalid input (`mole_jax.Solution.result`): a status, not an eqx.error_if host
        # callback, so that the compiled solve stays cacheable.
        arc = jnp.where(radius > 0, jnp.sign(angle) / radius, jnp.nan)
        curvatures = jnp.stack([jnp.zeros_like(radius), arc, jnp.zeros_like(radius)])
        return cls(lengths=lengths, curvatures=curvatures, speed=speed)

    # ----------------------------------------------------------------------------------

    @property
    def length(self) -> Array:
        """Total arc length of the path, m."""
        return jnp.sum(self.lengths)

    @property
    def duration(self) -> Array:
        """Time for the planned point to reach the end, ``length / V_s``, s."""
        return self.length / self.speed

    @property
    def breakpoints(self) -> Array:
        """Arc lengths where segments start, m, shape ``(n,)`` (first is 0)."""
        return jnp.concatenate([jnp.zeros(1, self.lengths.dtype), jnp.cumsum(self.lengths)[:-1]])

    @property
    def segment_times(self) -> Array:
        """Times at which the planned point crosses from one segment to the next, s."""
        return jnp.cumsum(self.lengths)[:-1] / self.speed

    @property
    def dls(self) -> Array:
        """Dogleg severity of each segment, deg/30 m (0 for straight holds)."""
        return jnp.rad2deg(DLS_LENGTH * jnp.abs(self.curvatures))

    def _starts(self) -> tuple[Array, Array, Array]:
        """Position and heading at the start of each segment."""

        def step(carry, seg):
            x, y, th = carry
            length, kappa = seg
            x1, y1, th1 = _advance(x, y, th, kappa, length)
            return (x1, y1, th1), (x, y, th)

        zero = jnp.zeros((), self.lengths.dtype)
        _, starts = jax.lax.scan(step, (zero, zero, zero), (self.lengths, self.curvatures))
        return starts

    def point(self, s: Array) -> tuple[Array, Array, Array, Array]:
        """``(x_p, y_p, theta_p, kappa)`` at arc length ``s`` (clipped to the path), m/rad."""
        s = jnp.clip(s, 0.0, self.length)
        x0, y0, th0 = self._starts()
        # The segment holding s: the last one starting at or before it.
        index = jnp.clip(jnp.sum(s >= self.breakpoints) - 1, 0, self.lengths.shape[0] - 1)
        local = jnp.clip(s - self.breakpoints[index], 0.0, self.lengths[index])
        kappa = self.curvatures[index]
        x, y, th = _advance(x0[index], y0[index], th0[index], kappa, local)
        return x, y, th, kappa

    def arc_length(self, t: Array) -> Array:
        """``s(t) = V_s t``, held at the path's end, m."""
        return jnp.clip(self.speed * t, 0.0, self.length)

    def state(self, t: Array, closed: str = "left") -> tuple[Array, Array]:
        """The planned state ``q_d(t)`` and rate ``qdot_d(t)``, each ``(x, y, theta)``.

        The segment is chosen by comparing ``t`` with `segment_times` (not ``V_s t`` with
        the breakpoints), so the rate jumps exactly at the times the solver is told about.
        ``closed`` is the rate's value exactly at a jump time ``J``: ``"left"`` (default)
        takes segments as ``[start, end)`` (the new segment at ``J``, and at rest from the
        plan's end), ``"right"`` as ``(start, end]`` (the old one, still moving at the
        end). The dynamics use ``"right"``: diffrax ends the step before a jump at the
        float just below ``J`` and starts the next at the float just above it, and a stage
        time ``t0 + c h`` with ``c = 1`` can round onto ``J`` itself, where the step must
        still see its own segment.
        """
        return self.prepare().state(t, closed)

    def prepare(self) -> "PreparedPlan":
        """The plan with each segment's start time and start point computed once (a
        `PreparedPlan`): what a solve evaluates at every step."""
        x0, y0, th0 = self._starts()
        return PreparedPlan(
            starts=jnp.concatenate([jnp.zeros(1, self.lengths.dtype), self.segment_times]),
            x0=x0,
            y0=y0,
            th0=th0,
            lengths=self.lengths,
            curvatures=self.curvatures,
            speed=self.speed,
            duration=self.duration,
        )

    def nearest(self, x: Array, y: Array) -> tuple[Array, Array, Array]:
        """The path point nearest to ``(x, y)``: ``(s*, distance, theta_p(s*))``.

        Exact for each segment (projection onto a line, or onto an arc through its
        centre), then the nearest over segments.
        """
        x0, y0, th0 = self._starts()
        sigma = jax.vmap(_nearest_on_segment, in_axes=(0, 0, 0, 0, 0, None, None))(
            x0, y0, th0, self.curvatures, self.lengths, x, y
        )
        px, py, pth = jax.vmap(_advance)(x0, y0, th0, self.curvatures, sigma)
        # hypot, not sqrt of the sum of squares: its derivative is finite on the path
        # itself (distance 0, as at the start of every run).
        dist = jnp.hypot(px - x, py - y)
        best = jnp.argmin(dist)
        s_star = self.breakpoints[best] + sigma[best]
        return s_star, dist[best], pth[best]


class PreparedPlan(eqx.Module):
    """A `Plan` with per-segment start times ``starts`` (s) and start points ``x0, y0, th0``
    (m, m, rad) precomputed, so that `state` costs one segment lookup and one exact arc
    evaluation. Built by `Plan.prepare` at the start of each solve (it is derived data:
    build it again after changing the plan)."""

    starts: Array
    x0: Array
    y0: Array
    th0: Array
    lengths: Array
    curvatures: Array
    speed: Array
    duration: Array

    def state(self, t: Array, closed: str = "left") -> tuple[Array, Array]:
        """As `Plan.state`."""
        if closed not in ("left", "right"):
            raise ValueError(f"closed must be 'left' or 'right', got {closed!r}")
        n = self.lengths.shape[0]
        if closed == "left":
            index = jnp.clip(jnp.sum(t >= self.starts) - 1, 0, n - 1)
            moving = (t >= 0) & (t < self.duration)
        else:
            index = jnp.clip(jnp.sum(t > self.starts) - 1, 0, n - 1)
            moving = (t >= 0) & (t <= self.duration)
        # Held within the segment without jnp.clip, which passes half the derivative at a
        # tie (a stage time on the plan's start or end, as the default save times' last
        # one is). A segment's start belongs to the time after it. With closed="right" (the
        # solve) a moving point past its segment's end is past it by rounding only (t is
        # at most the segment's end time): its value is held, but its derivative is the
        # moving one, that of the step before the end. With "left" the end is at rest.
        length = self.lengths[index]
        local = self.speed * (t - self.starts[index])
        local = jnp.where(local >= 0, local, 0.0)
        over = jnp.maximum(local - length, 0.0)
        if closed == "right":
            local = local - jnp.where(moving, jax.lax.stop_gradient(over), over)
        else:
            local = jnp.where(local < length, local, length)
        kappa = self.curvatures[index]
        x, y, th = _advance(self.x0[index], self.y0[index], self.th0[index], kappa, local)
        v = jnp.where(moving, self.speed, 0.0)
        q = jnp.stack([x, y, th])
        qdot = jnp.stack([v * jnp.cos(th), v * jnp.sin(th), v * kappa])
        return q, qdot


def _advance(x, y, th, kappa, s):
    """Move ``s`` along a constant-curvature arc from ``(x, y, th)``: exact, safe at kappa=0.

    ``x' = cos(theta)``, ``y' = sin(theta)``, ``theta' = kappa``.
    """
    phi = kappa * s
    sinc, cosc = safe_sinc(phi), safe_cosc(phi)
    c, sn = jnp.cos(th), jnp.sin(th)
    return (x + s * (c * sinc - sn * cosc), y + s * (sn * sinc + c * cosc), th + phi)


def _nearest_on_segment(x0, y0, th0, kappa, length, x, y):
    """Arc length along one segment of its point nearest to ``(x, y)``."""
    # Straight: project onto the heading.
    along = (x - x0) * jnp.cos(th0) + (y - y0) * jnp.sin(th0)
    sigma_line = jnp.clip(along, 0.0, length)
    # Arc: the centre sits 1/kappa along the left normal (-sin th0, cos th0); the nearest
    # circle point lies on the ray from the centre through (x, y).
    straight = jnp.abs(kappa) < _STRAIGHT
    kappa_safe = jnp.where(straight, 1.0, kappa)
    cx = x0 - jnp.sin(th0) / kappa_safe
    cy = y0 + jnp.cos(th0) / kappa_safe
    sgn = jnp.sign(kappa_safe)
    wx, wy = x - cx, y - cy
    heading = jnp.arctan2(sgn * wx, -sgn * wy)
    # Wrap the turn relative to the arc's middle, so the clip picks the right end.
    half = 0.5 * kappa_safe * length
    turn = jnp.mod(heading - th0 - half + jnp.pi, 2 * jnp.pi) - jnp.pi + half
    sigma_arc = jnp.clip(turn / kappa_safe, 0.0, length)
    return jnp.where(straight, sigma_line, sigma_arc)
